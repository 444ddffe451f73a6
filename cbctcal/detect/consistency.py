"""Stage 7: :func:`check_consistency` - integral, clutter and leave-one-out DLT tests (docs/DETECT.md)."""

from __future__ import annotations

import numpy as np

from ..camera.rule import off_one_plane
from ..camera.dlt import dlt_matrix
from ..measured import BB_MISSING, BB_REJECTED
from ..geometry import project_points
from .model import PhantomModel
from .settings import DetectSettings


#: A BB whose shadow has more than this share of its signal on defective pixels (a dead line through
#: or beside it) is not measured: the centroid, blind there, cannot be made symmetric to better than
#: its stated error on a shadow 2 px in radius. Measured on itk-rtk renders with 3 dead columns and 2
#: dead rows (tests/flatpanel.py, 90 views of 512^2): at 10 % 14 of the 113 BBs near a line were off
#: by more than 5 stated errors (up to 0.12 px) and views were filled; at 3 % none, and those left near
#: a line are as good as the rest (0.0101 against 0.0094 px RMS), 4.5 % of the BBs left out.
DEFECT_SHARE_MAX = 0.03

def check_consistency(model: PhantomModel, meas: dict, radii: np.ndarray, peak: float, settings: DetectSettings,
                      status: np.ndarray, rejects: dict) -> np.ndarray:
    """Stage 7: integral, clutter and leave-one-out DLT tests; returns the BB indices that pass
    (``status`` updated for the others).

    Parameters
    ----------
    model : PhantomModel
        The phantom (its BBs, and which of them are ring BBs).
    meas : dict
        BB index -> measurement (:func:`measure_centres`).
    radii : (M,) ndarray
        Predicted shadow radii, px (integrals are compared as ``integral / r^3``).
    peak : float
        The expected BB peak line integral ``mu * d`` (smallest BB).
    settings : DetectSettings
        Its ``integral_range``, ``annulus_fraction``, ``max_moved`` and ``max_offset``.
    status : (M,) int ndarray
        The view's status codes, updated in place (:data:`BB_STATUS`).
    rejects : dict
        Counts of rejection reasons, updated in place.

    Returns
    -------
    (K,) int ndarray
        The indices of the BBs that pass.
    """
    s = settings
    ring = ~model.is_marker
    norm = {j: m.integral / radii[j] ** 3 for j, m in meas.items() if m.ok}
    if not norm:
        return np.zeros(0, int)
    med = float(np.median([v for j, v in norm.items() if ring[j]] or list(norm.values())))
    lo, hi = s.integral_range
    good = []

    def rej(j, why):
        status[j] = BB_REJECTED
        rejects[why] = rejects.get(why, 0) + 1

    for j, m in meas.items():
        if not m.ok:
            rej(j, "window off the panel or empty")
            continue
        if m.defect_share > DEFECT_SHARE_MAX:
            rej(j, "shadow crossed by a panel defect")
            continue
        ratio = norm[j] / med if med > 0 else 0.0
        if ratio < 0.35:
            status[j] = BB_MISSING
            continue
        why = None
        if ratio < lo:
            why = "integral too small"
        elif ratio > hi:
            why = "integral too large (overlap)"
        elif m.annulus_max > s.annulus_fraction * peak:
            why = "clutter next to the shadow"
        elif m.moved > s.max_moved:
            why = "centre far from the model"
        if why:
            rej(j, why)
            continue
        good.append(j)
    good = np.array(good, int)
    if len(good) >= 9 and off_one_plane(model.world[good]):
        X = model.world[good]
        x = np.array([meas[j].uv for j in good])
        Pf = dlt_matrix(x, X)
        r_all = np.linalg.norm(project_points(Pf, X) - x, axis=1)
        bad = r_all > s.max_offset
        for i in np.flatnonzero(r_all > 0.5 * s.max_offset):  # leave-one-out for the worst offenders
            keep_i = np.ones(len(good), bool)
            keep_i[i] = False
            if off_one_plane(X[keep_i]):
                Pi = dlt_matrix(x[keep_i], X[keep_i])
                bad[i] = np.linalg.norm(project_points(Pi, X[i:i + 1])[0] - x[i]) > s.max_offset
        for i in np.flatnonzero(bad):
            rej(good[i], "inconsistent with the other BBs")
        good = good[~bad]
    return good
