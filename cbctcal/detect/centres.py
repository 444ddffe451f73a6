"""Stages 5 and 6: :func:`predict_status` (outside, merged) and :func:`measure_centres` (windowed
centroid with an annulus-median background and a propagated uncertainty); :func:`usable_from_truth`
counts what a perfect detector could use (docs/DETECT.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..calib.common import ViewRule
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


def _measure(T: np.ndarray, L: np.ndarray, p0: np.ndarray, r: float, margin: float, others: np.ndarray,
             other_r: np.ndarray, i0_var: float | None, floor: float, taper: float = 0.0) -> _Meas:
    """Windowed centroid of T around p0 with an annulus-median background, re-centred to convergence.

    The window has radius ``r + margin``, its edge a raised-cosine ramp ``taper`` px wide centred
    there (weight 1 inside ``r + margin - taper/2``, 0 beyond ``r + margin + taper/2``); the
    annulus (from 0.5 px beyond the window to 1.5 px further) gives the local background (median) and
    the noise, pixels near ``others`` (other BBs) excluded.
    """
    n_v, n_u = T.shape
    R = r + margin
    if np.all(np.isfinite(p0)):  # near the panel's edge the window shrinks (to r + 0.5 px at least)
        edge = min(p0[0] + 0.5, p0[1] + 0.5, n_u - 0.5 - p0[0], n_v - 0.5 - p0[1]) - 0.25
        if R + 0.5 * taper > edge:
            taper = min(taper, max(0.0, 2.0 * (edge - (r + 0.5))))
            R = min(R, edge - 0.5 * taper)
    r_out = R + 0.5 * taper  # weight 1 inside R - taper / 2, 0 beyond r_out
    ann_in = r_out + 0.5
    ann_out = ann_in + 1.5

    def cut(q):  # the window about q would be cut by the panel's edge
        return min(q[0] - r_out, q[1] - r_out) < -0.5 or q[0] + r_out > n_u - 0.5 or q[1] + r_out > n_v - 0.5

    def window(d2):
        if taper <= 0:
            return (d2 < R * R).astype(float)
        x = np.clip((r_out - np.sqrt(d2)) / taper, 0.0, 1.0)
        return 0.5 - 0.5 * np.cos(np.pi * x)

    bad = _Meas(np.array(p0, float), 0.0, np.nan, np.inf, np.inf, False)
    if not np.all(np.isfinite(p0)) or not math.isfinite(r) or R < r + 0.5:
        return bad
    h = int(math.ceil(ann_out + 1.5))
    cu, cv = int(round(p0[0])), int(round(p0[1]))
    # the window itself must be on the panel (checked again as it is re-centred); the annulus may be cut
    if cut(p0):
        return bad
    u0, u1, v0, v1 = max(0, cu - h), min(n_u, cu + h + 1), max(0, cv - h), min(n_v, cv + h + 1)
    t = T[v0:v1, u0:u1]
    uu = np.arange(u0, u1, dtype=float)[None, :]
    vv = np.arange(v0, v1, dtype=float)[:, None]
    if len(others):
        o = np.asarray(others, float)
        keep = (np.abs(o[:, 0] - cu) < h + other_r + 2) & (np.abs(o[:, 1] - cv) < h + other_r + 2)
        o, ro = o[keep], np.asarray(other_r, float)[keep]
        excl = np.zeros(t.shape, bool)
        for (ou, ov), rr in zip(o, ro):
            excl |= (uu - ou) ** 2 + (vv - ov) ** 2 < (rr + 1.0) ** 2
    else:
        excl = np.zeros(t.shape, bool)
    p = np.array(p0, float)
    bg = None
    for it in range(8):
        d2 = (uu - p[0]) ** 2 + (vv - p[1]) ** 2
        win = window(d2)
        ann = (d2 >= ann_in * ann_in) & (d2 < ann_out * ann_out) & ~excl
        if ann.sum() < 8 or (win > 0).sum() < 4:
            return bad
        if bg is None or it >= 2:
            bg = float(np.median(t[ann]))
        w = (t - bg) * win
        sw = w.sum()
        if not sw > 0:
            return bad
        new = np.array([(w * uu).sum() / sw, (w * vv).sum() / sw])
        step = math.hypot(*(new - p))
        p = new
        if cut(p):
            return bad
        if math.hypot(*(p - p0)) > 1.5:  # drifting away: not this BB's shadow
            return _Meas(p, float(sw), np.nan, np.inf, float(math.hypot(*(p - p0))), True)
        if step < 1e-4 and it >= 2:
            break
    d2 = (uu - p[0]) ** 2 + (vv - p[1]) ** 2
    win = window(d2)
    ann = (d2 >= ann_in * ann_in) & (d2 < ann_out * ann_out) & ~excl
    resid = t[ann] - bg
    ann_max = float(resid.max()) if resid.size else np.inf
    # pixel noise: Poisson from I0, or the robust spread in the annulus, times exp(L - L_bg) inside
    Lp = L[v0:v1, u0:u1]
    if i0_var is not None:
        var = np.exp(np.clip(Lp, -50, 50)) * i0_var
    else:
        s_bg = 1.4826 * float(np.median(np.abs(resid - np.median(resid))))
        lb = float(np.median(Lp[ann]))
        var = s_bg ** 2 * np.exp(np.clip(Lp - lb, 0, 20))
    du, dv = (uu - p[0]) * win, (vv - p[1]) * win
    su = math.sqrt(float((var * du * du).sum())) / sw
    sv = math.sqrt(float((var * dv * dv).sum())) / sw
    sig = math.sqrt(0.5 * (su * su + sv * sv) + floor * floor)
    ann_rms = float(np.sqrt(np.mean(resid ** 2))) if resid.size else np.inf
    return _Meas(p, float(sw), sig, ann_max, float(math.hypot(*(p - p0))), True, ann_rms)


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
        The BBs a view needs (:func:`cbctcal.calib.common.view_rule`).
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
                    expected: np.ndarray | None = None):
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
        m = _measure(T, L, pred[j], radii[j], s.window_margin, pred[near], radii[near], i0_var, floor, s.window_taper)
        if Tj is not T:
            # the background that leaves the BB its own integral wins (an opening lifted by a ramp eats
            # part of the shadow; a ridge across the window adds to it)
            ml = _measure(Tj, L[int(o[1]):int(o[1]) + Tj.shape[0], int(o[0]):int(o[0]) + Tj.shape[1]], pred[j] - o,
                          radii[j], s.window_margin, pred[near] - o, radii[near], i0_var, floor, s.window_taper)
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
    vv, uu = np.mgrid[v0:v1, u0:u1]
    du, dv = uu - p[0], vv - p[1]
    d2 = du * du + dv * dv
    ring = (d2 >= r1 * r1) & (d2 < r2 * r2)
    for (ou, ov), rr in zip(np.asarray(others, float).reshape(-1, 2), np.asarray(other_r, float).reshape(-1)):
        if abs(ou - p[0]) > 1e-9 or abs(ov - p[1]) > 1e-9:
            ring &= (uu - ou) ** 2 + (vv - ov) ** 2 >= (rr + 2.0) ** 2
    if ring.sum() < 20:
        return None
    A = np.stack([np.ones(ring.sum()), du[ring], dv[ring]], 1)
    (_, gu, gv), *_ = np.linalg.lstsq(A, L[v0:v1, u0:u1][ring], rcond=None)
    along = abs(gu * math.sin(axis_angle) + gv * math.cos(axis_angle))  # the gradient along the axis' image
    if along * 2 * r2 < min_step:
        return None
    iso = math.atan2(-gv, gu)  # (du, dv) = (-gv, gu) is perpendicular to the gradient
    if abs(float(wrap_angle(2 * (iso - axis_angle)))) < 2 * min_turn:
        return None
    return iso


def _local_background(L: np.ndarray, p: np.ndarray, length: int, angle: float):
    """``L`` minus its opening along ``angle`` in a patch around ``p`` that holds the centroid's window,
    its annulus and half the segment on every side: (patch of T, (u, v) of the patch's first pixel)."""
    n_v, n_u = L.shape
    h = 12 + length // 2 + 2
    cu, cv = int(round(p[0])), int(round(p[1]))
    u0, u1, v0, v1 = max(0, cu - h), min(n_u, cu + h + 1), max(0, cv - h), min(n_v, cv + h + 1)
    patch = L[v0:v1, u0:u1]
    return patch - background(patch, length, angle), np.array([u0, v0], float)
