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


def log_normalise(counts, i0: float, dtype=np.float64) -> np.ndarray:
    """Beer-Lambert line integrals ``-log(max(counts, PHOTON_FLOOR) / i0)`` (dimensionless).

    Parameters
    ----------
    counts : array_like
        Detector counts (any shape).
    i0 : float
        Counts per pixel of the bare beam (positive; the caller checks it). ``counts`` and ``i0``
        are photon counts (docs/FORMAT.md): projections normalised to I0 = 1 are not, and would be
        read as at least half of the bare beam here; they are line integrals once logged.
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
    return -np.log(np.maximum(a, kind(PHOTON_FLOOR)) / kind(i0))
