"""Every usable view detected again on corrected projections (the lag's and the scatter's corrections,
:mod:`cbctcal.detect.lag`, :mod:`cbctcal.detect.scatter`), started from its own matrix."""

from __future__ import annotations

import numpy as np

from ..measured import BB_FOUND
from .candidates import to_line_integral


#: A view measured again on the corrected projections keeps the new centres when the BBs found
#: in both measurements moved less than this (px, median): else the labels may have moved.
REMEASURE_MAX_MOVE_PX = 0.5


def remeasure(results: list, frames, nominal, model, s, kind: str, i0: float | None, grid,
              defects: np.ndarray | None = None) -> tuple[int, int]:
    """Detect every usable view again on ``frames`` (the lag-corrected projections), started from its
    own matrix (no pose-free start); ``results`` updated in place (centres, uncertainties, status and
    matrix) where the new measurement is usable and its BBs found in both moved less than
    :data:`REMEASURE_MAX_MOVE_PX` (median).

    Parameters
    ----------
    results : list of ViewResult
        The views' detections.
    frames : indexable
        The corrected projections.
    nominal : Orbit
        The scan's nominal geometry.
    model : PhantomModel
        The phantom.
    s : DetectSettings
        The thresholds.
    kind : str
        ``"intensity"`` or ``"line_integral"``.
    i0 : float or None
        Unattenuated intensity.
    grid : PoseGrid
        The pose-free start's grid (unused: the views start from their matrix).
    defects : (rows, cols) bool ndarray, optional
        Defective pixels.

    Returns
    -------
    remeasured, kept : int
        Views whose new measurement was taken, and views that kept the first one.
    """
    from .view import detect_view

    done = kept = 0
    for i, r in enumerate(results):
        if r is None or not r.usable:
            continue
        img = frames[i]
        if not np.all(np.isfinite(img)):
            kept += 1
            continue
        L = to_line_integral(img, kind, i0)
        new = detect_view(L, nominal[i], model, s, i0=i0, predicted=r.P, grid=grid, pose_free=False,
                          defects=defects)
        both = (new.status == BB_FOUND) & (r.status == BB_FOUND)
        if new.P is None or new.reason or not both.any():
            kept += 1
            continue
        move = float(np.median(np.linalg.norm(new.uv[both] - r.uv[both], axis=1)))
        if move > REMEASURE_MAX_MOVE_PX:
            kept += 1
            continue
        r.uv, r.sigma, r.status, r.P = new.uv, new.sigma, new.status, new.P
        done += 1
    return done, kept
