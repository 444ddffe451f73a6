"""Projection with the analytic Jacobian: pixels of world points under per-view RTK parameters and
d(u, v)/d(parameters), the reference of the calibration's least squares (its compiled single-view
twin is :mod:`cbctcal.camera.fastproj`).
"""

from __future__ import annotations

import numpy as np

from ..geometry import Detector, GeometryError, as_params, rot_x, rot_y, rot_z


_GX = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
_GY = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
_GZ = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])


def project_with_jacobian(params, detector: Detector, points, *, jacobian: bool = True):
    """Project world points (M, 3) with per-view parameters (N, 9): pixels and their Jacobian.

    Returns ``uv`` (N, M, 2) pixel indices (identical to :meth:`cbctcal.geometry.Orbit.project`) and, if
    ``jacobian``, ``J`` (N, M, 2, 9): d(u, v) / d(params) in px per mm and px per radian, in
    :data:`cbctcal.geometry.PARAM_NAMES` order. With ``X_r = R X``, ``D = X_r - (sx, sy, sid)`` and
    ``depth = sid - z_r``, detector mm are ``u = sdd D_x / depth + sx - px`` (v alike).

    Parameters
    ----------
    params : (N, 9) or (9,) array_like
        RTK parameters (:data:`cbctcal.geometry.PARAM_NAMES`), mm and rad.
    detector : Detector
        The panel.
    points : (M, 3) array_like
        World points, mm.
    jacobian : bool
        Also return the Jacobian (default True).

    Returns
    -------
    uv : (N, M, 2) ndarray
        Pixel indices.
    J : (N, M, 2, 9) ndarray
        Only when ``jacobian``: px per mm and px per rad.

    Raises
    ------
    GeometryError
        A point behind the source, or parameters not of shape (N, 9).
    """
    p = as_params(params)
    pts = np.asarray(points, float).reshape(-1, 3)
    rz, rx, ry = rot_z(-p[:, 6]), rot_x(-p[:, 5]), rot_y(-p[:, 2])
    r = rz @ rx @ ry
    xr = np.einsum("nij,mj->nmi", r, pts)
    sid, sdd = p[:, 0, None], p[:, 1, None]
    px, py, sx, sy = (p[:, k, None] for k in (3, 4, 7, 8))
    dx, dy = xr[..., 0] - sx, xr[..., 1] - sy
    depth = sid - xr[..., 2]
    if np.any(depth <= 0):
        raise GeometryError("a point lies behind the source")
    inv = 1.0 / depth
    um = sdd * dx * inv + sx - px
    vm = sdd * dy * inv + sy - py
    uv = np.stack([(um - detector.origin_u) / detector.pitch_u, (vm - detector.origin_v) / detector.pitch_v], -1)
    if not jacobian:
        return uv
    n, m = um.shape
    j = np.zeros((n, m, 2, 9))
    # d(u_mm, v_mm)/d X_r : [[sdd/depth, 0, sdd dx/depth^2], [0, sdd/depth, sdd dy/depth^2]]
    a = sdd * inv
    du_dxr = np.stack([a, np.zeros_like(a), a * dx * inv], -1)
    dv_dxr = np.stack([np.zeros_like(a), a, a * dy * inv], -1)
    # dX_r / d angle
    d_in = -np.einsum("ij,nmj->nmi", _GZ, xr)
    d_out = np.einsum("nij,mj->nmi", rz @ (-_GX) @ rx @ ry, pts)
    d_g = np.einsum("nij,mj->nmi", r @ (-_GY), pts)
    for k, dxr in ((2, d_g), (5, d_out), (6, d_in)):
        j[..., 0, k] = np.sum(du_dxr * dxr, -1)
        j[..., 1, k] = np.sum(dv_dxr * dxr, -1)
    j[..., 0, 0] = -a * dx * inv
    j[..., 1, 0] = -a * dy * inv
    j[..., 0, 1] = dx * inv
    j[..., 1, 1] = dy * inv
    j[..., 0, 3] = -1.0
    j[..., 1, 4] = -1.0
    j[..., 0, 7] = 1.0 - a
    j[..., 1, 8] = 1.0 - a
    j[..., 0, :] /= detector.pitch_u
    j[..., 1, :] /= detector.pitch_v
    return uv, j
