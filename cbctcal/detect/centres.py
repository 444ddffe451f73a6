"""Stages 5 and 6: :func:`predict_status` (outside, merged) and :func:`measure_centres` (windowed
centroid with an annulus-median background and a propagated uncertainty); :func:`usable_from_truth`
counts what a perfect detector could use (docs/DETECT.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from ..camera.rule import ViewRule
from ..geometry import Orbit, wrap_angle
from .candidates import background
from .settings import DetectSettings


@dataclass
class _Meas:
    uv: np.ndarray
    integral: float
    sigma: float
    annulus_max: float
    moved: float
    ok: bool
    annulus_rms: float = np.inf
    defect_share: float = 0.0  # the share of the shadow's signal (within its radius) on defective pixels


def measure_shadow(T: np.ndarray, L: np.ndarray, p0: np.ndarray, r: float, margin: float, others: np.ndarray,
                   other_r: np.ndarray, i0_var: float | None, floor: float, taper: float = 0.0,
                   defects: np.ndarray | None = None) -> _Meas:
    """Windowed centroid of T around p0 with an annulus-median background, re-centred to convergence.

    The window has radius ``r + margin``, its edge a raised-cosine ramp ``taper`` px wide centred
    there (weight 1 inside ``r + margin - taper/2``, 0 beyond ``r + margin + taper/2``); the
    annulus (from 0.5 px beyond the window to 1.5 px further) gives the local background (median) and
    the noise, pixels near ``others`` (other BBs) excluded. The iterations run in :func:`_centroid`
    (compiled; the same arithmetic as numpy's, its sums in numpy's pairwise order).

    ``defects`` (bool, ``T``'s shape; None: none): defective pixels have zero weight in the centroid,
    and what lies at each one's mirror image through the current centre is left out too, as the
    signal there (bilinear over the good pixels, :func:`_mirror_removed`): a symmetric shadow then
    keeps its centre to second order, a dead line 1 px from the centre included (leaving out the
    mirror's neighbouring pixels by their bilinear shares instead biased such a centre by up to
    0.2 px on a shadow's edge). The centre's error counts the pixels around each mirror image as
    lost by those shares (:func:`_kept`). Defects are left out of the annulus. The integral (for the consistency tests) stays that of the whole window, over
    the interpolated values.

    Parameters
    ----------
    T : (rows, cols) ndarray
        Background-free line integrals (``L`` minus :func:`background`).
    L : (rows, cols) ndarray
        Line integrals of the view.
    p0 : (2,) ndarray
        The starting centre, px.
    r : float
        The predicted shadow radius, px.
    margin : float
        The window's margin beyond ``r``, px.
    others : (K, 2) ndarray
        The other BBs' predicted centres, px (left out of the annulus).
    other_r : (K,) ndarray
        Their shadow radii, px.
    i0_var : float or None
        ``1 / i0``: the variance of a line integral at full transmission, for Poisson uncertainties;
        None: the noise is measured.
    floor : float
        The floor added (in quadrature) to the centre's uncertainty, px.
    taper : float
        The width of the window's raised-cosine edge, px.
    defects : (rows, cols) bool ndarray, optional
        Defective pixels (True); None: none.

    Returns
    -------
    _Meas
        The centre, its integral and uncertainty, the annulus' statistics, how far it moved and
        whether it converged.
    """
    n_v, n_u = T.shape
    R = r + margin
    pu0, pv0 = float(p0[0]), float(p0[1])
    finite = math.isfinite(pu0) and math.isfinite(pv0)
    if finite:  # near the panel's edge the window shrinks (to r + 0.5 px at least)
        edge = min(pu0 + 0.5, pv0 + 0.5, n_u - 0.5 - pu0, n_v - 0.5 - pv0) - 0.25
        if R + 0.5 * taper > edge:
            taper = min(taper, max(0.0, 2.0 * (edge - (r + 0.5))))
            R = min(R, edge - 0.5 * taper)
    r_out = R + 0.5 * taper  # weight 1 inside R - taper / 2, 0 beyond r_out
    ann_in = r_out + 0.5
    ann_out = ann_in + 1.5

    if not finite or not math.isfinite(r) or R < r + 0.5:
        return _Meas(np.array(p0, float), 0.0, np.nan, np.inf, np.inf, False)
    h = int(math.ceil(ann_out + 1.5))
    cu, cv = int(round(pu0)), int(round(pv0))
    # the window itself must be on the panel (checked again as it is re-centred); the annulus may be cut
    if min(pu0 - r_out, pv0 - r_out) < -0.5 or pu0 + r_out > n_u - 0.5 or pv0 + r_out > n_v - 0.5:
        return _Meas(np.array(p0, float), 0.0, np.nan, np.inf, np.inf, False)
    u0, u1, v0, v1 = max(0, cu - h), min(n_u, cu + h + 1), max(0, cv - h), min(n_v, cv + h + 1)
    f64 = np.float64  # the patches copied, so that one compiled signature serves every caller
    has_mask = defects is not None and bool(defects[v0:v1, u0:u1].any())
    mask = (np.ascontiguousarray(defects[v0:v1, u0:u1], dtype=np.bool_).reshape(-1) if has_mask
            else np.zeros(0, np.bool_))
    code, pu, pv, sw, sig, ann_max, moved, ann_rms = _centroid(
        np.ascontiguousarray(T[v0:v1, u0:u1], dtype=f64), np.ascontiguousarray(L[v0:v1, u0:u1], dtype=f64),
        u0, v0, cu, cv, h, pu0, pv0, float(R), float(r_out), float(taper), float(ann_in), float(ann_out), n_u, n_v,
        np.ascontiguousarray(others, dtype=f64).reshape(-1, 2), np.ascontiguousarray(other_r, dtype=f64).reshape(-1),
        i0_var is not None, float(i0_var) if i0_var is not None else 0.0, float(floor), has_mask, mask)
    if code == 0:
        return _Meas(np.array(p0, float), 0.0, np.nan, np.inf, np.inf, False)
    if code == 1:  # drifting away: not this BB's shadow
        return _Meas(np.array([pu, pv]), sw, np.nan, np.inf, moved, True)
    share = _defect_share(T[v0:v1, u0:u1], defects[v0:v1, u0:u1], u0, v0, pu, pv, r + 0.5) if has_mask else 0.0
    return _Meas(np.array([pu, pv]), sw, sig, ann_max, moved, True, ann_rms, share)


def _defect_share(t: np.ndarray, mask: np.ndarray, u0: int, v0: int, pu: float, pv: float, r: float) -> float:
    """The share of a shadow's signal (``t`` > 0 within ``r`` of (``pu``, ``pv``); interpolated values
    on the defects) that lies on defective pixels: what the centroid could not see of it."""
    v, u = np.mgrid[v0:v0 + t.shape[0], u0:u0 + t.shape[1]]
    inside = (u - pu) ** 2 + (v - pv) ** 2 <= r * r
    sig = np.where(inside, np.clip(t, 0.0, None), 0.0)
    total = float(sig.sum())
    return float(sig[mask].sum()) / total if total > 0 else 0.0


@numba.njit(cache=True, nogil=True)
def _psum_block(a: np.ndarray, lo: int, n: int) -> float:  # pragma: no cover - compiled
    """numpy's pairwise summation of ``a[lo:lo + n]`` for ``n <= 128`` (8 accumulators)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    m = n - n % 8
    i = 8
    while i < m:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@numba.njit(cache=True, nogil=True)
def _psum(a: np.ndarray, lo: int, n: int) -> float:  # pragma: no cover - compiled
    """``a[lo:lo + n].sum()`` in numpy's pairwise order (the same rounding as ``ndarray.sum`` of a
    contiguous array): halves (the first a multiple of 8 long) down to blocks of 128, summed in the
    same tree, without recursion (a compiled recursive function cannot be cached)."""
    if n <= 128:
        return _psum_block(a, lo, n)
    s_lo = np.empty(128, np.int64)
    s_n = np.empty(128, np.int64)  # -1: add the two values on top of the value stack
    vals = np.empty(128)
    top, nv = 0, 0
    s_lo[0], s_n[0] = lo, n
    top = 1
    while top:
        top -= 1
        lo_k, n_k = s_lo[top], s_n[top]
        if n_k < 0:
            nv -= 1
            vals[nv - 1] = vals[nv - 1] + vals[nv]
        elif n_k <= 128:
            vals[nv] = _psum_block(a, lo_k, n_k)
            nv += 1
        else:
            n2 = n_k // 2
            n2 -= n2 % 8
            s_lo[top], s_n[top] = 0, -1
            s_lo[top + 1], s_n[top + 1] = lo_k + n2, n_k - n2
            s_lo[top + 2], s_n[top + 2] = lo_k, n2
            top += 3
    return vals[0]


@numba.njit(cache=True, nogil=True)
def _median(a: np.ndarray) -> float:  # pragma: no cover - compiled
    """``np.median`` of a 1-D array (NaN when empty)."""
    n = a.size
    if n == 0:
        return np.nan
    b = np.sort(a)
    if n % 2:
        return b[n // 2]
    return (b[n // 2 - 1] + b[n // 2]) / 2.0


@numba.njit(cache=True, nogil=True)
def _window_weight(d2, R2, r_out, taper):  # pragma: no cover - compiled
    """The window's weight at squared distance ``d2`` from its centre: a hard disc of radius^2 ``R2``
    when ``taper`` <= 0, else the raised-cosine ramp ``taper`` px wide ending at ``r_out``."""
    if taper <= 0:
        return 1.0 if d2 < R2 else 0.0
    x = (r_out - math.sqrt(d2)) / taper
    x = 0.0 if x < 0.0 else (1.0 if x > 1.0 else x)
    return 0.5 - 0.5 * math.cos(np.pi * x)


@numba.njit(cache=True, nogil=True)
def _kept(mask, nr, nc, a, b, u0, v0, pu, pv):  # pragma: no cover - compiled
    """The share of pixel (row ``a``, column ``b``) of the patch the centroid keeps: 0 when it is
    defective, else 1 minus the defects' bilinear coverage of its mirror image through (``pu``, ``pv``)
    (what is left out on one side of the centre is left out on the other: a symmetric shadow keeps
    its centre, to first order in the pixel grid)."""
    if mask[a * nc + b]:
        return 0.0
    mu = 2.0 * pu - float(u0 + b) - u0
    mv = 2.0 * pv - float(v0 + a) - v0
    b0, a0 = int(math.floor(mu)), int(math.floor(mv))
    fu, fv = mu - b0, mv - a0
    cover = 0.0
    for da in range(2):
        for db in range(2):
            aa, bb = a0 + da, b0 + db
            if 0 <= aa < nr and 0 <= bb < nc and mask[aa * nc + bb]:
                cover += (fv if da else 1.0 - fv) * (fu if db else 1.0 - fu)
    return 1.0 - cover if cover < 1.0 else 0.0


@numba.njit(cache=True, nogil=True)
def _good_at(t, mask, nr, nc, mu, mv):  # pragma: no cover - compiled
    """The patch's signal at (column ``mu``, row ``mv``), patch pixel units: bilinear over the four
    pixels around it that are not defective, their weights renormalised. Returns (value, ok); ok False
    when none of the four is a good pixel of the patch."""
    b0, a0 = int(math.floor(mu)), int(math.floor(mv))
    fu, fv = mu - b0, mv - a0
    acc, wsum = 0.0, 0.0
    for da in range(2):
        for db in range(2):
            aa, bb = a0 + da, b0 + db
            if 0 <= aa < nr and 0 <= bb < nc and not mask[aa * nc + bb]:
                wgt = (fv if da else 1.0 - fv) * (fu if db else 1.0 - fu)
                acc += wgt * t[aa, bb]
                wsum += wgt
    if wsum < 1e-9:
        return 0.0, False
    return acc / wsum, True


@numba.njit(cache=True, nogil=True)
def _mirror_removed(t, mask, nr, nc, u0, v0, pu, pv, raw, bg):  # pragma: no cover - compiled
    """What a centroid about (``pu``, ``pv``) must also leave out so that the defects it cannot see
    are left out symmetrically: for each defect in the window (window weight ``raw``), the signal at
    its mirror image through the centre (:func:`_good_at`) with the same weight. Returns the sums
    (weight, weight x u, weight x v) to subtract; a symmetric shadow then keeps its centre to second
    order (the bilinear signal), whatever the defect's offset from the centre."""
    s0, s1, s2 = 0.0, 0.0, 0.0
    for k in range(nr * nc):
        if mask[k] and raw[k] > 0:
            a, b = k // nc, k % nc
            mu = 2.0 * pu - float(u0 + b) - u0
            mv = 2.0 * pv - float(v0 + a) - v0
            tm, ok = _good_at(t, mask, nr, nc, mu, mv)
            if ok:
                c = raw[k] * (tm - bg)
                s0 += c
                s1 += c * (mu + u0)
                s2 += c * (mv + v0)
    return s0, s1, s2


@numba.njit(cache=True, nogil=True)
def _centroid(t, Lp, u0, v0, cu, cv, h, p0u, p0v, R, r_out, taper, ann_in, ann_out, n_u, n_v, others, other_r,
              poisson, i0_var, floor, has_mask, mask):  # pragma: no cover - compiled
    """The iterations of :func:`measure_shadow` on the patch ``t`` (of T) / ``Lp`` (of L) whose first pixel is
    (``u0``, ``v0``). Returns (code, u, v, integral, sigma, annulus max, moved, annulus rms): code 0 the
    window failed, 1 it drifted more than 1.5 px (u, v, integral and moved set), 2 measured.
    ``has_mask``: ``mask`` (the patch's defects, flattened) gives zero weight in the window to a defect
    and a share to the mirror of one (:func:`_kept`) and leaves defects out of the annulus."""
    nr, nc = t.shape
    n = nr * nc
    excl = np.zeros(n, np.bool_)
    if has_mask:
        for k in range(n):
            if mask[k]:
                excl[k] = True
    for k in range(others.shape[0]):
        ou, ov, rr = others[k, 0], others[k, 1], other_r[k]
        if abs(ou - cu) < h + rr + 2 and abs(ov - cv) < h + rr + 2:
            lim = (rr + 1.0) ** 2
            for a in range(nr):
                dv = float(v0 + a) - ov
                for b in range(nc):
                    du = float(u0 + b) - ou
                    if du * du + dv * dv < lim:
                        excl[a * nc + b] = True
    a_in2, a_out2, R2 = ann_in * ann_in, ann_out * ann_out, R * R
    win = np.empty(n)
    raw = np.zeros(n)
    w = np.empty(n)
    wu = np.empty(n)
    wv = np.empty(n)
    ann = np.empty(n)
    pu, pv = p0u, p0v
    bg, sw = 0.0, 0.0
    for it in range(8):
        na, nw = 0, 0
        for a in range(nr):
            dv = float(v0 + a) - pv
            for b in range(nc):
                du = float(u0 + b) - pu
                d2 = du * du + dv * dv
                k = a * nc + b
                wk = _window_weight(d2, R2, r_out, taper)
                if has_mask:
                    raw[k] = wk
                    if mask[k]:
                        wk = 0.0
                win[k] = wk
                if wk > 0:
                    nw += 1
                if d2 >= a_in2 and d2 < a_out2 and not excl[k]:
                    ann[na] = t[a, b]
                    na += 1
        if na < 8 or nw < 4:
            return 0, pu, pv, 0.0, np.nan, np.inf, np.inf, np.inf
        if it == 0 or it >= 2:
            bg = _median(ann[:na])
        for a in range(nr):
            for b in range(nc):
                k = a * nc + b
                w[k] = (t[a, b] - bg) * win[k]
        sw = _psum(w, 0, n)
        for a in range(nr):
            for b in range(nc):
                k = a * nc + b
                wu[k] = w[k] * float(u0 + b)
                wv[k] = w[k] * float(v0 + a)
        s_u, s_v = _psum(wu, 0, n), _psum(wv, 0, n)
        if has_mask:
            m0, m1, m2 = _mirror_removed(t, mask, nr, nc, u0, v0, pu, pv, raw, bg)
            sw, s_u, s_v = sw - m0, s_u - m1, s_v - m2
        if not sw > 0:
            return 0, pu, pv, 0.0, np.nan, np.inf, np.inf, np.inf
        nu, nv = s_u / sw, s_v / sw
        step = math.hypot(nu - pu, nv - pv)
        pu, pv = nu, nv
        if min(pu - r_out, pv - r_out) < -0.5 or pu + r_out > n_u - 0.5 or pv + r_out > n_v - 0.5:
            return 0, pu, pv, 0.0, np.nan, np.inf, np.inf, np.inf
        moved = math.hypot(pu - p0u, pv - p0v)
        if moved > 1.5:
            return 1, pu, pv, sw, np.nan, np.inf, moved, np.inf
        if step < 1e-4 and it >= 2:
            break
    # the final window and annulus
    na = 0
    lsel = np.empty(n)
    for a in range(nr):
        dv = float(v0 + a) - pv
        for b in range(nc):
            du = float(u0 + b) - pu
            d2 = du * du + dv * dv
            k = a * nc + b
            win[k] = _window_weight(d2, R2, r_out, taper)
            if has_mask and win[k] > 0:
                win[k] *= _kept(mask, nr, nc, a, b, u0, v0, pu, pv)
            if d2 >= a_in2 and d2 < a_out2 and not excl[k]:
                ann[na] = t[a, b] - bg
                lsel[na] = Lp[a, b]
                na += 1
    resid = ann[:na]
    ann_max = np.inf
    if na:
        ann_max = resid.max()
    # pixel noise: Poisson from I0, or the robust spread in the annulus, times exp(L - L_bg) inside
    var = np.empty(n)
    if poisson:
        for a in range(nr):
            for b in range(nc):
                x = Lp[a, b]
                x = -50.0 if x < -50.0 else (50.0 if x > 50.0 else x)
                var[a * nc + b] = math.exp(x) * i0_var
    else:
        s_bg = 1.4826 * _median(np.abs(resid - _median(resid)))
        lb = _median(lsel[:na])
        for a in range(nr):
            for b in range(nc):
                x = Lp[a, b] - lb
                x = 0.0 if x < 0.0 else (20.0 if x > 20.0 else x)
                var[a * nc + b] = s_bg ** 2 * math.exp(x)
    for a in range(nr):
        for b in range(nc):
            k = a * nc + b
            du = (float(u0 + b) - pu) * win[k]
            dv = (float(v0 + a) - pv) * win[k]
            wu[k] = var[k] * du * du
            wv[k] = var[k] * dv * dv
    su = math.sqrt(_psum(wu, 0, n)) / sw
    sv = math.sqrt(_psum(wv, 0, n)) / sw
    sig = math.sqrt(0.5 * (su * su + sv * sv) + floor * floor)
    ann_rms = np.inf
    if na:
        for k in range(na):
            w[k] = resid[k] * resid[k]
        ann_rms = math.sqrt(_psum(w, 0, na) / na)
    if has_mask:  # the integral of the whole window (interpolated values), for the consistency tests
        for a in range(nr):
            dv = float(v0 + a) - pv
            for b in range(nc):
                du = float(u0 + b) - pu
                k = a * nc + b
                w[k] = (t[a, b] - bg) * _window_weight(du * du + dv * dv, R2, r_out, taper)
        sw = _psum(w, 0, n)
    return 2, pu, pv, sw, sig, ann_max, math.hypot(pu - p0u, pv - p0v), ann_rms


def predict_status(pred: np.ndarray, radii: np.ndarray, shape, settings: DetectSettings):
    """Stage 5: (on the panel, merged) from the predicted centres and shadow radii.

    Parameters
    ----------
    pred : (M, 2) ndarray
        Predicted centres, px (NaN where not known).
    radii : (M,) ndarray
        Predicted shadow radii, px.
    shape : tuple of int
        The panel's (rows, cols).
    settings : DetectSettings
        Its ``merge_gap`` (px).

    Returns
    -------
    on : (M,) bool ndarray
        The shadow's disc and a pixel lie wholly on the panel.
    merged : (M,) bool ndarray
        On the panel and closer to another shadow than the sum of their radii plus ``merge_gap``.
    dd : (M, M) ndarray
        Distances between the predicted centres, px (1e9 on the diagonal).
    """
    n_v, n_u = shape
    M = len(pred)
    fin = np.all(np.isfinite(pred), 1)
    p = np.where(fin[:, None], pred, -1e9)
    r = radii + 1.0  # the shadow's disc and a pixel wholly on the panel (pixel edges at -0.5, n - 0.5)
    on = fin & (p[:, 0] - r >= -0.5) & (p[:, 0] + r <= n_u - 0.5) & (p[:, 1] - r >= -0.5) & (p[:, 1] + r <= n_v - 0.5)
    dd = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(M) * 1e9
    touch = dd < radii[:, None] + radii[None] + settings.merge_gap
    return on, touch.any(1) & on, dd


def usable_from_truth(orbit: Orbit, world: np.ndarray, diameters: np.ndarray, rule: ViewRule, labels: np.ndarray,
                      settings: DetectSettings | None = None) -> tuple[np.ndarray, np.ndarray]:
    """What a detection could find, from the true geometry: the yardstick of the tests and benches.

    A BB's shadow radius is its radius times its magnification over the pitch, widened by the
    obliquity (1 / cos of the ray's angle to the principal ray); it can be measured when
    :func:`predict_status` puts it on the panel (its disc and a pixel) and unmerged (no other shadow
    within ``merge_gap`` px) at its exact projection.

    Parameters
    ----------
    orbit : Orbit
        The true geometry (N views).
    world : (M, 3) ndarray
        The BBs as placed in the scan (mm).
    diameters : (M,) ndarray
        The BBs' diameters (mm).
    rule : ViewRule
        The BBs a view needs (:func:`cbctcal.camera.rule.view_rule`).
    labels : (M, 2) ndarray
        The BBs' (ring, index) labels.
    settings : DetectSettings, optional
        Its ``merge_gap`` (default :class:`DetectSettings`).

    Returns
    -------
    usable : (N,) bool ndarray
        The views ``rule`` accepts with the BBs that can be measured.
    good : (N, M) bool ndarray
        The BBs that can be measured in each view.
    """
    s = settings or DetectSettings()
    det = orbit.detector
    x = np.asarray(world, float)
    uv = orbit.project(x)
    xr = np.einsum("nij,mj->nmi", orbit.rotations(), x)
    p = orbit.params
    src = np.stack([p[:, 7], p[:, 8], p[:, 0]], -1)[:, None]
    depth = p[:, 0, None] - xr[..., 2]
    cos = depth / np.linalg.norm(xr - src, axis=-1)
    radii = np.asarray(diameters, float)[None] / 2 * p[:, 1, None] / depth / cos / (0.5 * (det.pitch_u + det.pitch_v))
    good = np.zeros(uv.shape[:2], bool)
    for i in range(len(orbit)):
        on, merged, _ = predict_status(uv[i], radii[i], det.shape, s)
        good[i] = on & ~merged
    return rule.usable(good, labels), good


def measure_centres(T, L, pred, radii, on, merged, dd, settings: DetectSettings, i0_var,
                    previous: tuple[dict, np.ndarray] | None = None, local=None,
                    expected: np.ndarray | None = None, defects: np.ndarray | None = None):
    """Stage 6: the sub-pixel centre of every BB predicted on the panel and not merged.

    ``previous`` = (measurements, predictions) of an earlier pass: a BB predicted within 0.2 px of
    where it was measured from keeps that measurement (the window re-centres to the same point).
    ``local`` = (per-BB direction of the projected axis through it, the direction ``T``'s opening
    used, the segment length px): where they differ the BB's background is opened locally.
    ``expected``: each BB's shadow integral (``mu 4/3 pi a r^2``, px units) to choose between the two.

    Parameters
    ----------
    T : (rows, cols) ndarray
        Background-free line integrals (``L`` minus :func:`background`).
    L : (rows, cols) ndarray
        Line integrals of the view.
    pred : (M, 2) ndarray
        Predicted centres, px.
    radii : (M,) ndarray
        Predicted shadow radii, px.
    on, merged : (M,) bool ndarray
        From :func:`predict_status`.
    dd : (M, M) ndarray
        Distances between the predicted centres, px (:func:`predict_status`).
    settings : DetectSettings
        Its ``window_margin``, ``window_taper`` and ``sigma_floor``.
    i0_var : float or None
        ``1 / i0`` (photons): the variance of a line integral at full transmission, for Poisson
        uncertainties; None: the noise is measured.
    previous : tuple of (dict, (M, 2) ndarray), optional
        An earlier pass' measurements and predictions.
    local : tuple, optional
        (per-BB axis directions rad, the opening's direction rad, the segment length px).
    expected : (M,) ndarray, optional
        The BBs' expected shadow integrals; without them the flatter annulus decides.
    defects : (rows, cols) bool ndarray, optional
        Defective pixels (True): zero weight in the centroids, left out of the annulus backgrounds
        (:func:`measure_shadow`). None: no defects (the measurement is then exactly as without the argument).

    Returns
    -------
    dict
        BB index -> its measurement (centre px, integral, one-sigma uncertainty px, annulus
        figures, distance moved from the prediction px, whether the window was usable).
    """
    s = settings
    meas: dict[int, _Meas] = {}
    for j in np.flatnonzero(on & ~merged):
        if previous is not None and j in previous[0] and np.hypot(*(pred[j] - previous[1][j])) < 0.2:
            meas[j] = previous[0][j]
            continue
        near = dd[j] < radii[j] + s.window_margin + 0.5 * s.window_taper + 2.5 + radii + 1.0
        floor = s.sigma_floor * (2.0 / radii[j]) ** 2
        Tj, o = T, np.zeros(2)
        if local is not None:
            # the opening keeps what is constant along its segment: the tube's walls along the axis'
            # image, but not the ramp of the tube's end (its rim) across it, which lifts the background
            # under a BB sitting on it. Where the background's gradient around the BB is not across
            # the axis, the BB's background is opened along the local iso-line of the background.
            ang = _iso_direction(L, pred[j], radii[j], s.window_margin + 0.5 * s.window_taper, local[1],
                                 pred[near], radii[near])
            if ang is not None:
                Tj, o = _local_background(L, pred[j], local[2], ang)
        m = measure_shadow(T, L, pred[j], radii[j], s.window_margin, pred[near], radii[near], i0_var, floor,
                           s.window_taper, defects)
        if Tj is not T:
            # the background that leaves the BB its own integral wins (an opening lifted by a ramp eats
            # part of the shadow; a ridge across the window adds to it)
            ml = measure_shadow(Tj, L[int(o[1]):int(o[1]) + Tj.shape[0], int(o[0]):int(o[0]) + Tj.shape[1]],
                                pred[j] - o, radii[j], s.window_margin, pred[near] - o, radii[near], i0_var, floor,
                                s.window_taper, None if defects is None else
                                defects[int(o[1]):int(o[1]) + Tj.shape[0], int(o[0]):int(o[0]) + Tj.shape[1]])
            better = (abs(math.log(max(ml.integral, 1e-12) / expected[j])) < abs(math.log(max(m.integral, 1e-12) / expected[j]))
                      if expected is not None else ml.annulus_rms < m.annulus_rms)
            if ml.ok and (not m.ok or better):
                ml.uv = ml.uv + o
                m = ml
        meas[j] = m
    return meas


def _iso_direction(L: np.ndarray, p: np.ndarray, r: float, margin: float, axis_angle: float | None,
                   others: np.ndarray = np.zeros((0, 2)), other_r: np.ndarray = np.zeros(0),
                   min_step: float = 0.02, min_turn: float = np.radians(5.0)) -> float | None:
    """Direction (rad from the v axis) along which the background around a BB is constant, from a
    plane fitted to ``L`` in a ring beyond the BB's window (other BBs masked); None when the
    background changes by less than ``min_step`` across the ring *along* ``axis_angle`` (the
    opening along the axis keeps it) or its iso-line is within ``min_turn`` of the axis."""
    if axis_angle is None:
        return None
    n_v, n_u = L.shape
    r1, r2 = r + margin + 1.5, r + margin + 5.0
    h = int(math.ceil(r2)) + 1
    cu, cv = int(round(p[0])), int(round(p[1]))
    u0, u1, v0, v1 = max(0, cu - h), min(n_u, cu + h + 1), max(0, cv - h), min(n_v, cv + h + 1)
    A, y = _ring_samples(np.ascontiguousarray(L[v0:v1, u0:u1], dtype=np.float64), u0, v0, float(p[0]), float(p[1]),
                         float(r1), float(r2), np.ascontiguousarray(others, dtype=np.float64).reshape(-1, 2),
                         np.ascontiguousarray(other_r, dtype=np.float64).reshape(-1))
    if len(y) < 20:
        return None
    (_, gu, gv), *_ = np.linalg.lstsq(A, y, rcond=None)
    along = abs(gu * math.sin(axis_angle) + gv * math.cos(axis_angle))  # the gradient along the axis' image
    if along * 2 * r2 < min_step:
        return None
    iso = math.atan2(-gv, gu)  # (du, dv) = (-gv, gu) is perpendicular to the gradient
    if abs(float(wrap_angle(2 * (iso - axis_angle)))) < 2 * min_turn:
        return None
    return iso


@numba.njit(cache=True, nogil=True)
def _ring_samples(Lp, u0, v0, pu, pv, r1, r2, others, other_r):  # pragma: no cover - compiled
    """The plane fit's samples of :func:`_iso_direction`: rows (1, du, dv) and the values of the patch
    ``Lp`` (first pixel (``u0``, ``v0``)) in the ring ``r1 <= d < r2`` about (``pu``, ``pv``), pixels
    within ``other_r + 2`` of another BB left out; in row-major order."""
    nr, nc = Lp.shape
    A = np.empty((nr * nc, 3))
    y = np.empty(nr * nc)
    lo2, hi2 = r1 * r1, r2 * r2
    k = 0
    for a in range(nr):
        dv = float(v0 + a) - pv
        for b in range(nc):
            du = float(u0 + b) - pu
            d2 = du * du + dv * dv
            if not (d2 >= lo2 and d2 < hi2):
                continue
            keep = True
            for m in range(others.shape[0]):
                ou, ov = others[m, 0], others[m, 1]
                if abs(ou - pu) > 1e-9 or abs(ov - pv) > 1e-9:
                    eu, ev = float(u0 + b) - ou, float(v0 + a) - ov
                    if not (eu * eu + ev * ev >= (other_r[m] + 2.0) ** 2):
                        keep = False
                        break
            if keep:
                A[k, 0], A[k, 1], A[k, 2] = 1.0, du, dv
                y[k] = Lp[a, b]
                k += 1
    return A[:k].copy(), y[:k].copy()


def _local_background(L: np.ndarray, p: np.ndarray, length: int, angle: float):
    """``L`` minus its opening along ``angle`` in a patch around ``p`` that holds the centroid's window,
    its annulus and half the segment on every side: (patch of T, (u, v) of the patch's first pixel)."""
    n_v, n_u = L.shape
    h = 12 + length // 2 + 2
    cu, cv = int(round(p[0])), int(round(p[1]))
    u0, u1, v0, v1 = max(0, cu - h), min(n_u, cu + h + 1), max(0, cv - h), min(n_v, cv + h + 1)
    patch = L[v0:v1, u0:u1]
    return patch - background(patch, length, angle), np.array([u0, v0], float)


def refit_centres(L: np.ndarray, uv: np.ndarray, found: np.ndarray, pred: np.ndarray, radii: np.ndarray,
                  psf_sigma: float, i0_var: float | None = None, defects: np.ndarray | None = None,
                  margin: float = 3.0, blurred_background: bool = True, base: np.ndarray | None = None,
                  crosstalk: float = 0.0):
    """The ``"model"`` centres of one view (:attr:`DetectSettings.centres`): every found BB's shadow
    refitted by :func:`cbctcal.detect.psf.fit_shadow` from its centroid, jointly with every other
    shadow (found: from its centroid; else from its prediction) whose fit window overlaps its own.
    A fit that fails keeps the centroid (counted).

    Parameters
    ----------
    L : (rows, cols) ndarray
        Line integrals of the view.
    uv : (M, 2) ndarray
        The centroid pass' centres, px (NaN where not found).
    found : (M,) bool ndarray
        The BBs to refit (the centroid pass' found ones).
    pred : (M, 2) ndarray
        Every BB's predicted centre, px (NaN where not known): the neighbours' starts.
    radii : (M,) ndarray
        Predicted shadow radii, px.
    psf_sigma : float
        The panel's PSF, px (:func:`cbctcal.detect.psf.estimate_psf`).
    i0_var : float or None
        ``1 / I0`` for Poisson weights; None: the noise's scale is measured.
    defects : (rows, cols) bool ndarray, optional
        Defective pixels (zero weight).
    margin : float, optional
        The fit's window margin beyond the shadow's radius, px (default 3).
    blurred_background : bool, optional
        As :func:`cbctcal.detect.psf.fit_shadow`.
    base : (rows, cols) ndarray, optional
        The known background (``L - T``: the opening along the phantom's axis), as
        :func:`cbctcal.detect.psf.fit_shadow`.
    crosstalk : float, optional
        The pixel-grid part of the PSF, px (:func:`cbctcal.detect.psf.fit_shadow`; default 0).

    Returns
    -------
    uv : (M, 2) ndarray
        The centres (the model's where its fit succeeded, else the centroid's).
    sigma : (M,) ndarray
        Their one-sigma uncertainties per coordinate, px (NaN where not given).
    fitted : (M,) bool ndarray
        The BBs whose model fit succeeded.
    chi2_red : (M,) ndarray
        Each fit's chi-square per degree of freedom (NaN where none).
    """
    from .psf import blur_variance, fit_shadow

    M = len(uv)
    out_uv = np.array(uv, float)
    out_sig = np.full(M, np.nan)
    fitted = np.zeros(M, bool)
    chi = np.full(M, np.nan)
    start = np.where(np.asarray(found, bool)[:, None], uv, pred)
    fin = np.all(np.isfinite(start), 1) & np.isfinite(radii)
    reach = margin + 1.5 * math.sqrt(blur_variance(psf_sigma, crosstalk))
    for j in np.flatnonzero(found):
        if not fin[j]:
            continue
        d = np.hypot(*(start - start[j]).T)
        grp = [j] + [k for k in np.flatnonzero(fin & (d < radii[j] + radii + 2 * reach)) if k != j]
        free = np.zeros(len(grp), bool)
        free[0] = True
        ft = fit_shadow(L, start[grp], radii[grp], psf_sigma, i0_var=i0_var, defects=defects, margin=margin,
                        free_radius=free, blurred_background=blurred_background, base=base, crosstalk=crosstalk)
        if ft.ok:
            out_uv[j] = ft.uv[0]
            out_sig[j] = ft.sigma[0]
            fitted[j] = True
            chi[j] = ft.chi2_red
    return out_uv, out_sig, fitted, chi
