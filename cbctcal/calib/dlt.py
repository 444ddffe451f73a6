"""Normalised DLT (Hartley & Zisserman, Alg. 7.1) and its projection onto the 9-parameter model."""

from __future__ import annotations

import numpy as np

from ..geometry import Detector, GeometryError, params_from_general_matrix_mm


class DLTFailure(Exception):
    pass


def _similarity(x: np.ndarray) -> np.ndarray:
    d = x.shape[1]
    c = x.mean(0)
    s = np.sqrt(d) / np.mean(np.linalg.norm(x - c, axis=1))
    t = np.eye(d + 1)
    t[:d, :d] *= s
    t[:d, d] = -s * c
    return t


def dlt_matrix_mm(xmm: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """3x4 matrix (world mm -> detector mm) from >= 6 non-coplanar correspondences."""
    n = xmm.shape[0]
    if n < 6:
        raise DLTFailure(f"{n} points; the DLT needs 6")
    t2, t3 = _similarity(xmm), _similarity(pts)
    x = np.c_[xmm, np.ones(n)] @ t2.T
    xw = np.c_[pts, np.ones(n)] @ t3.T
    a = np.zeros((2 * n, 12))
    a[0::2, 4:8] = -x[:, 2:3] * xw
    a[0::2, 8:12] = x[:, 1:2] * xw
    a[1::2, 0:4] = x[:, 2:3] * xw
    a[1::2, 8:12] = -x[:, 0:1] * xw
    _, sv, vt = np.linalg.svd(a)
    if sv[-2] < 1e-9 * sv[0]:
        raise DLTFailure("degenerate configuration (coplanar or collinear BBs)")
    p = vt[-1].reshape(3, 4)
    return np.linalg.solve(t2, p @ t3)


def dlt_view(uv_px: np.ndarray, mask: np.ndarray, points: np.ndarray, detector: Detector) -> np.ndarray:
    xmm = np.stack([detector.origin_u + uv_px[mask, 0] * detector.pitch_u,
                    detector.origin_v + uv_px[mask, 1] * detector.pitch_v], 1)
    m = dlt_matrix_mm(xmm, points[mask])
    try:
        return params_from_general_matrix_mm(m)[0]
    except GeometryError as e:
        raise DLTFailure(str(e)) from None


def dlt_fit(obs, progress=None):
    out = np.full((obs.n_views, 9), np.nan)
    why = {}
    for i in range(obs.n_views):
        if obs.usable[i]:
            try:
                out[i] = dlt_view(obs.uv[i], obs.mask[i], obs.points, obs.detector)
            except (DLTFailure, np.linalg.LinAlgError) as e:
                why[i] = str(e)
        if progress:
            progress(1)
    return out, why
