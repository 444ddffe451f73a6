"""Scatter's slope along the phantom's axis, measured from the projections and removed before the
centres are measured again (``DetectSettings(scatter="auto")``; docs/DETECT.md, "Scatter's slope
under the rings").

Scattered radiation adds a smooth intensity field ``S`` to each projection. A field that is level
under a BB only lowers its contrast; one that changes across the shadow changes the contrast from
one side of it to the other and pulls the centroid (measured on itk-rtk scans through a flat panel,
docs/PANEL.md: every BB moved ~0.007 px along the phantom's axis, the two rings in opposite
directions, from view to view the same: smooth's gain 1.73 instead of 2.7). Removing the field's
slope along the axis near the rings, and nothing else, gave back the noise-only figures: its level
and its change across the axis do not matter (measured with the true field).

That slope can be measured on the projections because the phantom's tube is a cylinder about the
axis: its primary transmission is the same all along the axis' image (apart from the cone beam's
obliquity, ~1e-5 per px), so between its ends the transmission away from the BBs' shadows changes
along the axis only by the scatter. Per usable view and ring, in a band :data:`BAND_HALF_PX` px either
side of the ring's centre along the axis' image, across the tube's shadow, every BB's shadow left out
(as the view's matrix projects it, :data:`SHADOW_MARGIN_PX` px beyond its radius), the transmission is
fitted as
``a(x) + g(x) (w - w_r)``: ``a`` free per line along the axis (the tube's walls, the wire, whatever
is constant along it), ``g`` a polynomial of degree :data:`ACROSS_DEGREE` across it, robustly (pixels
beyond 4 MADs out, :data:`TRIMS` times). The field removed is the one whose slope along the axis is each ring's
``g`` at that ring, linear between the rings and constant beyond them, its level zero at the tube's
centre, constant beyond the tube's ends (C1: no edge for the candidates' filter to find).

It is corrected when, over the usable views, some ring's mean slope is at least
:data:`SCATTER_SIGNIFICANCE` standard errors (the views' scatter) from zero and at least
:data:`SCATTER_FLOOR` (of the bare beam's transmission per px: a centre bias below ~0.0005 px). The
projections then lose each view's field, in transmission, and every usable view is detected again
from its matrix (:func:`~cbctcal.detect.remeasure.remeasure`).

A phantom without a tube around its rings (a BB list) gives no estimate; said so in the notes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..geometry import camera_centre, project_points
from ..results import Result
from .candidates import to_line_integral
from .matrices import axis_angle, radii_from_P

#: A ring's band along the axis' image: this many px either side of its centre (less where the
#: tube's end is nearer than that plus :data:`END_MARGIN_PX`).
BAND_HALF_PX = 25
#: The band keeps this far (px) from the image of the tube's ends (their caps are not constant along
#: the axis).
END_MARGIN_PX = 12
#: The slope's polynomial degree across the axis.
ACROSS_DEGREE = 2
#: The band's lines reach this far (px) beyond the image of the tube's outer radius.
ACROSS_MARGIN_PX = 10
#: The band fit leaves out the pixels beyond 4 MADs this many times, each from a fit to those kept.
TRIMS = 3
#: A band needs this many pixels to be fitted.
MIN_BAND_PIXELS = 400
#: Pixels this far (px) beyond a BB's shadow are left out of the bands.
SHADOW_MARGIN_PX = 3.0
#: Corrected when some ring's mean slope is at least this many standard errors from zero ...
SCATTER_SIGNIFICANCE = 3.0
#: ... and at least this (transmission of the bare beam, per px).
SCATTER_FLOOR = 1e-4
#: A view's measurement needs at least this many usable views in the scan to decide it.
MIN_VIEWS = 3


@dataclass
class ScatterEstimate(Result):
    """Scatter's slope along the phantom's axis, measured over the scan, and what detection did.

    Attributes
    ----------
    rings : list of dict
        Per ring of the phantom (its id as in the labels): ``ring``, ``slope`` (the mean over the
        views of the background's transmission slope along the axis' image at the ring's centre,
        per px of the bare beam, positive where it grows along the image of the tube's axis
        direction), ``sigma`` (its standard error from the views' scatter) and ``views``.
    views : int
        Usable views measured.
    applied : bool
        Whether the projections were corrected and the centres measured again.
    why : str
        Why (or why not), in words.
    remeasured, kept : int
        When applied: the views measured again, and those that kept their first measurement.
    model, rule : str
        What was fitted and the rule that decides a correction, in words.
    """

    rings: list = field(default_factory=list)
    views: int = 0
    applied: bool = False
    why: str = ""
    remeasured: int = 0
    kept: int = 0
    model: str = ("transmission off the BBs' shadows a(x) + g(x) (w - w_ring) in a band about each ring along "
                  "the phantom axis' image, g of degree 2 across it; the field with those slopes removed")
    rule: str = f"corrected when a ring's mean slope >= {SCATTER_SIGNIFICANCE:g} sigma and >= {SCATTER_FLOOR:g} per px"

    def line(self) -> str:
        """One line for ``cbctcal detect``'s output.

        Returns
        -------
        str
            The slopes, their errors and what was done.
        """
        if not self.rings:
            return f"scatter: not measured ({self.why})"
        what = "corrected" if self.applied else "not corrected"
        slopes = ", ".join(f"ring {r['ring']} {1e4 * r['slope']:+.3f} +/- {1e4 * r['sigma']:.3f}" for r in self.rings)
        return f"scatter: slope along the axis (1e-4 of the beam per px) {slopes} over {self.views} views; {what} ({self.why})"


@dataclass(frozen=True)
class TubeGeometry:
    """The phantom's rings and the tube about them (world, mm): what the slope is measured against.

    Attributes
    ----------
    ring_ids : (R,) int
        The rings' ids (as in the labels).
    ring_centres : (R, 3) ndarray
        Each ring's centre (the mean of its BBs).
    centre, axis : (3,) ndarray
        The tube's centre and unit axis.
    half_length, radius : float
        The tube's half length and outer radius.
    """

    ring_ids: np.ndarray
    ring_centres: np.ndarray
    centre: np.ndarray
    axis: np.ndarray
    half_length: float
    radius: float

    @classmethod
    def of(cls, model) -> "TubeGeometry | None":
        """The rings of ``model`` (a :class:`~cbctcal.detect.model.PhantomModel`) and the first tube whose
        axis passes within its inner radius of every ring's centre and whose length holds them; None
        when the phantom has no such tube (or no ring).

        Parameters
        ----------
        model : PhantomModel
            The phantom as detection sees it.

        Returns
        -------
        TubeGeometry or None
        """
        ring_of = np.asarray(model.labels)[:, 0]
        ids = np.array(sorted({int(r) for r in ring_of if r >= 0}), int)
        if not len(ids):
            return None
        centres = np.array([model.world[ring_of == r].mean(0) for r in ids])
        ph = model.phantom
        for outer, inner in ph.tubes:
            c = ph.pose.apply(np.asarray(outer.center, float)[None])[0]
            ax = ph.pose.apply_dir(np.asarray(outer.axis, float))
            ax = ax / np.linalg.norm(ax)
            d = centres - c
            along = d @ ax
            off = np.linalg.norm(d - np.outer(along, ax), axis=1)
            if np.all(off < inner.radius) and np.all(np.abs(along) < 0.5 * outer.length):
                return cls(ids, centres, c, ax, 0.5 * float(outer.length), float(outer.radius))
        return None


@dataclass
class ViewGeometry:
    """One view's image of the tube (:meth:`of` a view's matrix).

    Attributes
    ----------
    angle : float
        The axis' image's direction, rad from the v axis (:func:`~cbctcal.detect.matrices.axis_angle`).
    centre : (2,) ndarray
        The tube centre's image (u, v), px.
    ring_w : (R,) ndarray
        Each ring centre's position along the axis' image, px from the tube centre's.
    ends_w : (float, float)
        The tube's ends' positions along it, px (lower first).
    radius_px : float
        The tube's outer radius in the image, px.
    """

    angle: float
    centre: np.ndarray
    ring_w: np.ndarray
    ends_w: tuple
    radius_px: float

    @classmethod
    def of(cls, P: np.ndarray, tube: TubeGeometry) -> "ViewGeometry":
        """The tube's image under the 3x4 matrix ``P``.

        Parameters
        ----------
        P : (3, 4) ndarray
            The view's projection matrix (world mm -> px).
        tube : TubeGeometry
            The rings and their tube.

        Returns
        -------
        ViewGeometry
        """
        ang = axis_angle(P, tube.centre, tube.axis)
        su, cv = math.sin(ang), math.cos(ang)
        pts = np.vstack([tube.centre[None], tube.ring_centres,
                         tube.centre[None] - tube.half_length * tube.axis, tube.centre[None] + tube.half_length * tube.axis])
        uv = project_points(P, pts)
        c = uv[0]
        w = (uv[:, 0] - c[0]) * su + (uv[:, 1] - c[1]) * cv
        src = camera_centre(P)
        e = np.cross(tube.axis, tube.centre - src)
        e = e / np.linalg.norm(e)
        side = project_points(P, np.array([tube.centre - tube.radius * e, tube.centre + tube.radius * e]))
        r_px = 0.5 * float(np.linalg.norm(side[1] - side[0]))
        ends = (float(min(w[-2:])), float(max(w[-2:])))
        return cls(ang, c, w[1:-2], ends, r_px)

    def coordinates(self, u, v):
        """Pixel positions across and along the axis' image.

        Parameters
        ----------
        u, v : ndarray or float
            Pixel positions, px.

        Returns
        -------
        x, w : ndarray or float
            Across and along the axis' image, px from the tube centre's image.
        """
        su, cv = math.sin(self.angle), math.cos(self.angle)
        du, dv = u - self.centre[0], v - self.centre[1]
        return du * cv - dv * su, du * su + dv * cv

    @property
    def across_half(self) -> float:
        """The bands' half width across the axis, px: the tube's image plus :data:`ACROSS_MARGIN_PX`."""
        return self.radius_px + ACROSS_MARGIN_PX


def _centred(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``a`` minus its mean over ``m`` down each column (0 off ``m``)."""
    n = m.sum(0)
    mean = np.where(m, a, 0.0).sum(0) / np.maximum(n, 1)
    return np.where(m, a - mean, 0.0)


def _band_fit(R: np.ndarray, m: np.ndarray, basis: list):
    """Least squares of the band ``R`` on ``basis`` over ``m``, each line along the axis taken about its
    own mean: ``(coefficients, design, data)``."""
    A = np.stack([_centred(b, m)[m] for b in basis], 1)
    y = _centred(R, m)[m]
    return np.linalg.lstsq(A, y, rcond=None)[0], A, y


def ring_slopes(transmission: np.ndarray, geo: ViewGeometry, defects: np.ndarray | None = None,
                shadows: tuple | None = None) -> list:
    """The background's slope along the axis' image in each ring's band of one view.

    Parameters
    ----------
    transmission : (rows, cols) ndarray
        The view's transmission (of the bare beam).
    geo : ViewGeometry
        The view's image of the tube.
    defects : (rows, cols) bool ndarray, optional
        Defective pixels (left out).
    shadows : (uv (K, 2), radii (K,)), optional
        The BBs' shadows (px): pixels within ``radius +`` :data:`SHADOW_MARGIN_PX` of one are left out.

    Returns
    -------
    list
        Per ring: ``(coefficients, sigma, pixels)``, the slope's polynomial across the axis (in
        ``x / across_half``, lowest degree first; the slope at the ring's centre is the first), its
        first coefficient's standard error and the pixels fitted; None where the band is too small.
    """
    n_v, n_u = transmission.shape
    Ib = np.asarray(transmission, np.float32)
    su, cv = math.sin(geo.angle), math.cos(geo.angle)
    xh = geo.across_half
    xs = np.arange(-math.floor(xh), math.floor(xh) + 1.0)
    out = []
    for wr in geo.ring_w:
        hh = min(BAND_HALF_PX, wr - geo.ends_w[0] - END_MARGIN_PX, geo.ends_w[1] - END_MARGIN_PX - wr)
        if hh < 5:
            out.append(None)
            continue
        ws = np.arange(-math.floor(hh), math.floor(hh) + 1.0)
        X, W = np.meshgrid(xs, ws)
        mu = (geo.centre[0] + X * cv + (W + wr) * su).astype(np.float32)
        mv = (geo.centre[1] - X * su + (W + wr) * cv).astype(np.float32)
        ok = (mu >= 1) & (mu <= n_u - 2) & (mv >= 1) & (mv <= n_v - 2)
        R = cv2.remap(Ib, mu, mv, cv2.INTER_LINEAR).astype(float)
        if defects is not None and defects.any():
            bad = cv2.remap(defects.astype(np.uint8), mu, mv, cv2.INTER_NEAREST) > 0
            ok &= ~bad
        ok &= np.isfinite(R)
        if shadows is not None:
            for (bu, bv), br in zip(*shadows):
                if np.isfinite(bu) and np.isfinite(bv) and np.isfinite(br):
                    ok &= (mu - bu) ** 2 + (mv - bv) ** 2 >= (br + SHADOW_MARGIN_PX) ** 2
        xn = X / xh
        basis = [(xn ** i) * W for i in range(ACROSS_DEGREE + 1)]
        m = ok & (ok.sum(0) >= 5)[None, :]
        fitted = True
        for _ in range(TRIMS):
            if m.sum() < MIN_BAND_PIXELS:
                fitted = False
                break
            coef, A, y = _band_fit(R, m, basis)
            res = np.zeros_like(R)
            res[m] = y - A @ coef
            mad = 1.4826 * float(np.median(np.abs(res[m])))
            if not mad > 0:
                break
            m = ok & (np.abs(res) < 4 * mad)
            m &= (m.sum(0) >= 5)[None, :]
        if not fitted or m.sum() < MIN_BAND_PIXELS:  # the last trim may have left too few
            out.append(None)
            continue
        coef, A, y = _band_fit(R, m, basis)
        dof = max(1, int(m.sum()) - int(m.any(0).sum()) - len(basis))
        s2 = float(np.sum((y - A @ coef) ** 2)) / dof
        cov = np.linalg.pinv(A.T @ A) * s2
        out.append((coef, math.sqrt(max(cov[0, 0], 0.0)), int(m.sum())))
    return out


def slope_field(shape: tuple, geo: ViewGeometry, coefs: list) -> np.ndarray:
    """The field whose slope along the axis' image is each ring's fitted slope at that ring, linear in
    between, constant beyond the outer rings, flat beyond the tube's ends; zero at the tube centre's
    image.

    Parameters
    ----------
    shape : (rows, cols)
        The image's shape.
    geo : ViewGeometry
        The view's image of the tube.
    coefs : list
        Per ring (as ``geo.ring_w``): the slope's polynomial across the axis, or None (left out).

    Returns
    -------
    (rows, cols) ndarray
        The field, in transmission of the bare beam.
    """
    n_v, n_u = shape
    vv, uu = np.mgrid[0:n_v, 0:n_u].astype(float)
    x, w = geo.coordinates(uu, vv)
    xn = np.clip(x / geo.across_half, -1.0, 1.0)
    nodes = sorted((float(wr), c) for wr, c in zip(geo.ring_w, coefs) if c is not None)
    if not nodes:
        return np.zeros(shape)
    w = np.clip(w, geo.ends_w[0], geo.ends_w[1])
    g = [sum(ci * xn ** i for i, ci in enumerate(c)) for _, c in nodes]
    wn = [p for p, _ in nodes]

    def F(wq):
        out = np.where(wq <= wn[0], g[0] * (wq - wn[0]), 0.0)
        acc = np.zeros_like(xn)
        for k in range(len(wn) - 1):
            d = wn[k + 1] - wn[k]
            t = np.clip((wq - wn[k]) / d, 0.0, 1.0)
            seg = acc + d * (g[k] * t + 0.5 * (g[k + 1] - g[k]) * t * t)
            out = np.where((wq > wn[k]) & (wq <= wn[k + 1]), seg, out)
            acc = acc + 0.5 * d * (g[k] + g[k + 1])
        return np.where(wq > wn[-1], acc + g[-1] * (wq - wn[-1]), out)

    return F(w) - F(np.zeros_like(w))


class ScatterCorrectedFrames:
    """The projections less each view's field (:func:`slope_field`), in transmission.

    Parameters
    ----------
    frames : indexable
        The projections, ``frames[i]`` (rows, cols).
    fields : dict
        View index -> ``(geometry, coefficients)``; other views are passed on as they are.
    kind : str
        ``"intensity"`` or ``"line_integral"``.
    i0 : float or None
        The bare beam's intensity (intensities).
    """

    def __init__(self, frames, fields: dict, kind: str, i0: float | None):
        self.frames, self.fields, self.kind, self.i0 = frames, fields, kind, i0

    def __getitem__(self, i: int) -> np.ndarray:
        img = np.asarray(self.frames[i], float)
        if i not in self.fields or not np.all(np.isfinite(img)):
            return img
        geo, coefs = self.fields[i]
        F = slope_field(img.shape, geo, coefs)
        if self.kind == "line_integral":
            t = np.exp(-img)
            return -np.log(np.maximum(t - F, 0.02 * t))
        return np.maximum(img - self.i0 * F, 0.02 * img)


def _transmission(img: np.ndarray, kind: str, i0: float | None) -> np.ndarray:
    return np.exp(-to_line_integral(img, kind, i0))


def scatter_step(results: list, frames, nominal, model, s, kind: str, i0: float | None, grid,
                 defects: np.ndarray | None = None):
    """``scatter="auto"``: measure the slope in every usable view and, when significant, correct the
    projections and measure every usable view again.

    Parameters
    ----------
    results : list of ViewResult
        The views' detections (updated in place when corrected).
    frames : indexable
        The projections.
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
    estimate : ScatterEstimate
        What was measured and done.
    frames : indexable
        The projections detection goes on with (the corrected ones when corrected).
    """
    from .remeasure import remeasure

    tube = TubeGeometry.of(model)
    if tube is None:
        return ScatterEstimate(why="the phantom has no tube about its rings to measure the slope against"), frames
    per_view: dict = {}
    for i, r in enumerate(results):
        if r is None or not r.usable or r.P is None or not np.all(np.isfinite(r.P)):
            continue
        img = frames[i]
        if not np.all(np.isfinite(img)):
            continue
        geo = ViewGeometry.of(r.P, tube)
        world = model.world
        shadows = (project_points(r.P, world), radii_from_P(r.P, world, model.diameters))
        fits = ring_slopes(_transmission(img, kind, i0), geo, defects, shadows)
        if any(f is not None for f in fits):
            per_view[i] = (geo, fits)
    rings = []
    for k, rid in enumerate(tube.ring_ids):
        g = np.array([fits[k][0][0] for _, fits in per_view.values() if fits[k] is not None])
        if len(g) >= 1:
            sd = float(np.std(g, ddof=1)) if len(g) > 1 else math.inf
            rings.append({"ring": int(rid), "slope": float(g.mean()), "sigma": sd / math.sqrt(len(g)), "views": len(g)})
    est = ScatterEstimate(rings=rings, views=len(per_view))
    if len(per_view) < MIN_VIEWS or not rings:
        est.why = f"{len(per_view)} views measured, {MIN_VIEWS} needed"
        return est, frames
    sig = [r for r in rings if abs(r["slope"]) >= SCATTER_SIGNIFICANCE * r["sigma"] and abs(r["slope"]) >= SCATTER_FLOOR]
    big = max(rings, key=lambda r: abs(r["slope"]) / max(r["sigma"], 1e-300))
    z = abs(big["slope"]) / big["sigma"] if big["sigma"] > 0 else math.inf
    if not sig:
        est.why = (f"not significant: {z:.1f} sigma (ring {big['ring']})" if z < SCATTER_SIGNIFICANCE else
                   f"below the floor {SCATTER_FLOOR:g} per px ({z:.1f} sigma, ring {big['ring']})")
        return est, frames
    fields = {i: (geo, [f[0] if f is not None else None for f in fits]) for i, (geo, fits) in per_view.items()}
    corrected = ScatterCorrectedFrames(frames, fields, kind, i0)
    est.remeasured, est.kept = remeasure(results, corrected, nominal, model, s, kind, i0, grid, defects)
    est.applied = est.remeasured > 0
    est.why = (f"{z:.1f} sigma (ring {big['ring']}): each view's field removed, {est.remeasured} views measured again"
               + (f", {est.kept} kept their first measurement" if est.kept else ""))
    return est, corrected
