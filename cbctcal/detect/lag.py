"""The panel's first-frame lag left in the projections, measured from the scan itself
(``DetectSettings(lag="auto")``, ``cbctcal detect --lag auto``; docs/DETECT.md, "Lag left in the projections").

A flat panel reads out, in each frame, a fraction of the frames before (its lag, docs/INTEROP.md):
with one coefficient ``a``, the frame read is ``y_n = (1 - a) x_n + a x_(n-1)`` (the model
:class:`~cbctcal.importers.corrections.LagCorrection` inverts). Once the BBs are found and labelled,
the ghost of BB ``b``'s shadow of view ``n - 1`` sits in view ``n`` at ``b``'s previous position.
In transmission over the local background, ``t = exp(-T)`` (``T`` the background-free line
integrals, :func:`~cbctcal.detect.find_candidates`), where view ``n`` has no shadow of its own
(``x_n = 1``) its deficit is

    ``d_n = 1 - t_n = a (1 - x_(n-1))``,   ``1 - x_(n-1) ~= ((1 - t_(n-1)) - a (1 - t_(n-2))) / (1 - a)``

(the previous frame with its own lag removed, to first order). ``a`` is fitted over the pixels of
every found BB's previous shadow and a ring about it, more than :data:`LAG_MARGIN_PX` beyond every
predicted shadow of view ``n`` and not defective, over all pairs of consecutive usable views, by
instrumental variables (the instrument the previous shadow's noise-free model, :func:`ghost_sums`:
least squares on the noisy previous frame, which shares the flat field's fixed pattern with the
current one, is biased) and a fixed point (the regressor depends on ``a`` through the second term).
Its standard error is the larger of the pixels' (the residuals' scatter) and the views' (the
scatter of the per-pair estimates about the mean, which also holds the errors that vary from view
to view). The views must be in acquisition order: they are taken in scan order.

It is corrected when it is significant (:data:`LAG_SIGNIFICANCE` standard errors) and at least
:data:`LAG_FLOOR`: the projections are corrected in transmission by
:class:`~cbctcal.importers.corrections.LagCorrection`'s recursion, view by view in scan order
(:class:`LagCorrectedFrames`), and every usable view is detected again from its own matrix
(:func:`remeasure`); the lag left is then measured on the corrected projections and, when
significant, the projections are corrected with the sum and measured once more (the first estimate
reads ~5 % low on itk-rtk scans). A scan imported with ``--lag`` (recorded in its ``/import`` settings) is not
corrected again: the estimate is then of the lag left after the import's correction, reported only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.ndimage import map_coordinates

from ..geometry import project_points
from ..importers.common import ImportFormatError
from ..measured import BB_FOUND
from ..results import Result
from .candidates import find_candidates, to_line_integral
from .matrices import axis_angle, radii_from_P
from .remeasure import REMEASURE_MAX_MOVE_PX, remeasure  # noqa: F401 (re-exported: lag's remeasure)

#: Pixels of a previous shadow count as "away from the current shadows" when farther than a current
#: shadow's predicted radius plus this (px) from its predicted centre (its edge, partial pixels, blur).
LAG_MARGIN_PX = 2.0
#: ... and nearer the previous shadow's centre than its radius plus this (px): the shadow and a ring
#: of background about it, which sets each ghost's own background offset.
LAG_GHOST_RING_PX = 3.0
#: The estimate is corrected when it is at least this many standard errors above 0 ...
LAG_SIGNIFICANCE = 3.0
#: ... and at least this (a lag below it moves a centroid by < 0.3 % of the step between views).
LAG_FLOOR = 0.003
#: An estimate needs this many ghost pixels and this many pairs of consecutive usable views.
LAG_MIN_PIXELS, LAG_MIN_PAIRS = 200, 3


@dataclass
class LagEstimate(Result):
    """The lag coefficient measured from a scan's ghosts, and what detection did with it.

    Attributes
    ----------
    a : float or None
        The one-coefficient lag ``a`` (fraction of the previous frame read out in each frame);
        None when there was too little to measure it from.
    sigma : float or None
        Its standard error (the larger of ``sigma_pixels`` and ``sigma_views``).
    sigma_pixels, sigma_views : float or None
        The standard error from the pixels' residuals and from the per-view estimates' scatter.
    pixels, pairs : int
        Ghost pixels and pairs of consecutive usable views used.
    applied : bool
        Whether the projections were corrected with ``a`` and the centres measured again.
    why : str
        Why (or why not), in words.
    imported : list of float or None
        The lag coefficients the import corrected (``cbctcal import --lag``), None when it did not.
    remeasured, kept : int
        When applied: the usable views measured again on the corrected projections, and those whose
        new measurement was not taken (not usable, or labels that moved: the first measurement kept).
    first, residual, residual_sigma : float or None
        When applied: the first estimate, and the lag measured on the projections corrected with it
        (with its standard error); ``a`` is their sum when the residual is significant.
    model, rule : str
        The lag model measured and the rule that decides a correction, in words.
    """

    a: float | None
    sigma: float | None
    sigma_pixels: float | None = None
    sigma_views: float | None = None
    pixels: int = 0
    pairs: int = 0
    applied: bool = False
    why: str = ""
    imported: list | None = None
    remeasured: int = 0
    kept: int = 0
    first: float | None = None
    residual: float | None = None
    residual_sigma: float | None = None
    model: str = "y_n = (1 - a) x_n + a x_(n-1), views in scan order taken as acquisition order"
    rule: str = f"corrected when a >= {LAG_SIGNIFICANCE:g} sigma and a >= {LAG_FLOOR:g}"

    @property
    def significant(self) -> bool:
        """``a`` is at least :data:`LAG_SIGNIFICANCE` standard errors and at least :data:`LAG_FLOOR`."""
        return (self.a is not None and self.sigma is not None and self.a >= LAG_FLOOR
                and self.a >= LAG_SIGNIFICANCE * self.sigma)

    def line(self) -> str:
        """One line for ``cbctcal detect``'s output.

        Returns
        -------
        str
            The estimate, its error and what was done.
        """
        if self.a is None:
            return f"lag: not measured ({self.why})"
        what = "corrected" if self.applied else "not corrected"
        return (f"lag: a = {100 * self.a:.2f} % +/- {100 * self.sigma:.2f} % from {self.pixels} ghost pixels of "
                f"{self.pairs} view pairs; {what} ({self.why})")


# the per-pair sums: d z, r1 z, r2 z, z z, d d, d r1, d r2, r1 r1, r1 r2, r2 r2, degrees of freedom
_NS = 11


def shadow_model(rho2: np.ndarray, radius: float, peak: float) -> np.ndarray:
    """A sphere's shadow as a deficit, ``1 - exp(-peak sqrt(1 - rho^2 / radius^2))``, averaged over
    each pixel (3 x 3 samples, +/- 1/3 px along u and v).

    Parameters
    ----------
    rho2 : tuple of ndarray
        ``(du, dv)``: the pixels' offsets from the shadow's centre, px.
    radius : float
        The shadow's radius, px.
    peak : float
        The central line integral ``mu d``.

    Returns
    -------
    ndarray
        The deficit, 0 outside the shadow.
    """
    du, dv = rho2
    out = np.zeros(np.shape(du))
    for su in (-1 / 3, 0.0, 1 / 3):
        for sv in (-1 / 3, 0.0, 1 / 3):
            q = 1.0 - ((du + su) ** 2 + (dv + sv) ** 2) / radius ** 2
            out += -np.expm1(-peak * np.sqrt(np.clip(q, 0.0, None)))
    return out / 9.0


def ghost_sums(d_cur: np.ndarray, d_prev: np.ndarray, d_prev2: np.ndarray | None, cur_uv: np.ndarray,
               cur_radii: np.ndarray, prev_uv: np.ndarray, prev_radii: np.ndarray, prev_peaks: np.ndarray,
               defects: np.ndarray | None = None, prev_index: Sequence[int] | None = None) -> np.ndarray:
    """The sums of one pair of consecutive views over the ghost pixels (:func:`solve_lag`).

    Each found BB of view ``n - 1`` makes a group: the pixels within its previous shadow's radius
    plus :data:`LAG_GHOST_RING_PX` of its previous centre (the shadow and a ring of background
    around it) that lie more than :data:`LAG_MARGIN_PX` beyond every predicted shadow of view ``n``,
    not defective and in no earlier group. Within a group every quantity is taken about its mean
    (each BB its own background offset: the background removal's opening leaves ``T`` a little
    positive where there is noise).

    The regressors ``r1 = d_(n-1)``, ``r2 = d_(n-2)`` are noisy themselves, and share the flat
    field's fixed pattern with ``d_n`` (every frame is divided by the same mean flat): least
    squares on them is biased (measured on lag-free scans: a ~ +0.015 at I0 3e3 with 16 flats,
    +0.004 with 400; corrected for the regressors' noise, ~6 % low at I0 3e4). The fit is
    therefore an instrumental-variable one: the instrument ``z`` is the previous shadow's noise-free
    model (:func:`shadow_model` at the projected centre, predicted radius, ``mu d``), independent of
    every frame's noise and of the flat's: ``E[sum d z] = a E[sum rho z]`` whatever the model's
    shape errors (they cost precision, not bias).

    Parameters
    ----------
    d_cur, d_prev, d_prev2 : (rows, cols) ndarray
        The deficits ``1 - exp(-T)`` of views ``n``, ``n - 1`` and ``n - 2`` (``d_prev2`` None:
        no usable view ``n - 2``, taken as 0).
    cur_uv, cur_radii : (M, 2), (M,) ndarray
        Every BB's predicted centre and shadow radius in view ``n`` (px; NaN: none).
    prev_uv, prev_radii, prev_peaks : (K, 2), (K,), (K,) ndarray
        The found BBs' centres (as the view's matrix projects them: independent of each shadow's own
        noise), radii and central line integrals ``mu d`` in view ``n - 1``.
    defects : (rows, cols) bool ndarray, optional
        Pixels left out.
    prev_index : sequence of int, optional
        The BB (index into ``cur_uv``) of each previous shadow. Given, every pixel is paired with
        its mirror image through that BB's current centre (bilinear) and each quantity taken as the
        difference: the current shadow's own tails beyond the margin (the panel's blur: with
        1 px the unpaired estimate reads a = 1.3 % on a lag-free scan) are the same on both sides,
        the ghost only on the trailing one. Pixels whose mirror is off the panel, defective or
        within another BB's current shadow are left out.

    Returns
    -------
    ndarray (11,)
        ``sum d z, r1 z, r2 z, z z, d d, d r1, d r2, r1 r1, r1 r2, r2 r2`` (each about its group's
        mean) and the degrees of freedom; ``d`` the current deficit.
    """
    rows, cols = d_cur.shape
    used = np.zeros((rows, cols), bool) if defects is None else defects.copy()
    cur = [(u, v, r + LAG_MARGIN_PX) for (u, v), r in zip(cur_uv, cur_radii)
           if np.isfinite(u) and np.isfinite(v) and np.isfinite(r)]
    out = np.zeros(_NS)
    cur_idx = [j for j, ((u, v), r) in enumerate(zip(cur_uv, cur_radii))
               if np.isfinite(u) and np.isfinite(v) and np.isfinite(r)]
    cur_of = prev_index if prev_index is not None else [-1] * len(prev_uv)
    mirror_uv = np.asarray(cur_uv, float)[list(prev_index)] if prev_index is not None else None
    for g, ((u, v), r, pk) in enumerate(zip(prev_uv, prev_radii, prev_peaks)):
        if not (np.isfinite(u) and np.isfinite(v) and np.isfinite(r) and r > 0):
            continue
        R = r + LAG_GHOST_RING_PX
        c0, c1 = max(0, int(np.floor(u - R))), min(cols, int(np.ceil(u + R)) + 1)
        r0, r1_ = max(0, int(np.floor(v - R))), min(rows, int(np.ceil(v + R)) + 1)
        if c0 >= c1 or r0 >= r1_:
            continue
        vv, uu = np.mgrid[r0:r1_, c0:c1]
        m = ((uu - u) ** 2 + (vv - v) ** 2 <= R * R) & ~used[r0:r1_, c0:c1]
        for cu, cv, cR in cur:
            if abs(cu - u) <= R + cR and abs(cv - v) <= R + cR:
                m &= (uu - cu) ** 2 + (vv - cv) ** 2 > cR * cR
        if m.sum() < 8:
            continue
        used[r0:r1_, c0:c1] |= m
        d = d_cur[r0:r1_, c0:c1][m]
        a1 = d_prev[r0:r1_, c0:c1][m]
        a2 = d_prev2[r0:r1_, c0:c1][m] if d_prev2 is not None else np.zeros_like(a1)
        z = shadow_model((uu[m] - u, vv[m] - v), r, pk)
        ok = np.isfinite(d) & np.isfinite(a1) & np.isfinite(a2)
        if mirror_uv is not None:
            # the same pixels mirrored through the BB's current centre: the current shadow's tails
            # (blur, its window) are the same there, the ghost is not (lag is causal: the mirror is
            # where the next view's shadow will be); every quantity is taken as the difference
            mu_, mv_ = mirror_uv[g]
            if not (np.isfinite(mu_) and np.isfinite(mv_)):
                continue
            pu, pv = 2 * mu_ - uu[m], 2 * mv_ - vv[m]
            inside = (pu >= 0) & (pu <= cols - 1) & (pv >= 0) & (pv <= rows - 1)
            for j, (cu, cv, cR) in enumerate(cur):
                if cur_idx[j] != cur_of[g]:
                    inside &= (pu - cu) ** 2 + (pv - cv) ** 2 > cR * cR
            if defects is not None:
                inside &= ~defects[np.clip(np.rint(pv).astype(int), 0, rows - 1),
                                   np.clip(np.rint(pu).astype(int), 0, cols - 1)]
            coords = np.array([np.clip(pv, 0, rows - 1), np.clip(pu, 0, cols - 1)])
            d = d - map_coordinates(d_cur, coords, order=1)
            a1 = a1 - map_coordinates(d_prev, coords, order=1)
            if d_prev2 is not None:
                a2 = a2 - map_coordinates(d_prev2, coords, order=1)
            z = z - shadow_model((pu - u, pv - v), r, pk)
            ok &= inside & np.isfinite(d) & np.isfinite(a1) & np.isfinite(a2)
        if ok.sum() < 8 or not np.any(z[ok] > 0):
            continue
        d, a1, a2, z = (x[ok] - x[ok].mean() for x in (d, a1, a2, z))
        out += np.array([d @ z, a1 @ z, a2 @ z, z @ z, d @ d, d @ a1, d @ a2, a1 @ a1, a1 @ a2, a2 @ a2,
                         float(d.size - 1)])
    return out


def solve_lag(sums: np.ndarray, iterations: int = 8) -> tuple[float, float, float]:
    """The lag coefficient from the per-pair sums of :func:`ghost_sums`: the instrumental-variable
    solution of ``sum d z = a sum rho(a) z``, ``rho(a) = (r1 - a r2) / (1 - a)``, by fixed point.

    Parameters
    ----------
    sums : (P, 11) ndarray
        One row per pair of consecutive views.
    iterations : int, optional
        Fixed-point iterations (8 converge to 1e-9 at a < 0.2).

    Returns
    -------
    a, sigma_pixels, sigma_views : float
        The estimate and its standard error from the pixels' residuals (``s^2 sum z^2 / (sum rho
        z)^2``) and from the scatter of the per-pair estimates (NaN with one pair); all NaN when the
        instrument does not see the regressor.
    """
    S = np.asarray(sums, float).reshape(-1, _NS)
    T = S.sum(axis=0)
    nan = float("nan")
    a = 0.0
    for _ in range(iterations):
        srz = (T[1] - a * T[2]) / (1 - a)
        if not srz > 0:
            return nan, nan, nan
        a = T[0] / srz
        if not -0.5 < a < 0.9:
            return nan, nan, nan
    srz = (T[1] - a * T[2]) / (1 - a)
    sdr = (T[5] - a * T[6]) / (1 - a)
    srr = (T[7] - 2 * a * T[8] + a * a * T[9]) / (1 - a) ** 2
    resid = max(T[4] - 2 * a * sdr + a * a * srr, 0.0)
    s_pix = float(np.sqrt(resid / max(T[10] - 1, 1) * T[3]) / srz)
    w = (S[:, 1] - a * S[:, 2]) / (1 - a)  # sum rho z per pair: its estimate is sum d z / w
    use = w > 0
    if use.sum() >= 2:
        av = S[use, 0] / w[use]
        # the pair estimates' weighted scatter about a (weights w^2 / sum z^2: each pair's inverse variance)
        wt = w[use] ** 2 / np.maximum(S[use, 3], 1e-300)
        s_view = float(np.sqrt(np.sum(wt * (av - a) ** 2) / ((use.sum() - 1) * wt.sum())))
    else:
        s_view = nan
    return float(a), s_pix, s_view


def _deficit(img: np.ndarray, r, model, s, kind: str, i0: float | None, c_ax, axis_dir):
    """A usable view's deficit ``1 - exp(-T)`` over its background and its BBs' shadow radii."""
    L = to_line_integral(img, kind, i0)
    radii = radii_from_P(r.P, model.world, model.diameters)
    T = find_candidates(L, model, radii, s, axis_angle(r.P, c_ax, axis_dir)).T
    return -np.expm1(-T), radii


def estimate_lag(frames, results: list, model, s, kind: str, i0: float | None,
                 defects: np.ndarray | None = None) -> LagEstimate:
    """Measure the lag coefficient from the ghosts of the previous view's shadows (the module's method).

    Parameters
    ----------
    frames : indexable
        The projections, ``frames[i]`` view ``i`` (views in acquisition order).
    results : list of ViewResult
        Every view's detection (the usable ones are used; their found BBs make the ghosts, all
        their predicted BBs the shadows avoided).
    model : PhantomModel
        The phantom.
    s : DetectSettings
        The thresholds (the background removal's).
    kind : str
        ``"intensity"`` or ``"line_integral"``.
    i0 : float or None
        Unattenuated intensity.
    defects : (rows, cols) bool ndarray, optional
        Defective pixels, left out.

    Returns
    -------
    LagEstimate
        ``a`` and its errors (``applied`` False; the caller decides).
    """
    axis_dir = model.phantom.pose.apply_dir(np.array([0.0, 1.0, 0.0]))
    c_ax = model.phantom.pose.apply(model.centre[None])[0]
    peaks = model.phantom.bb_mu * np.asarray(model.diameters, float)
    rows: list[np.ndarray] = []
    run: list[tuple] = []  # the last consecutive usable views: (deficit, found uv, radii, peaks)
    for i, r in enumerate(results):
        img = frames[i] if r is not None and r.usable else None
        if img is None or not np.all(np.isfinite(img)):
            run = []
            continue
        d, radii = _deficit(img, r, model, s, kind, i0, c_ax, axis_dir)
        found = r.status == BB_FOUND
        pred = project_points(r.P, model.world)
        if run:
            prev = run[-1]
            prev2 = run[-2][0] if len(run) >= 2 else None
            sm = ghost_sums(d, prev[0], prev2, pred, radii, prev[1], prev[2], prev[3], defects, prev[4])
            if sm[10] > 0:
                rows.append(sm)
        # the ghosts are placed by the view's matrix (all its BBs), not by each BB's own centroid: a
        # centroid leans toward its own pixels' noise, which would correlate the instrument with r1
        run = (run + [(d, pred[found], radii[found], peaks[found], np.flatnonzero(found))])[-2:]
    pixels = int(sum(x[10] for x in rows))
    if len(rows) < LAG_MIN_PAIRS or pixels < LAG_MIN_PIXELS:
        return LagEstimate(None, None, pixels=pixels, pairs=len(rows),
                           why=f"too few ghosts: {pixels} pixels in {len(rows)} pairs of consecutive usable views "
                               f"(needs {LAG_MIN_PIXELS} in {LAG_MIN_PAIRS})")
    a, sp, sv = solve_lag(np.array(rows))
    if not np.isfinite(a):
        return LagEstimate(None, None, pixels=pixels, pairs=len(rows), why="the ghosts' instrument does not see them")
    sig = max(sp, sv) if np.isfinite(sv) else sp
    return LagEstimate(a, sig, sp, sv if np.isfinite(sv) else None, pixels, len(rows))


class LagCorrectedFrames:
    """The projections with a lag ``a`` removed, view by view in scan order (the recursion of
    :class:`~cbctcal.importers.corrections.LagCorrection` on the transmission ``exp(-L)`` or the
    intensity, both proportional to the panel's dark-subtracted signal).

    Indexing ``frames[i]`` runs the recursion up to view ``i``; going back to an earlier view
    starts it again from view 0. A view with non-finite pixels is passed on as it is and starts the
    recursion again after it.

    Parameters
    ----------
    frames : indexable
        The projections as read, ``frames[i]`` (rows, cols).
    n : int
        The number of views.
    coefficients : sequence of float
        The lag coefficients (``a1, ...``).
    kind : str
        ``"intensity"`` or ``"line_integral"``.
    """

    def __init__(self, frames, n: int, coefficients: Sequence[float], kind: str):
        self.frames, self.n, self.a, self.kind = frames, n, tuple(coefficients), kind
        self._restart()

    def _restart(self):
        from ..importers.corrections import LagCorrection

        self._corr = LagCorrection(self.a)
        self._next, self._last = 0, None

    def __getitem__(self, i: int) -> np.ndarray:
        if not 0 <= i < self.n:
            raise IndexError(i)
        if self._last is not None and self._last[0] == i:
            return self._last[1]
        if i < self._next:
            self._restart()
        while self._next <= i:
            k = self._next
            img = np.asarray(self.frames[k], float)
            if not np.all(np.isfinite(img)):
                out = img
                self._corr = type(self._corr)(self.a)
            elif self.kind == "line_integral":
                out = -np.log(np.maximum(self._corr.apply(np.exp(-img)), 1e-300))
            else:
                out = self._corr.apply(img)
            self._next, self._last = k + 1, (k, out)
        return self._last[1]


def lag_step(results: list, frames, n: int, nominal, model, s, kind: str, i0: float | None, grid,
             defects: np.ndarray | None = None, imported: Sequence[float] | None = None):
    """``lag="auto"``: measure the lag (:func:`estimate_lag`) and, when significant and not already
    corrected at import, correct the projections and measure every usable view again.

    Parameters
    ----------
    results : list of ViewResult
        The views' detections (updated in place when corrected).
    frames : indexable
        The projections as read.
    n : int
        The number of views.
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
        The pose-free start's grid.
    defects : (rows, cols) bool ndarray, optional
        Defective pixels.
    imported : sequence of float, optional
        The lag coefficients the import corrected (``cbctcal import --lag``).

    Returns
    -------
    estimate : LagEstimate
        What was measured and done.
    frames : indexable
        The projections detection goes on with (the corrected ones when corrected).
    """
    est = estimate_lag(frames, results, model, s, kind, i0, defects)
    est.imported = [float(x) for x in imported] if imported else None
    if est.a is None:
        return est, frames
    sig_txt = f"{est.a / est.sigma:.1f} sigma" if est.sigma else "no error"
    if imported:
        est.why = (f"the import corrected lag ({','.join(f'{x:g}' for x in imported)}): this is the lag left after it "
                   f"({sig_txt}), not corrected again")
        return est, frames
    if not est.significant:
        est.why = (f"not significant: {sig_txt}, floor {LAG_FLOOR:g}" if est.a < LAG_SIGNIFICANCE * est.sigma
                   else f"below the floor {LAG_FLOOR:g} ({sig_txt})")
        return est, frames
    try:
        corrected = LagCorrectedFrames(frames, n, (est.a,), kind)
    except ImportFormatError as e:  # check_lag refuses it (an unstable inverse, a >= 0.5): not corrected
        est.why = f"{sig_txt}, but not correctable: {e}"
        return est, frames
    est.remeasured, est.kept = remeasure(results, corrected, nominal, model, s, kind, i0, grid, defects)
    est.applied = est.remeasured > 0
    est.why = (f"{sig_txt}: projections corrected in scan order, {est.remeasured} views measured again"
               + (f", {est.kept} kept their first measurement" if est.kept else ""))
    if not est.applied:
        return est, corrected
    # the lag left after the correction, measured the same way: the estimate reads ~5 % low on the bench's
    # scans (not understood; the opening under the ghost), so once more with the sum when it is significant
    res = estimate_lag(corrected, results, model, s, kind, i0, defects)
    if res.a is None:
        return est, corrected
    est.first, est.residual, est.residual_sigma = est.a, res.a, res.sigma
    if abs(res.a) >= LAG_SIGNIFICANCE * res.sigma and 0 < est.a + res.a:
        try:
            again = LagCorrectedFrames(frames, n, (est.a + res.a,), kind)
        except ImportFormatError:
            return est, corrected
        est.remeasured, est.kept = remeasure(results, again, nominal, model, s, kind, i0, grid, defects)
        est.a = est.a + res.a
        est.sigma = max(est.sigma, res.sigma)
        est.why += (f"; {100 * res.a:+.3f} % left after it ({res.a / res.sigma:.1f} sigma): corrected with the sum, "
                    f"{est.remeasured} views measured again")
        return est, again
    est.why += f"; {100 * res.a:+.3f} % left after it ({res.a / res.sigma:.1f} sigma), not significant"
    return est, corrected
