"""Closed-form, non-iterative per-view geometry from the two rings (Cho et al. 2005).

Projective route (derivation and sources in ``docs/CALIBRATE.md``), in detector millimetres:

1. fit a conic to each ring's image points;
2. projected ring centre = common point of the lines joining opposite BBs (j, j + n/2) - not the
   ellipse centre;
3. vanishing line ``l`` of the (parallel) ring planes = polar of the projected centre w.r.t. the
   ring's conic (the polar of a circle's centre is the line at infinity); without opposite pairs,
   ``l`` is fitted through the vanishing points of parallel chords of the two rings;
4. images of the circular points = intersections of ``l`` with each conic (complex pair);
5. vanishing point ``v`` of the phantom axis = common point of the lines joining same-azimuth BBs
   of the two rings;
6. image of the absolute conic ``w`` (zero skew, square mm pixels: 4 unknowns up to scale) from
   ``I^T w I = 0`` (2 real equations per ring) and the pole-polar relation ``w v ~ l``; then
   ``sdd``, ``u0``, ``v0``;
7. rotation from the directions of the axis and of the BB diameters (back-projected vanishing
   points, signs from the BB order) by orthogonal Procrustes;
8. source position linearly from all points (each ray through the source).
"""

from __future__ import annotations

import numpy as np

from ..camera.rings import ChoFailure, RingStructure, ring_structure
from ..geometry import Detector, euler_from_rotation
from .common import fit_usable_views


def _fit_conic(x: np.ndarray) -> np.ndarray:
    """Algebraic conic through >= 5 normalised homogeneous points (x[:, 2] = 1): symmetric 3x3."""
    u, v = x[:, 0], x[:, 1]
    a = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], 1)
    _, _, vt = np.linalg.svd(a)
    c = vt[-1]
    return np.array([[c[0], c[1] / 2, c[3] / 2], [c[1] / 2, c[2], c[4] / 2], [c[3] / 2, c[4] / 2, c[5]]])


def _unit(h):
    return h / np.linalg.norm(h)


def _common_point(lines: list[np.ndarray]) -> np.ndarray:
    """Least-squares common point (homogeneous) of >= 2 lines, each scaled to unit normal."""
    a = np.asarray(lines, float)
    a = a / np.linalg.norm(a[:, :2], axis=1, keepdims=True)
    _, _, vt = np.linalg.svd(a)
    return vt[-1]


def _cross(a, b):
    """Cross product of 3-vectors (or stacks of them, last axis), without numpy's generic overhead."""
    a, b = np.asarray(a), np.asarray(b)
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], -1)


def _direction_sign(vp: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Sign s such that s * vp is the image of the 3-D direction from point A to point B.

    With depths z > 0, K (B - A) = z_B b - z_A a: the coefficient of b must be positive and that of a
    negative (a, b homogeneous with third coordinate 1).
    """
    # least squares vp ~ c0 b + c1 a via the 2x2 normal equations (vectorised over rows)
    bb, aa, ab = np.sum(b * b, -1), np.sum(a * a, -1), np.sum(a * b, -1)
    vb, va = np.sum(vp * b, -1), np.sum(vp * a, -1)
    det = bb * aa - ab * ab
    c0, c1 = (vb * aa - va * ab) / det, (va * bb - vb * ab) / det
    return np.where(c0 - c1 > 0, 1.0, -1.0)


def _circular_point_rows(c: np.ndarray, l: np.ndarray) -> list[np.ndarray]:
    """Rows of the linear constraints on w = (w1, w2, w3, w4) from l ∩ conic c."""
    _, _, vt = np.linalg.svd(l[None, :])
    p, q = vt[1], vt[2]  # two points spanning l
    a2, a1, a0 = q @ c @ q, 2 * p @ c @ q, p @ c @ p
    roots = np.roots([a2, a1, a0]) if abs(a2) > 1e-300 else np.array([-a0 / a1])
    rows = []
    for t in roots[:1] if np.iscomplexobj(roots) and abs(roots[0].imag) > 0 else roots:
        x = p + t * q
        r = np.array([x[0] ** 2 + x[1] ** 2, 2 * x[0] * x[2], 2 * x[1] * x[2], x[2] ** 2])
        if np.iscomplexobj(r):
            rows += [r.real, r.imag]
        else:
            rows.append(r)
    return [r / np.linalg.norm(r) for r in rows]


def cho_view(uv_px: np.ndarray, mask: np.ndarray, points: np.ndarray, rs: RingStructure,
             detector: Detector, n_linear: int = 3) -> np.ndarray:
    """The 9 RTK parameters (mm, rad) of one view from its labelled BB images; raises :class:`ChoFailure`.

    Parameters
    ----------
    uv_px : (M, 2) ndarray
        Measured BB positions, pixel indices (u, v).
    mask : (M,) ndarray of bool
        The observations to use.
    points : (M, 3) ndarray
        BB centres, mm (the calibration frame).
    rs : RingStructure
        The phantom's rings and pairs (:func:`ring_structure`).
    detector : Detector
        The panel (pitch and origin turn pixel indices into detector mm).
    n_linear : int
        Passes of the linear re-estimation of (sid, sdd, u0, v0, source) given the rotation, each
        followed by the rotation again (0: steps 1-8 only; default 3).

    Returns
    -------
    (9,) ndarray
        RTK parameters (:data:`cbctcal.geometry.PARAM_NAMES`), mm and rad.

    Raises
    ------
    ChoFailure
        A step undefined for this view: a ring of fewer than 5 BBs seen, no vanishing line, fewer
        than 2 same-azimuth pairs, a degenerate or not positive definite image of the absolute
        conic, or a source behind the isocentre or the detector.
    """
    xmm = np.empty((uv_px.shape[0], 3))
    xmm[:, 0] = detector.origin_u + uv_px[:, 0] * detector.pitch_u
    xmm[:, 1] = detector.origin_v + uv_px[:, 1] * detector.pitch_v
    xmm[:, 2] = 1.0
    ok = mask.copy()
    # similarity normalisation (keeps the zero-skew, square-pixel form of w)
    cen = xmm[ok, :2].mean(0)
    s = np.sqrt(2) / np.mean(np.linalg.norm(xmm[ok, :2] - cen, axis=1))
    t = np.array([[s, 0, -s * cen[0]], [0, s, -s * cen[1]], [0, 0, 1.0]])
    y = xmm @ t.T

    conics, polars = [], []
    for ri, r in enumerate(rs.rings):
        rr = r[ok[r]]
        if len(rr) < 5:
            raise ChoFailure(f"ring {ri}: {len(rr)} BBs, a conic needs 5")
        c = _fit_conic(y[rr])
        conics.append(c)
        pairs = [(a, b) for a, b in rs.opposite[ri] if ok[a] and ok[b]]
        if len(pairs) >= 2:
            pa, pb = np.array(pairs).T
            centre = _common_point(_cross(y[pa], y[pb]))
            polars.append(_unit(c @ centre))
    # vanishing line of the ring planes
    if polars:
        l = polars[0]
        for p_ in polars[1:]:
            l = l + (p_ if p_ @ l > 0 else -p_)
        l = _unit(l)
    else:  # vanishing points of parallel chords (same azimuths in both rings)
        acr = [(a, b) for a, b in rs.across if ok[a] and ok[b]]
        vps = []
        for i in range(len(acr)):
            for j in range(i + 1, len(acr)):
                l0 = _cross(y[acr[i][0]], y[acr[j][0]])
                l1 = _cross(y[acr[i][1]], y[acr[j][1]])
                vps.append(_unit(_cross(l0, l1)))
        if len(vps) < 2:
            raise ChoFailure("no opposite BB pairs and too few parallel chords for the vanishing line")
        _, _, vt = np.linalg.svd(np.array(vps))
        l = vt[-1]
    # vanishing point of the axis
    acr = [(a, b) for a, b in rs.across if ok[a] and ok[b]]
    if len(acr) < 2:
        raise ChoFailure("fewer than 2 same-azimuth BB pairs across the rings")
    aa_, ab_ = np.array(acr).T
    v = _common_point(_cross(y[aa_], y[ab_]))
    # image of the absolute conic w = [[w1, 0, w2], [0, w1, w3], [w2, w3, w4]]
    rows = []
    for c in conics:
        rows += _circular_point_rows(c, l)
    lx = np.array([[0, -l[2], l[1]], [l[2], 0, -l[0]], [-l[1], l[0], 0]])
    av = np.array([[v[0], v[2], 0, 0], [v[1], 0, v[2], 0], [0, v[0], v[1], v[2]]])
    for r in lx @ av:
        rows.append(r / np.linalg.norm(r) if np.linalg.norm(r) > 0 else r)
    _, sv, vt = np.linalg.svd(np.array(rows))
    w = vt[-1]
    if abs(w[0]) < 1e-12 * np.linalg.norm(w):
        raise ChoFailure("degenerate image of the absolute conic")
    w = w / w[0]
    u0n, v0n = -w[1], -w[2]
    f2 = w[3] - u0n ** 2 - v0n ** 2
    if not f2 > 0:
        raise ChoFailure("the image of the absolute conic is not positive definite (noise or degeneracy)")
    sdd = np.sqrt(f2) / s
    u0, v0 = u0n / s + cen[0], v0n / s + cen[1]
    tinv = np.linalg.inv(t)
    l_mm = t.T @ l  # line in mm coordinates
    v_mm = tinv @ v
    # image directions whose 3-D counterparts are known: the axis and the BB diameters (or chords)
    sg = np.mean(_direction_sign(v_mm[None], xmm[aa_], xmm[ab_]))
    pairs = [(a, b) for ri in range(2) for a, b in rs.opposite[ri] if ok[a] and ok[b]]
    if not pairs:  # chords within a ring instead of diameters
        for ri in range(2):
            rr = rs.rings[ri][ok[rs.rings[ri]]]
            pairs += [(rr[i], rr[i + 1]) for i in range(len(rr) - 1)]
    pa, pb = np.array(pairs).T
    vp = _cross(l_mm[None], _cross(xmm[pa], xmm[pb]))
    vp = vp * _direction_sign(vp, xmm[pa], xmm[pb])[:, None]
    dw = points[pb] - points[pa]
    vps = np.concatenate([(np.sign(sg) * v_mm)[None], vp])
    dirs_world = np.concatenate([rs.axis_world[None], dw / np.linalg.norm(dw, axis=1, keepdims=True)])
    wts = np.array([max(len(pairs), 1)] + [1.0] * len(pairs))
    idx = np.flatnonzero(ok)
    rot = _rotation(vps, dirs_world, wts, u0, v0, sdd)
    src = _source(xmm[idx], points[idx], rot, u0, v0, sdd)
    for _ in range(n_linear):
        # 9. linear re-estimation of (sid, sdd, u0, v0, source) given the rotation, then 7. again
        lin = _linear_given_rotation(xmm[idx], points[idx], rot, src[2])
        if lin is None:
            break
        src, sdd, u0, v0 = lin
        rot = _rotation(vps, dirs_world, wts, u0, v0, sdd)
    if n_linear:
        lin = _linear_given_rotation(xmm[idx], points[idx], rot, src[2])
        if lin is not None:
            src, sdd, u0, v0 = lin
    sx, sy, sid = src
    if not (sid > 0 and sdd > 0):
        raise ChoFailure("the source came out behind the isocentre or the detector")
    g, out_, in_ = euler_from_rotation(rot)[0]
    return np.array([sid, sdd, g, sx - u0, sy - v0, out_, in_, sx, sy])


def _rays(x: np.ndarray, u0, v0, sdd) -> np.ndarray:
    """Unit directions, in the rotated frame, of the rays to homogeneous detector points ``x`` (mm),
    back-projected with the piercing point (u0, v0) and ``sdd``."""
    mback = np.array([[1.0, 0, -u0], [0, 1.0, -v0], [0, 0, -sdd]])
    d = x @ mback.T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d


def _rotation(vps, dirs_world, wts, u0, v0, sdd):
    """Step 7: back-project the vanishing points with (u0, v0, sdd); Procrustes onto the 3-D directions."""
    d_img = _rays(vps, u0, v0, sdd)
    h = np.einsum("k,ki,kj->ij", wts, d_img, dirs_world)
    uu, _, vvt = np.linalg.svd(h)
    return uu @ np.diag([1, 1, np.linalg.det(uu @ vvt)]) @ vvt  # world -> rotated frame


def _source(xmm, pts, rot, u0, v0, sdd):
    """Step 8: each ray (R X - S) is parallel to m = M x: ``[m]_x S = m x (R X)``, least squares in S."""
    m = _rays(xmm, u0, v0, sdd)
    z = np.zeros(len(m))
    a = np.stack([np.stack([z, -m[:, 2], m[:, 1]], -1), np.stack([m[:, 2], z, -m[:, 0]], -1),
                  np.stack([-m[:, 1], m[:, 0], z], -1)], 1).reshape(-1, 3)
    b = _cross(m, pts @ rot.T).reshape(-1)
    src = np.linalg.solve(a.T @ a, a.T @ b)
    return src


def _linear_given_rotation(xmm, pts, rot, sid0):
    """Step 9: with the rotation known the camera is linear in (sid, sdd, u0, v0, cu, cv).

    ``(u - u0)(sid - z_r) = sdd (x_r - sx)`` gives ``u sid + u0 z_r - sdd x_r + cu = u z_r`` with
    ``cu = sdd sx - u0 sid`` (v alike). Each row is divided by the depth ``sid0 - z_r`` so that the
    residuals are detector mm. Returns (source (3,), sdd, u0, v0) or None if degenerate.
    """
    xr = pts @ rot.T
    n = len(pts)
    a = np.zeros((2 * n, 6))
    b = np.zeros(2 * n)
    a[0::2, 0], a[0::2, 1], a[0::2, 2], a[0::2, 4] = xmm[:, 0], -xr[:, 0], xr[:, 2], 1.0
    a[1::2, 0], a[1::2, 1], a[1::2, 3], a[1::2, 5] = xmm[:, 1], -xr[:, 1], xr[:, 2], 1.0
    b[0::2], b[1::2] = xmm[:, 0] * xr[:, 2], xmm[:, 1] * xr[:, 2]
    depth = sid0 - xr[:, 2]
    w = np.repeat(1.0 / depth, 2) if np.all(depth > 0) else np.ones(2 * n)
    sc = np.abs(a).max(0)
    sc[sc == 0] = 1.0
    sol, _, rank, _ = np.linalg.lstsq(a * w[:, None] / sc, b * w, rcond=None)
    if rank < 6:
        return None
    sid, sdd, u0, v0, cu, cv = sol / sc
    if not (sid > 0 and sdd > 0):
        return None
    return np.array([(cu + u0 * sid) / sdd, (cv + v0 * sid) / sdd, sid]), sdd, u0, v0


def cho_fit(obs, progress=None, n_linear: int = 3):
    """Closed form for every usable view: (params (N, 9) with NaN rows where it failed, reasons).

    ``n_linear`` passes of step 9 (0: the pure projective closed form, steps 1-8).

    Parameters
    ----------
    obs : Observations
        The checked observations (:class:`cbctcal.calib.common.Observations`).
    progress : callable, optional
        ``progress(1)`` after each view.
    n_linear : int
        As :func:`cho_view` (default 3).

    Returns
    -------
    params : (N, 9) ndarray
        RTK parameters per view, mm and rad; NaN rows where the view is not usable or the closed
        form failed.
    why : dict
        ``{view: reason}`` of the failed fits.

    Raises
    ------
    ChoFailure
        The phantom has no two rings of 5 BBs or more (:func:`ring_structure`).
    """
    rs = ring_structure(obs.points, obs.labels)
    return fit_usable_views(obs, lambda i: cho_view(obs.uv[i], obs.mask[i], obs.points, rs, obs.detector, n_linear),
                            (ChoFailure, np.linalg.LinAlgError), progress)
