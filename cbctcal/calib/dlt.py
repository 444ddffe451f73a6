"""Normalised DLT (Hartley & Zisserman, Alg. 7.1) and its projection onto the 9-parameter model.

The one DLT: detect's camera fits (pixel indices), calibrate's starts and report's drawing (detector mm).
"""

from __future__ import annotations

import numpy as np

from ..geometry import Detector, GeometryError, params_from_general_matrix_mm
from .common import fit_usable_views


class DLTFailure(Exception):
    """The DLT of one view failed: too few points, or a degenerate configuration."""


def dlt_matrix(xy: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """3x4 matrix P with ``xy ~ P [pts, 1]`` from >= 6 non-coplanar correspondences.

    Parameters
    ----------
    xy : (N, 2) ndarray
        Image positions, in the units the matrix is to map into (detector mm, or pixel indices).
    pts : (N, 3) ndarray
        World positions (mm).

    Returns
    -------
    (3, 4) ndarray
        The matrix, up to scale and sign. Raises :class:`DLTFailure` for fewer than 6 points or a
        degenerate configuration.
    """
    x, X = np.asarray(xy, float), np.asarray(pts, float)
    n = len(x)
    if n < 6:
        raise DLTFailure(f"{n} points; the DLT needs 6")
    cx, cX = x.mean(0), X.mean(0)
    sx = np.sqrt(2) / max(np.mean(np.linalg.norm(x - cx, axis=1)), 1e-12)
    sX = np.sqrt(3) / max(np.mean(np.linalg.norm(X - cX, axis=1)), 1e-12)
    xn, Xh = (x - cx) * sx, np.concatenate([(X - cX) * sX, np.ones((n, 1))], 1)
    a = np.zeros((2 * n, 12))
    a[0::2, 0:4] = Xh
    a[0::2, 8:12] = -xn[:, :1] * Xh
    a[1::2, 4:8] = Xh
    a[1::2, 8:12] = -xn[:, 1:2] * Xh
    _, sv, vt = np.linalg.svd(a)
    if sv[-2] < 1e-9 * sv[0]:
        raise DLTFailure("degenerate configuration (coplanar or collinear BBs)")
    t2 = np.array([[sx, 0, -sx * cx[0]], [0, sx, -sx * cx[1]], [0, 0, 1]])
    t3 = np.eye(4)
    t3[:3, :3] *= sX
    t3[:3, 3] = -sX * cX
    return np.linalg.inv(t2) @ vt[-1].reshape(3, 4) @ t3


def dlt_view(uv_px: np.ndarray, mask: np.ndarray, points: np.ndarray, detector: Detector) -> np.ndarray:
    """One view's 9 parameters: the DLT of its BBs in detector mm, projected onto the 9-parameter
    model (:func:`cbctcal.geometry.params_from_general_matrix_mm`).

    Parameters
    ----------
    uv_px : (M, 2) ndarray
        Measured BB positions, pixel indices (u, v).
    mask : (M,) ndarray of bool
        The observations to use.
    points : (M, 3) ndarray
        BB centres, mm (the calibration frame).
    detector : Detector
        The panel (pitch and origin turn pixel indices into detector mm).

    Returns
    -------
    (9,) ndarray
        RTK parameters (:data:`cbctcal.geometry.PARAM_NAMES`), mm and rad.

    Raises
    ------
    DLTFailure
        Fewer than 6 points, a degenerate configuration, or a matrix that is no camera of the
        model (a :class:`cbctcal.geometry.GeometryError`, reworded).
    """
    xmm = np.stack([detector.origin_u + uv_px[mask, 0] * detector.pitch_u,
                    detector.origin_v + uv_px[mask, 1] * detector.pitch_v], 1)
    m = dlt_matrix(xmm, points[mask])
    try:
        return params_from_general_matrix_mm(m)[0]
    except GeometryError as e:
        raise DLTFailure(str(e)) from None


def dlt_fit(obs, progress=None):
    """The DLT for every usable view: (params (N, 9) with NaN rows where it failed, reasons).

    Parameters
    ----------
    obs : Observations
        The checked observations (:class:`cbctcal.calib.common.Observations`).
    progress : callable, optional
        ``progress(1)`` after each view.

    Returns
    -------
    params : (N, 9) ndarray
        RTK parameters per view, mm and rad; NaN rows where the view is not usable or its DLT
        failed.
    why : dict
        ``{view: reason}`` of the failed fits.
    """
    return fit_usable_views(obs, lambda i: dlt_view(obs.uv[i], obs.mask[i], obs.points, obs.detector),
                            (DLTFailure, np.linalg.LinAlgError), progress)
