"""Projection values: detector counts to line integrals, with one floor for a pixel without photons.

Detection, reconstruction and the simulator's line-integral scans all log-normalise through
:func:`log_normalise`, so a scan stored as counts and the same scan stored as line integrals give
the same BBs and the same volume (docs/FORMAT.md: ``/projections`` holds either kind).
"""

from __future__ import annotations

import numpy as np

#: Counts below this are read as this many: half a photon. A Poisson count below it is a zero
#: (dead pixels and negative dark-corrected values are floored too), so the floor acts only on
#: pixels that counted no photon; half a photon is the expected count of such a pixel under
#: Jeffreys' prior, and keeps its line integral next to the largest real attenuation instead of
#: ``log(0.5 / floor)`` beyond it (a floor of 1e-3 counts put such a pixel 6.2 above it, a streak).
PHOTON_FLOOR = 0.5

#: ... but never a transmission above this: where the bare beam is not a photon count (projections
#: normalised to I0 = 1, a flat-field ratio) half a "photon" would be half the beam, and would read
#: a 2 mm steel BB (transmission 0.39) as 0.69 of its attenuation. 1e-5 is a line integral of 11.5,
#: beyond anything a panel measures (2 mm of steel is 0.94, 40 cm of water about 8).
MIN_TRANSMISSION = 1e-5

#: What a projection holds: detector counts, or line integrals -ln(I/I0) (the CLI's --kind writes
#: ``line-integral``).
KINDS = ("intensity", "line_integral")


def floor_counts(i0: float) -> float:
    """The count a pixel without photons is read as: ``min(PHOTON_FLOOR, MIN_TRANSMISSION * i0)``.

    Parameters
    ----------
    i0 : float
        Counts per pixel of the bare beam (positive).

    Returns
    -------
    float
        Half a photon for a beam of at least 5e4 counts; a transmission of 1e-5 of a weaker or
        normalised beam.
    """
    return min(PHOTON_FLOOR, MIN_TRANSMISSION * float(i0))


def log_normalise(counts, i0: float, dtype=np.float64) -> np.ndarray:
    """Beer-Lambert line integrals ``-log(max(counts, floor_counts(i0)) / i0)`` (dimensionless).

    Parameters
    ----------
    counts : array_like
        Detector counts (any shape).
    i0 : float
        Counts per pixel of the bare beam (positive; the caller checks it), in the units of
        ``counts``: photon counts (docs/FORMAT.md), or any scale (projections normalised to
        I0 = 1) — the floor (:func:`floor_counts`) follows it.
    dtype : numpy dtype
        The precision of the computation and of the result (float32 for the reconstructor's
        working copies, float64 otherwise).

    Returns
    -------
    ndarray
        Line integrals, the shape of ``counts``, of ``dtype``.
    """
    kind = np.dtype(dtype).type
    a = np.asarray(counts, dtype)
    return -np.log(np.maximum(a, kind(floor_counts(i0))) / kind(i0))
