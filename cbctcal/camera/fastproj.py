"""Compiled single-view projection with its Jacobian, for the per-view and joint least squares.

Same model and the same formulas as :func:`cbctcal.camera.jacobian.project_with_jacobian` (which stays the
reference; ``tests/test_calibrate.py`` checks the two agree), written for one view with scalar
trigonometry so that one call costs microseconds instead of the ~0.5 ms of the vectorised numpy
version on 25 points (the optimiser calls it thousands of times).
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _rotations(g, out_, in_):
    cg, sg = math.cos(-g), math.sin(-g)
    co, so = math.cos(-out_), math.sin(-out_)
    ci, si = math.cos(-in_), math.sin(-in_)
    ry = np.array([[cg, 0.0, sg], [0.0, 1.0, 0.0], [-sg, 0.0, cg]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, co, -so], [0.0, so, co]])
    rz = np.array([[ci, -si, 0.0], [si, ci, 0.0], [0.0, 0.0, 1.0]])
    return rz, rx, ry


#: -GY and -GX: dR/dgantry = R (-GY); dR/dout_of_plane = Rz (-GX) Rx Ry; dX_r/din_plane = -GZ X_r.
_GY = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
_GX = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@numba.njit(cache=True, nogil=True)
def view_matrices(p):
    """(R, dR/dgantry, dR/dout_of_plane) of one view's parameters.

    Parameters
    ----------
    p : ndarray, (9,)
        One view's RTK parameters (mm, rad); only the angles ``p[2]``, ``p[5]``, ``p[6]`` are used.

    Returns
    -------
    r, dr_dgantry, dr_dout : ndarray, (3, 3)
        The world-to-source-frame rotation and its derivatives by gantry and out-of-plane angle
        (per rad).
    """
    rz, rx, ry = _rotations(p[2], p[5], p[6])
    r = rz @ rx @ ry
    return r, r @ _GY, rz @ _GX @ rx @ ry


@numba.njit(cache=True, nogil=True, inline="always")
def point_residual(p, r, dg, dout, x0, x1, x2, uvk, w, det, res, jm, k, jac, point_cols):
    """Weighted residual of one point into ``res[2k:2k+2]`` and, if ``jac``, its derivatives by the
    view's 9 parameters into ``jm[2k:2k+2, :9]`` (and by the point's 3 coordinates into columns
    9-11 if ``point_cols``). Returns False when the point lies at or behind the source.

    Parameters
    ----------
    p : ndarray, (9,)
        The view's RTK parameters, mm and rad.
    r, dg, dout : ndarray, (3, 3)
        :func:`view_matrices` of ``p``.
    x0, x1, x2 : float
        The point's world coordinates, mm.
    uvk : ndarray, (2,)
        Its measured centre, px.
    w : float
        Its weight (1 / sigma, 1/px, times any robust weight).
    det : ndarray, (4,)
        :func:`detector_vector` of the panel.
    res : ndarray, (2M,)
        Written: the weighted residuals (``project - uv``), rows ``2k`` and ``2k + 1``.
    jm : ndarray, (2M, 9) or (2M, 12)
        Written when ``jac``: the residuals' derivatives (per mm, per rad; per mm of the point).
    k : int
        The point's row in ``res`` / ``jm``.
    jac : bool
        Compute derivatives.
    point_cols : bool
        Also the derivatives by the point's coordinates (columns 9-11 of ``jm``).

    Returns
    -------
    bool
        False when the point lies at or behind the source (its rows are then not meaningful).
    """
    sid, sdd, px, py, sx, sy = p[0], p[1], p[3], p[4], p[7], p[8]
    ou, ov, pu, pv = det[0], det[1], det[2], det[3]
    xr0 = r[0, 0] * x0 + r[0, 1] * x1 + r[0, 2] * x2
    xr1 = r[1, 0] * x0 + r[1, 1] * x1 + r[1, 2] * x2
    xr2 = r[2, 0] * x0 + r[2, 1] * x1 + r[2, 2] * x2
    dx, dy = xr0 - sx, xr1 - sy
    depth = sid - xr2
    ok = True
    if depth <= 0.0:
        ok = False
        depth = 1e-9
    inv = 1.0 / depth
    a = sdd * inv
    res[2 * k] = ((a * dx + sx - px - ou) / pu - uvk[0]) * w
    res[2 * k + 1] = ((a * dy + sy - py - ov) / pv - uvk[1]) * w
    if jac:
        wu, wv = w / pu, w / pv
        du0, du2 = a, a * dx * inv
        dv1, dv2 = a, a * dy * inv
        for col in (2, 5):  # gantry, out-of-plane
            mat = dg if col == 2 else dout
            e0 = mat[0, 0] * x0 + mat[0, 1] * x1 + mat[0, 2] * x2
            e1 = mat[1, 0] * x0 + mat[1, 1] * x1 + mat[1, 2] * x2
            e2 = mat[2, 0] * x0 + mat[2, 1] * x1 + mat[2, 2] * x2
            jm[2 * k, col] = (du0 * e0 + du2 * e2) * wu
            jm[2 * k + 1, col] = (dv1 * e1 + dv2 * e2) * wv
        # in-plane: dX_r = -GZ X_r = (xr1, -xr0, 0)
        jm[2 * k, 6] = du0 * xr1 * wu
        jm[2 * k + 1, 6] = -dv1 * xr0 * wv
        jm[2 * k, 0] = -a * dx * inv * wu
        jm[2 * k + 1, 0] = -a * dy * inv * wv
        jm[2 * k, 1] = dx * inv * wu
        jm[2 * k + 1, 1] = dy * inv * wv
        jm[2 * k, 3] = -wu
        jm[2 * k + 1, 4] = -wv
        jm[2 * k, 7] = (1.0 - a) * wu
        jm[2 * k + 1, 8] = (1.0 - a) * wv
        if point_cols:  # d(u, v)/dX = d(u, v)/dX_r @ R
            for c in range(3):
                jm[2 * k, 9 + c] = (du0 * r[0, c] + du2 * r[2, c]) * wu
                jm[2 * k + 1, 9 + c] = (dv1 * r[1, c] + dv2 * r[2, c]) * wv
    return ok


@numba.njit(cache=True, nogil=True)
def view_residuals(p, pts, uv, wsig, det, jac):
    """Weighted residuals ``(project(p, pts) - uv) * wsig`` (2M,) and, if ``jac``, d/dp (2M, 9).

    ``det`` = (origin_u, origin_v, pitch_u, pitch_v). Returns (res, J, ok): ``ok`` is False when a
    point lies at or behind the source (then res and J are not meaningful).

    Parameters
    ----------
    p : ndarray, (9,)
        The view's RTK parameters, mm and rad.
    pts : ndarray, (M, 3)
        World points, mm (C-contiguous float64).
    uv : ndarray, (M, 2)
        Their measured centres, px.
    wsig : ndarray, (M,)
        Per-point weights, 1/px (1 / sigma times any robust weight).
    det : ndarray, (4,)
        :func:`detector_vector` of the panel.
    jac : bool
        Compute the Jacobian too (else ``J`` is a (1, 9) placeholder).

    Returns
    -------
    res : ndarray, (2M,)
        Weighted residuals, interleaved (u0, v0, u1, v1, ...).
    J : ndarray, (2M, 9)
        Their derivatives by ``p`` (per mm, per rad), when ``jac``.
    ok : bool
        Every point lies in front of the source.
    """
    m = pts.shape[0]
    res = np.empty(2 * m)
    jm = np.zeros((2 * m, 9)) if jac else np.zeros((1, 9))
    r, dg, dout = view_matrices(p)
    ok = True
    for k in range(m):
        if not point_residual(p, r, dg, dout, pts[k, 0], pts[k, 1], pts[k, 2], uv[k], wsig[k], det, res, jm, k,
                              jac, False):
            ok = False
    return res, jm, ok


def detector_vector(detector) -> np.ndarray:
    """The panel as the compiled functions take it.

    Parameters
    ----------
    detector : Detector
        The panel.

    Returns
    -------
    ndarray, (4,)
        ``(origin_u, origin_v, pitch_u, pitch_v)``, mm.
    """
    return np.array([detector.origin_u, detector.origin_v, detector.pitch_u, detector.pitch_v], float)
