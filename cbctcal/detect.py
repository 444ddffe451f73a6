"""BB detection: find, label and localise every BB of the phantom in every projection.

Pipeline per view (see ``docs/DETECT.md`` for the choices and the measured bias):

1. **Line integrals.** Intensities become ``L = -ln(I / I0)`` (a pixel with no photon counts as half
   a photon); line-integral projections are used as they are.
2. **Background.** ``B`` = grey-level opening of ``L`` by a line segment along the projected
   phantom axis, longer than the largest BB shadow. A BB is compact, so the opening removes it;
   the tube's walls and the wire (parallel to the axis) are constant along it and are kept
   exactly. ``T = L - B``. Clutter across the axis stays in ``T`` and is rejected later.
3. **Candidates.** Connected components of ``T`` above a threshold (a fraction of the expected BB
   peak ``mu * d`` and a multiple of the noise); oversized ones (clutter) are set aside.
4. **Alignment and labels.** The phantom is projected with the scan's nominal geometry. A
   translation (voted over all candidate-model pairs) and a rotation of the phantom about its own
   axis (searched over one symmetry period, +/- 180 / n deg) align model and candidates; the
   Hungarian algorithm (:func:`scipy.optimize.linear_sum_assignment`) matches them with a gating
   distance; a 3x4 projection matrix (normalised DLT, robust refits) fitted to the matches then
   predicts every BB's centre to a fraction of a pixel. The n-fold symmetry of the rings is
   resolved by the marker BB when the phantom has one (the candidate symmetry whose predicted
   marker position holds a shadow of the marker's size, and only one) - else the rotation
   nearest the nominal gantry angle is taken. The labelling used is recorded per view.
5. **Status.** A BB whose predicted shadow is not wholly on the panel is ``outside``; one whose
   shadow touches another BB's is ``merged`` (dropped, never reported at a blended position).
6. **Sub-pixel centre.** Intensity-weighted centroid of ``T`` minus a local background (median of
   an annulus) in a disc of radius ``r_shadow + margin`` re-centred until it converges. Checks:
   the integral must be that of one BB (relative to the view's other BBs, magnification
   corrected), the annulus must be clean, and the centre must agree with a DLT refit of all the
   other BBs; a BB failing one is ``rejected`` (reason counted in the notes).
7. **Uncertainty.** Propagated from the pixel noise, estimated in the annulus (robust) and scaled
   with ``exp(L - L_background)`` (Poisson statistics), plus a floor for the model bias.

The functions take arrays and dataclasses; :func:`detect_scan` streams a scan file.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Callable, Iterable

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from .errors import CbctcalError
from .geometry import Orbit, rot_y
from .io import (BB_FOUND, BB_MERGED, BB_MISSING, BB_OUTSIDE, BB_REJECTED, BB_STATUS, BBDetections, ScanInfo,
                 iter_projections, read_scan_info)
from .phantom import MARKER_RING, Phantom

__all__ = ["DetectSettings", "DetectError", "PhantomModel", "to_line_integral", "background", "detect_view",
           "detect_projections", "detect_scan", "summarise"]


class DetectError(CbctcalError, ValueError):
    """Input that detection cannot work on (no BBs at all, a phantom that does not match)."""


@dataclass(frozen=True)
class DetectSettings:
    """Tunable thresholds (pixels unless stated).

    min_found, min_per_ring : a view needs this many BBs (ring BBs) and this many in every ring
        to be ``view_ok`` (enough for a per-view calibration).
    window_margin : centroid disc radius = predicted shadow radius + this.
    window_taper : the disc's edge is a raised-cosine ramp this wide (px), centred on that radius
        (0: a hard disc). A hard edge on the pixel grid makes the centroid depend on the sub-pixel
        phase wherever the shadow still has signal at the edge: 0.023 px RMS noise-free with a
        1 px blur, 0.011 px with the ramp (docs/DETECT.md).
    merge_gap : two shadows closer than the sum of their radii plus this are ``merged``.
    gate : matching gate of the coarse alignment.
    max_shift : largest translation between the nominal and the actual projection searched;
        ``None``: 25 % of the smaller detector side.
    rotation_steps : phantom rotations (about its axis) tried over one symmetry period.
    threshold_fraction : candidate threshold as a fraction of the expected BB peak ``mu * d``.
    threshold_sigma : ... and at least this many noise standard deviations.
    integral_range : a BB's integral relative to the view's median (magnification corrected).
    max_offset : largest distance (px) between a centroid and the DLT refit of the other BBs.
    max_moved : largest distance (px) a centroid may move from the matched model's prediction
        (raise both for a phantom whose BBs are known to be off its file, e.g. before
        ``calibrate --refine-phantom`` measures it).
    sigma_floor : model error of the centroid for a shadow of radius 2 px, added in quadrature to
        every uncertainty; it scales as ``(2 / r)^2`` (pixel sampling, measured: docs/DETECT.md).
    """

    min_found: int = 12
    min_per_ring: int = 5
    window_margin: float = 1.0
    window_taper: float = 1.0
    merge_gap: float = 1.75
    gate: float = 4.0
    max_shift: float | None = None
    rotation_steps: int = 11
    threshold_fraction: float = 0.15
    threshold_sigma: float = 6.0
    integral_range: tuple[float, float] = (0.7, 1.35)
    annulus_fraction: float = 0.25
    max_offset: float = 0.6
    max_moved: float = 1.0
    sigma_floor: float = 0.004
    background_length: float = 2.5

    def __post_init__(self):
        if self.min_found < 0 or self.min_per_ring < 0:
            raise DetectError("minimum BB counts must be >= 0")
        if not (self.window_margin > 0.5 and self.gate > 0 and self.rotation_steps >= 1):
            raise DetectError("window margin must be > 0.5 px, gate > 0, rotation steps >= 1")
        if not 0 <= self.window_taper <= 2 * self.window_margin:
            raise DetectError("window taper must be between 0 and twice the window margin (px)")


# --------------------------------------------------------------------------------------------
# The phantom as the detector needs it
# --------------------------------------------------------------------------------------------

@dataclass
class PhantomModel:
    """World BB positions, sizes, labels and the symmetries of the rings (rotations about the axis).

    symmetries : list of (angle_rad, permutation) with ``X[perm[j]] = R(angle) X[j]`` for every
        ring BB ``j`` (the marker is not part of the symmetry). Angle 0 comes first.
    """

    phantom: Phantom
    world: np.ndarray
    diameters: np.ndarray
    labels: np.ndarray
    is_marker: np.ndarray
    ring_ids: np.ndarray
    symmetries: list = field(default_factory=list)

    @classmethod
    def from_phantom(cls, phantom: Phantom) -> "PhantomModel":
        world = phantom.world_bbs()
        labels = np.asarray(phantom.bb_labels, int)
        is_marker = labels[:, 0] == MARKER_RING
        rings = np.unique(labels[~is_marker, 0])
        m = cls(phantom, world, np.asarray(phantom.bb_diameters, float), labels, is_marker, rings)
        m.symmetries = m._find_symmetries()
        return m

    def rotated(self, angle: float, pts: np.ndarray | None = None) -> np.ndarray:
        """World positions of the BBs (or of ``pts``, phantom frame) after rotating the phantom about its axis."""
        p = self.phantom.bb_positions if pts is None else pts
        return self.phantom.pose.apply(p @ rot_y(angle).T)

    def _find_symmetries(self) -> list:
        ring = ~self.is_marker
        p = self.phantom.bb_positions
        out = [(0.0, np.arange(len(p)))]
        n_max = max(1, int(np.max(np.bincount(self.labels[ring, 0] - self.labels[ring, 0].min()))) if ring.any() else 1)
        for k in range(1, n_max):
            a = 2 * np.pi * k / n_max
            q = p @ rot_y(a).T
            perm = np.arange(len(p))
            ok = True
            for j in np.flatnonzero(ring):
                d = np.linalg.norm(p - q[j], axis=1)
                d[~ring] = np.inf
                i = int(np.argmin(d))
                if d[i] > 1e-6 * max(1.0, np.abs(p).max()) or self.diameters[i] != self.diameters[j]:
                    ok = False
                    break
                perm[j] = i
            if ok:
                out.append((a if a <= np.pi else a - 2 * np.pi, perm))
        return out

    @property
    def has_marker(self) -> bool:
        return bool(self.is_marker.any()) and len(self.symmetries) > 1

    @property
    def period(self) -> float:
        """Smallest non-zero symmetry rotation (rad); 2 pi when the rings have no symmetry."""
        a = [abs(s[0]) for s in self.symmetries[1:]]
        return min(a) if a else 2 * np.pi


# --------------------------------------------------------------------------------------------
# Image operations
# --------------------------------------------------------------------------------------------

def to_line_integral(image: np.ndarray, kind: str, i0: float | None) -> np.ndarray:
    """One projection as line integrals (float64). Intensities need ``i0``; no photon = half a photon."""
    a = np.asarray(image, dtype=np.float64)
    if kind == "intensity":
        if i0 is None or not i0 > 0:
            raise DetectError("intensity projections need a positive I0")
        return -np.log(np.maximum(a, 0.5) / i0)
    if kind == "line_integral":
        return a.copy()
    raise DetectError(f"unknown projection kind {kind!r}")


def _line_kernel(length: int, angle: float) -> np.ndarray:
    """A flat line segment of ``length`` px at ``angle`` (rad) from the image's v axis (vertical)."""
    if abs(angle) < np.radians(0.25):
        return np.ones((length, 1), np.uint8)
    k = np.zeros((length, length), np.uint8)
    h = (length - 1) / 2.0
    du, dv = h * math.sin(angle), h * math.cos(angle)
    c = int(round(h))
    cv2.line(k, (int(round(c - du)), int(round(c - dv))), (int(round(c + du)), int(round(c + dv))), 1, 1)
    return k


def background(L: np.ndarray, length: int, angle: float = 0.0) -> np.ndarray:
    """Grey-level opening of ``L`` by a line segment along the projected phantom axis.

    ``angle`` (rad) is the axis' direction in the image, measured from the v axis. A BB's shadow
    is shorter than the segment and is removed; the tube's walls and the wire, parallel to the
    axis, are kept exactly (they are constant along it), and so are ramps across it. Openings
    along other directions are *not* used: on a ramp across the segment (the tube wall) they lift
    the background under a BB and bias the centroid (measured: 0.02 px RMS; docs/DETECT.md).
    """
    return cv2.morphologyEx(L.astype(np.float32), cv2.MORPH_OPEN, _line_kernel(length, angle),
                            borderType=cv2.BORDER_REPLICATE).astype(np.float64)


def _noise_sigma(L: np.ndarray) -> float:
    d = np.diff(L[::2], axis=1)
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2))


def _candidates(T: np.ndarray, thr: float, min_area: int, max_area: float):
    """Connected components of T > thr: centroids (K, 2), integrals, areas; oversized ones separately."""
    mask = (T > thr).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    cents, ints, areas, big = [], [], [], []
    for i in range(1, n):
        x, y, w, h, area = stats[i]
        if area < min_area:
            continue
        sub = T[y:y + h, x:x + w] * (lab[y:y + h, x:x + w] == i)
        s = sub.sum()
        if s <= 0:
            continue
        vv, uu = np.mgrid[y:y + h, x:x + w]
        c = ((sub * uu).sum() / s, (sub * vv).sum() / s)
        if area > max_area or max(w, h) > 2.5 * math.sqrt(max_area):
            big.append(c)
            continue
        cents.append(c)
        ints.append(s)
        areas.append(area)
    return np.array(cents, float).reshape(-1, 2), np.array(ints), np.array(areas), np.array(big).reshape(-1, 2)


# --------------------------------------------------------------------------------------------
# Geometry helpers (projection always through geometry.Orbit or a fitted 3x4 matrix)
# --------------------------------------------------------------------------------------------

def _dlt(X: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Normalised DLT: 3x4 matrix P with x ~ P [X, 1]."""
    cx, cX = x.mean(0), X.mean(0)
    sx = math.sqrt(2) / max(np.mean(np.linalg.norm(x - cx, axis=1)), 1e-12)
    sX = math.sqrt(3) / max(np.mean(np.linalg.norm(X - cX, axis=1)), 1e-12)
    xn, Xn = (x - cx) * sx, (X - cX) * sX
    n = len(x)
    Xh = np.concatenate([Xn, np.ones((n, 1))], 1)
    A = np.zeros((2 * n, 12))
    A[0::2, 0:4] = Xh
    A[0::2, 8:12] = -xn[:, :1] * Xh
    A[1::2, 4:8] = Xh
    A[1::2, 8:12] = -xn[:, 1:2] * Xh
    _, _, vt = np.linalg.svd(A)
    Pn = vt[-1].reshape(3, 4)
    T2 = np.array([[sx, 0, -sx * cx[0]], [0, sx, -sx * cx[1]], [0, 0, 1]])
    U3 = np.eye(4)
    U3[:3, :3] *= sX
    U3[:3, 3] = -sX * cX
    return np.linalg.inv(T2) @ Pn @ U3


def _apply(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    q = np.concatenate([X, np.ones((len(X), 1))], 1) @ P.T
    return q[:, :2] / q[:, 2:3]


def _robust_dlt(X, x, min_points: int, tol: float = 0.75):
    """DLT with outlier removal; returns (P, inlier mask) or (None, None)."""
    keep = np.ones(len(x), bool)
    P = None
    for _ in range(4):
        if keep.sum() < min_points:
            return None, None
        P = _dlt(X[keep], x[keep])
        r = np.linalg.norm(_apply(P, X) - x, axis=1)
        lim = max(tol, 4.0 * float(np.median(r[keep])))
        new = r < lim
        if np.array_equal(new, keep):
            break
        keep = new
    if keep.sum() < min_points:
        return None, None
    return P, keep


def _match(pred: np.ndarray, cand: np.ndarray, gate: float):
    """Hungarian assignment of predictions to candidates; pairs farther than ``gate`` dropped."""
    if len(pred) == 0 or len(cand) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    d = np.linalg.norm(pred[:, None] - cand[None], axis=-1)
    big = 1e6
    cost = np.where(d <= gate, d, big)
    r, c = linear_sum_assignment(cost)
    ok = cost[r, c] < big
    return r[ok], c[ok]


def _affine(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares 2-D affine (2x3) from src to dst; a translation when too few points."""
    if len(src) >= 6:
        A = np.concatenate([src, np.ones((len(src), 1))], 1)
        sol, *_ = np.linalg.lstsq(A, dst, rcond=None)
        return sol.T
    t = (dst - src).mean(0) if len(src) else np.zeros(2)
    return np.array([[1, 0, t[0]], [0, 1, t[1]]], float)


def _aff(A: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ A[:, :2].T + A[:, 2]


# --------------------------------------------------------------------------------------------
# Sub-pixel measurement
# --------------------------------------------------------------------------------------------

@dataclass
class _Meas:
    uv: np.ndarray
    integral: float
    sigma: float
    annulus_max: float
    moved: float
    ok: bool


def _measure(T: np.ndarray, L: np.ndarray, p0: np.ndarray, r: float, margin: float, others: np.ndarray,
             other_r: np.ndarray, i0_var: float | None, floor: float, taper: float = 0.0) -> _Meas:
    """Windowed centroid of T around p0 with an annulus-median background, re-centred to convergence.

    The window has radius ``r + margin``, its edge a raised-cosine ramp ``taper`` px wide centred
    there (weight 1 inside ``r + margin - taper/2``, 0 beyond ``r + margin + taper/2``); the
    annulus (from 0.5 px beyond the window to 1.5 px further) gives the local background (median) and
    the noise, pixels near ``others`` (other BBs) excluded.
    """
    R = r + margin
    r_out = R + 0.5 * taper  # weight 1 inside R - taper / 2, 0 beyond r_out
    ann_in = r_out + 0.5
    ann_out = ann_in + 1.5

    def window(d2):
        if taper <= 0:
            return (d2 < R * R).astype(float)
        x = np.clip((r_out - np.sqrt(d2)) / taper, 0.0, 1.0)
        return 0.5 - 0.5 * np.cos(np.pi * x)

    h = int(math.ceil(ann_out + 1.5))
    n_v, n_u = T.shape
    cu, cv = int(round(p0[0])), int(round(p0[1]))
    u0, u1, v0, v1 = cu - h, cu + h + 1, cv - h, cv + h + 1
    bad = _Meas(np.array(p0, float), 0.0, np.nan, np.inf, np.inf, False)
    if u0 < 0 or v0 < 0 or u1 > n_u or v1 > n_v:
        return bad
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
        var = np.exp(Lp) * i0_var
    else:
        s_bg = 1.4826 * float(np.median(np.abs(resid - np.median(resid))))
        lb = float(np.median(Lp[ann]))
        var = s_bg ** 2 * np.exp(np.clip(Lp - lb, 0, 20))
    du, dv = (uu - p[0]) * win, (vv - p[1]) * win
    su = math.sqrt(float((var * du * du).sum())) / sw
    sv = math.sqrt(float((var * dv * dv).sum())) / sw
    sig = math.sqrt(0.5 * (su * su + sv * sv) + floor * floor)
    return _Meas(p, float(sw), sig, ann_max, float(math.hypot(*(p - p0))), True)


# --------------------------------------------------------------------------------------------
# One view
# --------------------------------------------------------------------------------------------

@dataclass
class ViewResult:
    uv: np.ndarray
    sigma: np.ndarray
    status: np.ndarray
    labelling: str  # "marker", "nominal-gantry" or "" (failed)
    reason: str  # why the view failed ("" when it did not)
    rejects: dict
    extra_blobs: int
    state: tuple | None  # alignment carried to the next view (rotation, affine)


def _shadow_radii(view: Orbit, world: np.ndarray, diam: np.ndarray) -> np.ndarray:
    """Predicted shadow radius of each BB, px (nominal magnification)."""
    src = view.source_positions()[0]
    _, _, n = view.detector_axes()
    depth = (src - world) @ n[0]
    sdd = view.param("sdd")[0]
    pitch = 0.5 * (view.detector.pitch_u + view.detector.pitch_v)
    return 0.5 * diam * sdd / depth / pitch


def detect_view(L: np.ndarray, view: Orbit, model: PhantomModel, settings: DetectSettings | None = None, *,
                i0: float | None = None, state: tuple | None = None) -> ViewResult:
    """Detect, label and localise the BBs of one projection ``L`` (line integrals, rows x cols).

    ``view`` is the nominal geometry of this view (a one-view :class:`Orbit`); ``i0`` (photons)
    gives Poisson variances, else the noise is measured. ``state`` is the previous view's
    alignment (returned in :attr:`ViewResult.state`), a starting guess.
    """
    s = settings or DetectSettings()
    det = view.detector
    M = len(model.world)
    uv = np.full((M, 2), np.nan)
    sig = np.full(M, np.nan)
    status = np.full(M, BB_MISSING, int)
    rejects: dict[str, int] = {}

    if L.shape != det.shape:
        raise DetectError(f"projection shape {L.shape} does not match the detector {det.shape}")
    radii = _shadow_radii(view, model.world, model.diameters)
    nom = view.project(model.world)[0]
    nom_off = ((nom[:, 0] + radii < 0) | (nom[:, 0] - radii > det.n_u - 1) |
               (nom[:, 1] + radii < 0) | (nom[:, 1] - radii > det.n_v - 1))

    def fail(reason, extra=0):
        # no reliable alignment: what the nominal geometry puts off the panel is 'outside', the rest missing
        status[nom_off] = BB_OUTSIDE
        return ViewResult(uv, sig, status, "", reason, rejects, extra, None)

    if not np.all(np.isfinite(L)):
        return fail("non-finite pixels")
    rmax = float(radii.max())
    length = max(5, int(math.ceil(s.background_length * 2 * rmax)) | 1)
    ax = view.project(model.phantom.pose.apply(np.array([[0.0, -50.0, 0.0], [0.0, 50.0, 0.0]])))[0]
    axis_angle = math.atan2(ax[1, 0] - ax[0, 0], ax[1, 1] - ax[0, 1])
    B = background(L, length, axis_angle)
    T = L - B
    sigma_n = _noise_sigma(L)
    peak = model.phantom.bb_mu * float(np.min(model.diameters))
    thr = max(s.threshold_fraction * peak, s.threshold_sigma * sigma_n)
    area1 = math.pi * float(np.median(radii)) ** 2
    area_m = math.pi * rmax ** 2
    C, C_int, _, _ = _candidates(T, thr, max(1, int(0.15 * area1)), 3.0 * area_m)
    if len(C) < 4:
        if np.ptp(L) == 0:
            return fail("blank frame")
        return fail("no BBs found")

    ring = ~model.is_marker
    max_shift = s.max_shift if s.max_shift is not None else 0.25 * min(det.n_u, det.n_v)
    inside = lambda p, r: ((p[:, 0] - r >= 0) & (p[:, 0] + r <= det.n_u - 1) &  # noqa: E731
                           (p[:, 1] - r >= 0) & (p[:, 1] + r <= det.n_v - 1))

    def model_at(angle):
        return view.project(model.rotated(angle))[0]

    # ---- coarse alignment: previous view's, else search rotation x translation ----------------
    best = None
    if state is not None:
        ang, A = state
        pred = _aff(A, model_at(ang))
        r_, c_ = _match(pred[ring], C, s.gate)
        if len(r_) >= max(8, 0.6 * int(inside(pred[ring], radii[ring]).sum())):
            best = (ang, A)
    if best is None:
        tree = cKDTree(C)
        per = model.period
        n_steps = s.rotation_steps if per < 2 * np.pi - 1e-9 else 1
        angles = (np.arange(n_steps) - (n_steps - 1) / 2) * (per / n_steps) if n_steps > 1 else np.zeros(1)
        angles = angles[np.argsort(np.abs(angles), kind="stable")]
        score_best = -np.inf
        for ang in angles:
            P0 = model_at(ang)[ring]
            P0 = P0[inside(P0, 0.0)]  # model points whose centre is on the panel
            if len(P0) == 0:
                continue
            D = (C[:, None] - P0[None]).reshape(-1, 2)
            D = D[np.hypot(D[:, 0], D[:, 1]) <= max_shift]
            if len(D) == 0:
                continue
            dist, _ = tree.query(P0[None] + D[:, None], distance_upper_bound=s.gate * 0.75)
            hit = np.isfinite(dist)
            score = hit.sum(1) - 0.01 * np.where(hit, dist, 0).sum(1)
            k = int(np.argmax(score))
            if score[k] > score_best + 1e-9:
                score_best = score[k]
                best = (float(ang), np.array([[1, 0, D[k, 0]], [0, 1, D[k, 1]]], float))
        if best is None:
            return fail("no alignment between the phantom model and the shadows")
    ang, A = best
    base = model_at(ang)
    for gate in (s.gate, 0.75 * s.gate):
        pred = _aff(A, base)
        r_, c_ = _match(pred[ring], C, gate)
        idx = np.flatnonzero(ring)[r_]
        A = _affine(base[idx], C[c_])
    pred = _aff(A, base)
    r_, c_ = _match(pred[ring], C, 0.75 * s.gate)
    idx = np.flatnonzero(ring)[r_]
    rings_hit = model.labels[idx, 0]
    if len(idx) < 8 or any(np.sum(rings_hit == rg) < 3 for rg in model.ring_ids):
        return fail(f"too few shadows match the phantom model ({len(idx)})", len(C))
    # ---- projection matrix from the matches (labels as the model at this rotation gives) -------
    P, keep = _robust_dlt(model.world[idx], C[c_], min_points=8)
    if P is None:
        return fail("shadows inconsistent with one projection of the phantom", len(C))
    labelling = "nominal-gantry"
    # ---- marker: choose the symmetry whose predicted marker position holds the marker ----------
    i0_var = (1.0 / i0) if i0 is not None else None
    if model.has_marker:
        mk = np.flatnonzero(model.is_marker)
        pr = _apply(P, model.world[ring])
        rr = radii[ring]
        dr = np.linalg.norm(pr[:, None] - pr[None], axis=-1) + np.eye(len(pr)) * 1e9
        iso = np.flatnonzero(((dr - rr[:, None] - rr[None]).min(1) > s.merge_gap) & inside(pr, rr + 3.0))
        norms = []
        for j in iso[:: max(1, len(iso) // 8)]:
            near_j = dr[j] < 12 * rmax
            mj = _measure(T, L, pr[j], rr[j], s.window_margin, pr[near_j], rr[near_j], None, 0.0, s.window_taper)
            if mj.ok:
                norms.append(mj.integral / rr[j] ** 3)
        med_norm = float(np.median(norms)) if norms else 0.0
        # candidate marker positions, one per symmetry; two that overlap cannot be told apart
        qs = np.array([[_apply(P, model.rotated(-a_k, model.phantom.bb_positions[m_i:m_i + 1]))[0] for m_i in mk]
                       for a_k, _ in model.symmetries])  # (S, n_markers, 2)
        hits, unknown = [], 0
        for k, (a_k, perm) in enumerate(model.symmetries):
            ok_all = True
            for t, m_i in enumerate(mk):
                q = qs[k, t]
                dqq = np.hypot(*(qs[:, t] - q).T)
                dqq[k] = np.inf
                dq = np.hypot(*(pr - q).T) - rr - radii[m_i]
                if (not inside(q[None], np.array([radii[m_i] + 3.0]))[0] or med_norm <= 0
                        or dq.min() < s.merge_gap + 1.0):
                    ok_all = False
                    unknown += 1
                    break
                if np.min(np.hypot(*(C - q).T)) > 2.5:  # no shadow there at all
                    ok_all = False
                    break
                mq = _measure(T, L, q, radii[m_i], s.window_margin, pr, rr, None, 0.0, s.window_taper)
                ratio = mq.integral / radii[m_i] ** 3 / med_norm if mq.ok else 0.0
                if not (mq.ok and mq.moved < 1.0 and s.integral_range[0] <= ratio <= s.integral_range[1]):
                    ok_all = False
                    break
                if dqq.min() < 2.0:  # another hypothesis puts it (almost) here too: cannot tell them apart
                    ok_all = False
                    unknown += 1
                    break
            if ok_all:
                hits.append((a_k, perm))
        if len(hits) == 1:
            a_k, perm = hits[0]
            labelling = "marker"
            if a_k != 0.0:
                # the shadow at model position i is BB perm[i]: refit the camera with those labels
                P, _ = _robust_dlt(model.world[perm[idx]], C[c_], min_points=8)
                if P is None:
                    return fail("shadows inconsistent after marker relabelling", len(C))
                ang = ang - a_k
        elif len(hits) > 1:
            rejects["marker ambiguous (nominal gantry used)"] = rejects.get("marker ambiguous (nominal gantry used)", 0) + 1
        else:
            key = "marker hidden or off the panel (nominal gantry used)" if unknown else \
                "marker not found (nominal gantry used)"
            rejects[key] = rejects.get(key, 0) + 1
    # ---- predicted centres, statuses ----------------------------------------------------------
    pred = _apply(P, model.world)
    on = inside(pred, radii + 2.0)
    status[~on] = BB_OUTSIDE
    dd = np.linalg.norm(pred[:, None] - pred[None], axis=-1) + np.eye(M) * 1e9
    touch = dd < radii[:, None] + radii[None] + s.merge_gap
    merged = touch.any(1) & on
    status[merged] = BB_MERGED
    # ---- sub-pixel centres --------------------------------------------------------------------
    meas: dict[int, _Meas] = {}
    for j in np.flatnonzero(on & ~merged):
        near = dd[j] < radii[j] + s.window_margin + 0.5 * s.window_taper + 2.5 + radii + 1.0
        floor = s.sigma_floor * (2.0 / radii[j]) ** 2
        m = _measure(T, L, pred[j], radii[j], s.window_margin, pred[near], radii[near], i0_var, floor,
                     s.window_taper)
        meas[j] = m
    # integral relative to the median of the view (magnification corrected: ~ r^3 for equal mu)
    norm = {j: m.integral / radii[j] ** 3 for j, m in meas.items() if m.ok}
    if not norm:
        return fail("no BBs measurable", len(C))
    med = float(np.median([v for j, v in norm.items() if ring[j]] or list(norm.values())))
    lo, hi = s.integral_range
    good = []
    for j, m in meas.items():
        if not m.ok:
            status[j] = BB_REJECTED
            rejects["window off the panel or empty"] = rejects.get("window off the panel or empty", 0) + 1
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
            status[j] = BB_REJECTED
            rejects[why] = rejects.get(why, 0) + 1
            continue
        good.append(j)
    # ---- consistency: each centre against a DLT refit of the others ---------------------------
    good = np.array(good, int)
    if len(good) >= 9:
        X = model.world[good]
        x = np.array([meas[j].uv for j in good])
        Pf = _dlt(X, x)
        r_all = np.linalg.norm(_apply(Pf, X) - x, axis=1)
        bad = r_all > s.max_offset
        # leave-one-out check for the worst offenders only
        for i in np.flatnonzero(r_all > 0.5 * s.max_offset):
            keep_i = np.ones(len(good), bool)
            keep_i[i] = False
            Pi = _dlt(X[keep_i], x[keep_i])
            bad[i] = np.linalg.norm(_apply(Pi, X[i:i + 1])[0] - x[i]) > s.max_offset
        for i in np.flatnonzero(bad):
            status[good[i]] = BB_REJECTED
            rejects["inconsistent with the other BBs"] = rejects.get("inconsistent with the other BBs", 0) + 1
        good = good[~bad]
    for j in good:
        uv[j] = meas[j].uv
        sig[j] = meas[j].sigma
        status[j] = BB_FOUND
    n_ring = int(np.sum(ring[good]))
    per_ring = [int(np.sum(model.labels[good, 0] == rg)) for rg in model.ring_ids]
    reason = ""
    if n_ring < s.min_found or any(c < s.min_per_ring for c in per_ring):
        reason = f"too few BBs ({n_ring} found; per ring {per_ring})"
    extra = max(0, len(C) - len(good))
    return ViewResult(uv, sig, status, labelling, reason, rejects, extra, (ang, A))


# --------------------------------------------------------------------------------------------
# Many views
# --------------------------------------------------------------------------------------------

def detect_projections(blocks: Iterable[tuple[int, np.ndarray]], nominal: Orbit, phantom: Phantom, kind: str,
                       i0: float | None, settings: DetectSettings | None = None, *,
                       progress: Callable[[int], None] | None = None) -> BBDetections:
    """Detect BBs in projections given as ``(first_view, block)`` chunks (e.g. from :func:`iter_projections`).

    ``kind`` is ``"intensity"`` (needs ``i0``) or ``"line_integral"``; ``i0`` on line integrals
    means they carry Poisson noise at that dose (used for the uncertainties).
    """
    s = settings or DetectSettings()
    model = PhantomModel.from_phantom(phantom)
    N, M = len(nominal), len(model.world)
    uv = np.full((N, M, 2), np.nan)
    sig = np.full((N, M), np.nan)
    status = np.full((N, M), BB_MISSING, int)
    view_ok = np.zeros(N, bool)
    methods = np.full(N, "", object)
    reasons: dict[str, str] = {}
    rejects: dict[str, int] = {}
    extra = np.zeros(N, int)
    state = None
    seen = np.zeros(N, bool)
    for start, block in blocks:
        for k in range(block.shape[0]):
            i = start + k
            if block[k].shape != nominal.detector.shape:
                raise DetectError(f"projection {i} has shape {block[k].shape}, the geometry says {nominal.detector.shape}")
            img = block[k]
            if not np.all(np.isfinite(img)):
                reasons[str(i)] = "non-finite pixels (NaN or infinity)"
                seen[i] = True
                state = None
                continue
            L = to_line_integral(img, kind, i0)
            r = detect_view(L, nominal[i], model, s, i0=i0, state=state)
            if r.state is None:  # failed: search afresh next time
                state = None
            else:
                state = r.state
            uv[i], sig[i], status[i] = r.uv, r.sigma, r.status
            methods[i] = r.labelling
            extra[i] = r.extra_blobs
            for kk, v in r.rejects.items():
                rejects[kk] = rejects.get(kk, 0) + v
            if r.reason:
                reasons[str(i)] = r.reason
            else:
                view_ok[i] = True
            seen[i] = True
        if progress is not None:
            progress(block.shape[0])
    if not seen.all():
        raise DetectError(f"only {int(seen.sum())} of {N} projections were read")
    n_marker = int(np.sum(methods == "marker"))
    n_nom = int(np.sum(methods == "nominal-gantry"))
    if n_marker and n_nom:
        labelling = "marker+nominal-gantry"
    elif n_marker:
        labelling = "marker"
    elif n_nom:
        labelling = "nominal-gantry"
    else:
        labelling = "none"
    notes = {
        "method": "line-integral; background = opening by a line along the projected phantom axis; connected components; "
                  "translation vote + Hungarian + DLT alignment; windowed centroid with annulus-median background",
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(s).items()},
        "labelling_per_view": {"marker": n_marker, "nominal-gantry": n_nom, "failed": int(N - n_marker - n_nom)},
        "views_marker_fallback": [int(i) for i in np.flatnonzero(methods == "nominal-gantry")] if model.has_marker else [],
        "views_not_ok": reasons,
        "rejections": rejects,
        "unlabelled_blobs_per_view_max": int(extra.max()) if N else 0,
        "phantom_has_marker": model.has_marker,
    }
    return BBDetections(uv, sig, status, model.labels.copy(), view_ok, labelling, notes)


def detect_scan(scan: ScanInfo | str, *, phantom: Phantom | None = None, settings: DetectSettings | None = None,
                chunk: int = 16, progress: Callable[[int], None] | None = None) -> tuple[BBDetections, ScanInfo]:
    """Detect the BBs of a scan file, streaming its projections. Returns (detections, scan info).

    ``phantom`` overrides the phantom stored in the scan. Raises :class:`DetectError` when no view
    yields the phantom's BB pattern (no BBs, or a phantom that does not match the scan).
    """
    info = scan if isinstance(scan, ScanInfo) else read_scan_info(scan)
    ph = phantom or info.phantom
    if ph is None:
        raise DetectError(f"{info.path}: the scan names no phantom; give one with --phantom")
    if phantom is not None:
        info = ScanInfo(info.path, info.kind, info.i0, info.nominal, phantom, info.truth, info.simulation,
                        info.provenance)
    det = detect_projections(iter_projections(info.path, chunk, allow_nonfinite=True), info.nominal, ph,
                             info.kind, info.i0, settings, progress=progress)
    if not det.view_ok.any():
        found = int(np.sum(det.status == BB_FOUND))
        why = "no BBs were found" if found == 0 else f"only {found} BBs were found and no view has enough"
        raise DetectError(f"{info.path}: {why}; is this a scan of phantom '{ph.name}'? "
                          f"(first reason: {next(iter(det.notes['views_not_ok'].values()), '?')})")
    return det, info


def summarise(det: BBDetections) -> dict:
    """JSON-ready summary: BBs found per view (min, median), how many dropped and why, bad views."""
    found = np.sum(det.status == BB_FOUND, axis=1)
    counts = {BB_STATUS[c]: int(np.sum(det.status == c)) for c in BB_STATUS}
    bad = det.notes.get("views_not_ok", {})
    return {
        "views": int(det.status.shape[0]),
        "bbs_per_view": int(det.status.shape[1]),
        "labelling": det.labelling,
        "found_per_view_min": int(found.min()) if found.size else 0,
        "found_per_view_median": float(np.median(found)) if found.size else 0.0,
        "views_ok": int(det.view_ok.sum()),
        "views_not_ok": int((~det.view_ok).sum()),
        "status_counts": counts,
        "rejections": det.notes.get("rejections", {}),
        "views_not_ok_reasons": dict(list(bad.items())[:50]),
        "sigma_median_px": float(np.nanmedian(det.sigma)) if np.isfinite(det.sigma).any() else None,
    }
