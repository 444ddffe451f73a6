"""BB detection: find, label and localise every BB of the phantom in every projection.

Detection is told only the phantom file (its BB layout) and a rough nominal geometry (SID, SDD,
pitch, gantry angles): not the phantom's pose, not the panel's in-plane rotation. Each view goes
through named stages (``docs/DETECT.md`` has the choices and the measurements):

1. :func:`find_candidates` - line integrals, a background that removes the tube and the wire
   (an opening by a line along the projected phantom axis once it is known, the maximum of
   openings along 12 directions before), connected components above a threshold.
2. :func:`pose_free_start` - labels without a prior: the phantom's BBs are projected for a grid of
   3-D orientations (tilt of its axis toward the source, turn about its axis), and every pair of
   candidates votes for the 2-D similarity (in-plane rotation, scale, shift) that maps a pair of
   projected BBs onto it; the best-supported hypotheses are scored on a distance map of the
   candidates. Any panel rotation, phantom offset, tilt, turn and magnification range is covered.
3. :func:`refine_alignment` - Hungarian matching and a robust normalised DLT (3x4 projection
   matrix) iterated to convergence; a prediction from a neighbouring view (the neighbour's matrix
   moved by the nominal gantry step about the measured rotation axis) starts it when there is one.
4. :func:`resolve_symmetry` - the ring set maps onto itself under the phantom's proper symmetries
   (rotations about its axis, half-turns that swap the rings); the marker BB picks one, else the
   neighbouring views' labels, else the nominal geometry.
5. :func:`predict_status` - predicted shadows off the panel are *outside*, touching ones *merged*.
6. :func:`measure_centres` - windowed centroid of the background-free line integrals with an
   annulus-median background, re-centred to convergence, with a propagated uncertainty.
7. :func:`check_consistency` - integral, clutter and leave-one-out DLT tests.

Over the scan (:func:`detect_projections`): a few scout views spread over the scan are started
pose-free; tracking starts from the most confident one and runs both ways, so a bad first view
loses nothing. Afterwards the camera centres of the labelled views give the rotation axis, the
sense of rotation (a mirrored readout turns the wrong way: refused with the flip hint) and the
phantom's pose (offset, tilt, turn, with bootstrap uncertainties); labels that disagree with the
neighbouring views are flagged.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Callable, Iterable

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from .calib.common import ViewRule, off_one_plane, view_rule
from .calib.dlt import DLTFailure, dlt_matrix
from .errors import CbctcalError
from .geometry import Orbit, rot_x, rot_y, rotation_from_vector, wrap_angle
from .io import ScanInfo, iter_projections, read_scan_info
from .phantom import MARKER_RING, Phantom, Pose
from .projections import log_normalise

__all__ = ["BB_STATUS", "BBDetections", "DetectSettings", "DetectError", "MirroredPanelError", "PhantomModel",
           "to_line_integral", "background",
           "find_candidates", "pose_free_start", "refine_alignment", "resolve_symmetry", "predict_status",
           "measure_centres", "check_consistency", "detect_view", "detect_projections", "detect_scan",
           "summarise"]


class DetectError(CbctcalError, ValueError):
    """Input that detection cannot work on (no BBs at all, a phantom that does not match)."""


class MirroredPanelError(DetectError):
    """The projections are a mirror image of what any pose of the phantom can give."""


#: Status codes of one BB in one view (``/bbs/status`` of a ``cbctcal-bbs`` file, docs/FORMAT.md).
BB_STATUS = {
    0: "found",
    1: "not found",
    2: "merged with another shadow (dropped)",
    3: "outside the detector",
    4: "rejected (shape or outlier)",
}
BB_FOUND, BB_MISSING, BB_MERGED, BB_OUTSIDE, BB_REJECTED = range(5)


@dataclass
class BBDetections:
    """Labelled BB centres of every view (stored by :func:`cbctcal.io.write_bbs`, docs/FORMAT.md).

    uv : (N, M, 2) pixel indices (u = column, v = row), NaN where not found.
    sigma : (N, M) one-sigma uncertainty of each coordinate, px (NaN where not found).
    status : (N, M) int codes of :data:`BB_STATUS`.
    labels : (M, 2) (ring, index) of each phantom BB, as in the phantom file.
    view_ok : (N,) the view has enough BBs for calibration.
    labelling : how the symmetry of the rings was resolved per view ("marker", "tracked",
        "nominal-gantry", joined by "+" when views differ).
    notes : free-form JSON-serialisable details (method, thresholds, per-view reasons).
    view_matrix : (N, 3, 4) the projection matrix fitted to each view's BBs (world mm of the
        phantom file's frame -> pixel indices, third row of unit norm), NaN where the view did not
        align; None when not known (files from before detect stored it).
    pose : the phantom's pose as measured from the scan (offset mm, tilts and turn in degrees,
        with standard deviations; see :func:`summarise`), None when not measured.
    """

    uv: np.ndarray
    sigma: np.ndarray
    status: np.ndarray
    labels: np.ndarray
    view_ok: np.ndarray
    labelling: str = ""
    notes: dict = field(default_factory=dict)
    view_matrix: np.ndarray | None = None
    pose: dict | None = None


FLIP_HINT = ("the panel seems to be read out mirrored (rows or columns reversed): re-import the scan with "
             "`cbctcal import --flip-cols` (or --flip-rows; either one, a panel rotation makes up the other)")


@dataclass(frozen=True)
class DetectSettings:
    """Tunable thresholds (pixels unless stated).

    min_found, min_per_ring : a view needs this many BBs (and this many in every ring) to be
        ``view_ok``; ``None``: from the phantom's layout (:func:`cbctcal.calib.common.view_rule`,
        the rule calibrate applies).
    window_margin : centroid disc radius = predicted shadow radius + this.
    window_taper : the disc's edge is a raised-cosine ramp this wide (px), centred on that radius
        (0: a hard disc). A hard edge on the pixel grid makes the centroid depend on the sub-pixel
        phase wherever the shadow still has signal at the edge: 0.023 px RMS noise-free with a
        1 px blur, 0.011 px with the ramp (docs/DETECT.md).
    merge_gap : two shadows closer than the sum of their radii plus this are ``merged``.
    gate : matching gate of the alignment once a projection matrix is known.
    max_tilt : largest tilt (deg) of the phantom axis out of the panel plane searched by the
        pose-free start (phantom tilt, panel tilt and the cone angle of an off-centre phantom).
    pose_step : step (deg) of the pose-free start's grid of tilts and turns.
    magnification_range : magnification relative to the nominal geometry's searched by the
        pose-free start (a rough SID/SDD, a phantom off-centre along the beam).
    scout_views : views spread over the scan started pose-free to choose where tracking begins.
    threshold_fraction : candidate threshold as a fraction of the expected BB peak ``mu * d``.
    threshold_sigma : ... and at least this many noise standard deviations.
    integral_range : a BB's integral relative to the view's median (magnification corrected).
    max_offset : largest distance (px) between a centroid and the DLT refit of the other BBs.
    max_moved : largest distance (px) a centroid may move from the matched model's prediction
        (raise both for a phantom whose BBs are known to be off its file, e.g. before
        ``calibrate --refine-phantom`` measures it).
    sigma_floor : model error of the centroid for a shadow of radius 2 px, added in quadrature to
        every uncertainty; it scales as ``(2 / r)^2`` (pixel sampling, measured: docs/DETECT.md).
    annulus_fraction : a BB is rejected as clutter when the background-free line integral in the
        annulus around its window reaches this fraction of the expected BB peak ``mu * d``.
    background_length : the background opening's line segment is this many times the largest
        expected shadow diameter long (at least 5 px).
    """

    min_found: int | None = None
    min_per_ring: int | None = None
    window_margin: float = 1.0
    window_taper: float = 1.0
    merge_gap: float = 1.75
    gate: float = 4.0
    max_tilt: float = 18.0
    pose_step: float = 3.0
    magnification_range: tuple[float, float] = (0.7, 1.45)
    scout_views: int = 8
    threshold_fraction: float = 0.15
    threshold_sigma: float = 6.0
    integral_range: tuple[float, float] = (0.7, 1.35)
    annulus_fraction: float = 0.25
    max_offset: float = 0.6
    max_moved: float = 1.0
    sigma_floor: float = 0.004
    background_length: float = 2.5

    def __post_init__(self):
        for k, v in asdict(self).items():
            vals = v if isinstance(v, (tuple, list)) else (v,)
            for x in vals:
                if x is not None and (isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)):
                    raise DetectError(f"detect setting {k} must be a finite number, not {v!r}")
        if (self.min_found is not None and self.min_found < 0) or (self.min_per_ring is not None and self.min_per_ring < 0):
            raise DetectError("minimum BB counts must be >= 0")
        if not (self.window_margin > 0.5 and self.gate > 0):
            raise DetectError("window margin must be > 0.5 px, gate > 0")
        if not 0 <= self.window_taper <= 2 * self.window_margin:
            raise DetectError("window taper must be between 0 and twice the window margin (px)")
        if not (0 <= self.max_tilt <= 45 and 0.5 <= self.pose_step <= 10):
            raise DetectError("max tilt must be in [0, 45] deg and the pose step in [0.5, 10] deg")
        lo, hi = self.magnification_range
        if not 0.2 <= lo <= 1 <= hi <= 5:
            raise DetectError("magnification range must be (lo, hi) with 0.2 <= lo <= 1 <= hi <= 5")
        if not 1 <= self.scout_views <= 1000 or int(self.scout_views) != self.scout_views:
            raise DetectError("scout views must be an integer from 1 to 1000")
        if not (0 < self.threshold_fraction < 1 and self.threshold_sigma > 0 and self.max_offset > 0
                and self.max_moved > 0 and self.sigma_floor >= 0 and self.background_length >= 1
                and 0 < self.integral_range[0] < 1 < self.integral_range[1] and self.annulus_fraction > 0
                and self.merge_gap >= 0):
            raise DetectError("detect thresholds out of range (see DetectSettings)")


# --------------------------------------------------------------------------------------------
# The phantom as the detector needs it
# --------------------------------------------------------------------------------------------

@dataclass
class Symmetry:
    """A proper rotation of the phantom frame about ``centre`` that maps a BB set onto itself.

    ``perm[j]`` is the BB that BB ``j`` lands on: ``X[perm[j]] = R (X[j] - c) + c``.
    """

    rotation: np.ndarray
    perm: np.ndarray
    flips_axis: bool

    @property
    def is_identity(self) -> bool:
        return bool(np.array_equal(self.perm, np.arange(len(self.perm))))


@dataclass
class PhantomModel:
    """World BB positions, sizes, labels and the proper symmetries of the phantom.

    world : (M, 3) BB centres in the file's frame (its pose applied), mm: the frame of every fitted
        projection matrix.
    align : indices of the BBs used to align (the ring BBs when a marker breaks their symmetry,
        else all BBs).
    sym_align : proper symmetries of the alignment set (identity first); ``sym_full`` those of all
        BBs, marker included. Labels are fixed by the images up to ``sym_full``; the marker
        resolves ``sym_align`` down to it.
    """

    phantom: Phantom
    world: np.ndarray
    diameters: np.ndarray
    labels: np.ndarray
    is_marker: np.ndarray
    ring_ids: np.ndarray
    align: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    sym_align: list = field(default_factory=list)
    sym_full: list = field(default_factory=list)
    rule: ViewRule | None = None

    @classmethod
    def from_phantom(cls, phantom: Phantom, settings: "DetectSettings | None" = None) -> "PhantomModel":
        """The model of ``phantom`` that detection aligns on: its BBs, labels and symmetries.

        Parameters
        ----------
        phantom : Phantom
            The phantom file's phantom (BB layout, diameters and labels; its pose places ``world``).
        settings : DetectSettings, optional
            Its ``min_found`` and ``min_per_ring`` set the view rule (default :class:`DetectSettings`).

        Returns
        -------
        PhantomModel
            ``world``, the alignment set and the symmetries of the alignment set and of all BBs.

        Raises
        ------
        DetectError
            A phantom with fewer than 6 BBs to align on, or BB counts its layout cannot meet.
        """
        s = settings or DetectSettings()
        world = phantom.world_bbs()
        labels = np.asarray(phantom.bb_labels, int)
        is_marker = labels[:, 0] == MARKER_RING
        rings = np.unique(labels[~is_marker, 0])
        m = cls(phantom, world, np.asarray(phantom.bb_diameters, float), labels, is_marker, rings)
        p = phantom.bb_positions
        ring = np.flatnonzero(~is_marker)
        m.centre = p[ring].mean(0) if len(ring) else p.mean(0)
        m.sym_full = _symmetries(p, m.diameters, np.arange(len(p)), m.centre)
        sym_ring = _symmetries(p, m.diameters, ring, m.centre) if len(ring) >= 3 else m.sym_full
        if is_marker.any() and len(sym_ring) > len(m.sym_full) and len(ring) >= 6:
            m.align, m.sym_align = ring, sym_ring
        else:
            m.align, m.sym_align = np.arange(len(p)), m.sym_full
        try:
            m.rule = view_rule(labels, world, min_total=s.min_found, min_per_ring=s.min_per_ring)
        except CbctcalError as e:
            raise DetectError(str(e)) from None
        if len(m.align) < 6:
            raise DetectError(f"phantom '{phantom.name}' has {len(m.align)} BBs to align on; detection needs >= 6")
        return m

    @property
    def has_marker(self) -> bool:
        """A marker that resolves a symmetry of the ring set."""
        return len(self.sym_align) > len(self.sym_full)

    @property
    def period(self) -> float:
        """Smallest rotation (rad) about the phantom axis that maps the alignment set onto itself."""
        best = 2 * np.pi
        for sy in self.sym_align[1:]:
            r = sy.rotation
            if not sy.flips_axis and abs(r[1, 1] - 1) < 1e-9:
                best = min(best, abs(math.atan2(r[0, 2], r[0, 0])))
        return best

    def world_transform(self, sym: Symmetry) -> np.ndarray:
        """4x4 world (file frame) transform ``S`` with ``S(world[j]) = world[perm[j]]``.

        Parameters
        ----------
        sym : Symmetry
            One of ``sym_align`` or ``sym_full`` (a rotation about ``centre`` in the phantom frame).

        Returns
        -------
        (4, 4) ndarray
            The homogeneous transform in the world frame (mm), cached per symmetry.
        """
        key = id(sym)
        cache = self.__dict__.setdefault("_wt_cache", {})
        if key not in cache:
            cache[key] = (sym, self._world_transform(sym))
        return cache[key][1]

    def _world_transform(self, sym: Symmetry) -> np.ndarray:
        pr = self.phantom.pose.rotation
        rw = pr @ sym.rotation @ pr.T
        cw = self.phantom.pose.apply(self.centre[None])[0]
        out = np.eye(4)
        out[:3, :3] = rw
        out[:3, 3] = cw - rw @ cw
        return out


def _symmetries(p: np.ndarray, diam: np.ndarray, idx: np.ndarray, c: np.ndarray) -> list[Symmetry]:
    """Proper rotations about ``c`` mapping the BBs ``idx`` onto themselves (equal diameters).

    Candidates: rotations about the phantom axis (y) by 360 k / n, each alone and composed with
    the half-turn about x (which swaps the ends of the axis).
    """
    q = p[idx] - c
    scale = max(1.0, float(np.abs(q).max()))
    az = np.arctan2(q[:, 0], q[:, 2])
    rad = np.hypot(q[:, 0], q[:, 2])
    k0 = int(np.argmax(rad))  # a BB off the axis fixes the rotation about it
    # candidates: the turn about y that takes BB k0 onto BB j, alone or after the half-turn about x
    # (which sends azimuth a to pi - a and y to -y)
    cands = [(az[j] - az[k0], False) for j in range(len(idx))] + [(az[j] + az[k0] - np.pi, True) for j in range(len(idx))]
    out: list[Symmetry] = []
    seen = set()
    for th, flip in cands:
        r = rot_y(th) @ (rot_x(np.pi) if flip else np.eye(3))
        qq = q @ r.T
        d = np.linalg.norm(q[None] - qq[:, None], axis=-1)  # (moved j, target i)
        i = np.argmin(d, 1)
        if np.max(d[np.arange(len(idx)), i]) > max(1e-6 * scale, 0.02) or len(set(i.tolist())) != len(idx):
            continue
        if np.any(diam[idx[i]] != diam[idx]):
            continue
        perm = np.arange(len(p))
        perm[idx] = idx[i]
        key = tuple(perm.tolist())
        if key in seen:
            continue
        seen.add(key)
        out.append(Symmetry(np.array(r, float), perm, bool(flip)))
    out.sort(key=lambda s: not s.is_identity)
    return out


# --------------------------------------------------------------------------------------------
# Image operations
# --------------------------------------------------------------------------------------------

def to_line_integral(image: np.ndarray, kind: str, i0: float | None) -> np.ndarray:
    """One projection as line integrals (float64). Intensities need ``i0``
    (:func:`cbctcal.projections.log_normalise`: no photon = half a photon).

    Parameters
    ----------
    image : (rows, cols) ndarray
        The projection.
    kind : str
        ``"intensity"`` or ``"line_integral"`` (the scan's kind).
    i0 : float or None
        The unattenuated intensity, in the image's units; needed for intensities.

    Returns
    -------
    (rows, cols) ndarray
        Line integrals (a copy for ``"line_integral"``).

    Raises
    ------
    DetectError
        An unknown ``kind``, or intensities without a positive, finite ``i0``.
    """
    a = np.asarray(image, dtype=np.float64)
    if kind == "intensity":
        if i0 is None or not (i0 > 0 and math.isfinite(i0)):
            raise DetectError("intensity projections need a positive, finite I0")
        return log_normalise(a, i0)
    if kind == "line_integral":
        return a.copy()
    raise DetectError(f"unknown projection kind {kind!r}")


def _line_kernel(length: int, angle: float) -> np.ndarray:
    """A flat line segment of ``length`` px at ``angle`` (rad) from the image's v axis (vertical)."""
    a = (angle + np.pi / 2) % np.pi - np.pi / 2
    if abs(a) < np.radians(0.25):
        return np.ones((length, 1), np.uint8)
    k = np.zeros((length, length), np.uint8)
    h = (length - 1) / 2.0
    du, dv = h * math.sin(a), h * math.cos(a)
    c = int(round(h))
    cv2.line(k, (int(round(c - du)), int(round(c - dv))), (int(round(c + du)), int(round(c + dv))), 1, 1)
    return k


def background(L: np.ndarray, length: int, angle: float | None = 0.0) -> np.ndarray:
    """Grey-level opening of ``L`` by a line segment along the projected phantom axis.

    ``angle`` (rad) is the axis' direction in the image, measured from the v axis. A BB's shadow
    is shorter than the segment and is removed; the tube's walls and the wire, parallel to the
    axis, are kept exactly (they are constant along it), and so are ramps across it. Openings
    along other directions bias the centroid on the tube wall's ramp (0.02 px RMS; docs/DETECT.md),
    so they serve only the first look at a view whose axis is not known yet (``angle=None``: the
    maximum of openings along 12 directions, which keeps a line-like structure at any angle).

    Parameters
    ----------
    L : (rows, cols) ndarray
        Line integrals of one view.
    length : int
        The segment's length, px.
    angle : float or None, optional
        The projected phantom axis' direction, rad from the v axis (default 0: along the columns);
        None when it is not known.

    Returns
    -------
    (rows, cols) ndarray
        The background (float64); ``L`` minus it holds the BBs' shadows.
    """
    L32 = L.astype(np.float32)
    if angle is not None:
        return cv2.morphologyEx(L32, cv2.MORPH_OPEN, _line_kernel(length, angle),
                                borderType=cv2.BORDER_REPLICATE).astype(np.float64)
    out = None
    for k in range(12):
        o = cv2.morphologyEx(L32, cv2.MORPH_OPEN, _line_kernel(length, k * np.pi / 12), borderType=cv2.BORDER_REPLICATE)
        out = o if out is None else np.maximum(out, o)
    return out.astype(np.float64)


def _noise_sigma(L: np.ndarray) -> float:
    d = np.diff(L[::2], axis=1)
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2))


@dataclass
class Candidates:
    """Blobs of one view: centroids (K, 2) px, integrals, areas; oversized ones (clutter) apart."""

    uv: np.ndarray
    integral: np.ndarray
    area: np.ndarray
    clutter: np.ndarray
    T: np.ndarray  # background-free line integrals
    axis_angle: float | None
    length: int = 0  # the opening's segment, px


def _components(T: np.ndarray, thr: float, min_area: int, max_area: float):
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


def find_candidates(L: np.ndarray, model: PhantomModel, radii: np.ndarray, settings: DetectSettings,
                    axis_angle: float | None) -> Candidates:
    """Stage 1: background removal and blobs. ``radii``: expected shadow radii (px) of the BBs.

    Parameters
    ----------
    L : (rows, cols) ndarray
        Line integrals of one view.
    model : PhantomModel
        The phantom (its BB attenuation and diameters set the expected peak ``mu * d``).
    radii : (M,) ndarray
        Expected shadow radii of the BBs, px.
    settings : DetectSettings
        Its ``background_length``, ``threshold_fraction``, ``threshold_sigma`` and
        ``magnification_range``.
    axis_angle : float or None
        The projected phantom axis' direction, rad from the v axis; None when not known yet (the
        opening of :func:`background` along 12 directions, sizes widened by the magnification range).

    Returns
    -------
    Candidates
        The blobs' centroids (px), integrals and areas, the oversized ones apart, and the
        background-free line integrals ``T``.
    """
    s = settings
    rmax = float(radii.max()) * (s.magnification_range[1] if axis_angle is None else 1.0)
    length = max(5, int(math.ceil(s.background_length * 2 * rmax)) | 1)
    T = L - background(L, length, axis_angle)
    sigma_n = _noise_sigma(L)
    peak = model.phantom.bb_mu * float(np.min(model.diameters))
    thr = max(s.threshold_fraction * peak, s.threshold_sigma * sigma_n)
    lo = s.magnification_range[0] if axis_angle is None else 1.0
    area1 = math.pi * (float(np.median(radii)) * lo) ** 2
    area_m = math.pi * rmax ** 2
    C, ints, areas, big = _components(T, thr, max(1, int(0.15 * area1)), 3.0 * area_m)
    return Candidates(C, ints, areas, big, T, axis_angle, length)


# --------------------------------------------------------------------------------------------
# Projection matrices (always through geometry.Orbit for the nominal, a fitted 3x4 otherwise)
# --------------------------------------------------------------------------------------------

def _apply(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    q = np.concatenate([X, np.ones((len(X), 1))], 1) @ P.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[:, :2] / q[:, 2:3]


def _robust_dlt(X, x, min_points: int, tol: float = 0.75):
    """DLT with outlier removal; returns (P, inlier mask) or (None, None)."""
    keep = np.ones(len(x), bool)
    P = None
    for _ in range(5):
        if keep.sum() < min_points or not off_one_plane(X[keep]):
            return None, None
        try:
            P = dlt_matrix(x[keep], X[keep])
        except DLTFailure:
            return None, None
        r = np.linalg.norm(_apply(P, X) - x, axis=1)
        lim = max(tol, 4.0 * float(np.median(r[keep])))
        new = r < lim
        if np.array_equal(new, keep):
            break
        keep = new
    if keep.sum() < min_points or not off_one_plane(X[keep]):
        return None, None
    return P, keep


def _normalise(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Scale ``P`` so that its third row's first three entries have unit norm and the depth of the
    points ``X`` is positive; the depth is then in mm along the principal ray."""
    P = P / np.linalg.norm(P[2, :3])
    w = np.concatenate([X.mean(0), [1.0]]) @ P[2]
    return -P if w < 0 else P


def _handedness(P: np.ndarray, X: np.ndarray) -> int:
    Pn = _normalise(P, X)
    return int(np.sign(np.linalg.det(Pn[:, :3])))


def _focal_px(P: np.ndarray) -> float:
    from .geometry import rq3

    k, _ = rq3(P[:, :3])
    k = k / k[2, 2]
    return float(math.sqrt(abs(k[0, 0] * k[1, 1])))


def _camera_centre(P: np.ndarray) -> np.ndarray:
    return -np.linalg.solve(P[:, :3], P[:, 3])


def _radii_from_P(P: np.ndarray, world: np.ndarray, diam: np.ndarray) -> np.ndarray:
    """Shadow radius (px) of each BB under the camera ``P``: ``d / 2 * f / depth``."""
    Pn = _normalise(P, world)
    depth = np.concatenate([world, np.ones((len(world), 1))], 1) @ Pn[2]
    return 0.5 * diam * _focal_px(Pn) / np.maximum(depth, 1e-6)


def _match(pred: np.ndarray, cand: np.ndarray, gate: float):
    """Hungarian assignment of predictions to candidates; pairs farther than ``gate`` dropped."""
    ok_p = np.all(np.isfinite(pred), 1)
    if not ok_p.any() or len(cand) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    pi = np.flatnonzero(ok_p)
    d = np.linalg.norm(pred[pi][:, None] - cand[None], axis=-1)
    big = 1e6
    cost = np.where(d <= gate, d, big)
    r, c = linear_sum_assignment(cost)
    ok = cost[r, c] < big
    return pi[r[ok]], c[ok]


def _shadow_radii(view: Orbit, world: np.ndarray, diam: np.ndarray) -> np.ndarray:
    """Predicted shadow radius of each BB, px (nominal magnification)."""
    src = view.source_positions()[0]
    _, _, n = view.detector_axes()
    depth = (src - world) @ n[0]
    sdd = view.param("sdd")[0]
    pitch = 0.5 * (view.detector.pitch_u + view.detector.pitch_v)
    return 0.5 * diam * sdd / depth / pitch


def _motion(axis: tuple[np.ndarray, np.ndarray], dg: float) -> np.ndarray:
    """4x4 world (file frame) transform that brings view ``g + dg``'s camera onto view ``g``'s:
    a rotation by ``-dg`` about the rotation axis (point, unit direction), so that
    ``P(g + dg) = P(g) @ motion``."""
    o, a = axis
    r = rotation_from_vector(-dg * np.asarray(a, float))
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = o - r @ o
    return out


# --------------------------------------------------------------------------------------------
# Stage 2: pose-free start
# --------------------------------------------------------------------------------------------

@dataclass
class PoseGrid:
    """The alignment BBs projected for a grid of orientations of the phantom (phantom centred on the
    isocentre, nominal geometry): ``Q[p]`` (Ma, 2) px about the projected centre; every ordered pair
    of BBs (``pa``, ``pb``) with its vector's length and angle per orientation."""

    Q: np.ndarray
    pa: np.ndarray
    pb: np.ndarray
    length: np.ndarray
    angle: np.ndarray
    radius: float
    radii: np.ndarray  # nominal shadow radii of the alignment BBs, px

    def __post_init__(self):
        self.Q32 = self.Q.astype(np.float32)


def pose_grid(view: Orbit, model: PhantomModel, settings: DetectSettings) -> PoseGrid:
    """The alignment BBs projected for the pose-free start's grid of phantom orientations.

    The phantom axis is turned onto the panel's v axis, tilted about the panel's u axis up to
    ``max_tilt`` either way and turned about itself over one period of the alignment set, in steps
    of ``pose_step`` (see :func:`pose_free_start`).

    Parameters
    ----------
    view : Orbit
        The nominal geometry of one view.
    model : PhantomModel
        The phantom (its alignment BBs and their period).
    settings : DetectSettings
        Its ``max_tilt`` and ``pose_step`` (deg).

    Returns
    -------
    PoseGrid
        The projected BBs (px about the projected centre) and their ordered pairs per orientation.
    """
    s = settings
    u, v, _ = (a[0] for a in view.detector_axes())
    # rotation taking the phantom axis (y) onto the panel's v axis
    ey = np.array([0.0, 1.0, 0.0])
    ax = np.cross(ey, v)
    ang = math.atan2(np.linalg.norm(ax), float(ey @ v))
    B = rotation_from_vector(ax / np.linalg.norm(ax) * ang) if np.linalg.norm(ax) > 1e-12 else np.eye(3)
    p = model.phantom.bb_positions[model.align] - model.centre
    betas = np.radians(np.arange(-s.max_tilt, s.max_tilt + 1e-9, s.pose_step))
    period = model.period
    n_g = max(1, int(math.ceil(math.degrees(period) / s.pose_step - 1e-9)))
    gammas = np.arange(n_g) * (period / n_g)
    centre = view.project(np.zeros((1, 3)))[0, 0]
    Qs = []
    for b in betas:
        Rb = rotation_from_vector(u * b)
        for g in gammas:
            X = p @ (Rb @ B @ rot_y(g)).T
            Qs.append(view.project(X)[0] - centre)
    Q = np.array(Qs)
    Ma = Q.shape[1]
    pa, pb = np.nonzero(~np.eye(Ma, dtype=bool))
    vec = Q[:, pb] - Q[:, pa]
    radii = _shadow_radii(view, p + 0.0, model.diameters[model.align])
    return PoseGrid(Q, pa, pb, np.hypot(vec[..., 0], vec[..., 1]), np.arctan2(vec[..., 1], vec[..., 0]),
                    float(np.max(np.hypot(Q[..., 0], Q[..., 1]))), radii)


def _basis_pairs(C: np.ndarray, quality: np.ndarray, radius: float, n: int, rng: np.random.Generator):
    """Pairs of good candidates about a pattern radius apart (long bases fix rotation and scale best)."""
    good = np.flatnonzero(quality)
    if len(good) < 2:
        return []
    d = np.linalg.norm(C[good][:, None] - C[good][None], axis=-1)
    i, j = np.nonzero(np.triu((d > 0.3 * radius) & (d < 1.6 * radius), 1))
    if len(i) == 0:
        i, j = np.nonzero(np.triu(d > 0, 1))
    order = rng.permutation(len(i))[:n]
    return [(int(good[i[k]]), int(good[j[k]])) for k in order]


def pose_free_start(cands: Candidates, grid: PoseGrid, shape: tuple[int, int], settings: DetectSettings,
                    n_basis: int = 12, n_best: int = 8) -> list[tuple[float, np.ndarray]]:
    """Stage 2: hypotheses for the alignment BBs' image positions, best first: ``(score, (Ma, 2) px)``.

    Each basis pair of candidates and each ordered pair of projected BBs (of every orientation of
    the grid) whose length agrees within the magnification range defines a 2-D similarity; all the
    orientation's BBs are mapped by it and scored on a distance map of the candidates
    (``sum(max(0, 1 - (d / gate)^2))``).

    Parameters
    ----------
    cands : Candidates
        The view's blobs (:func:`find_candidates`).
    grid : PoseGrid
        The projected orientations (:func:`pose_grid`).
    shape : tuple of int
        The panel's (rows, cols).
    settings : DetectSettings
        Its ``magnification_range``.
    n_basis : int, optional
        How many pairs of candidates are tried as a basis (drawn with a fixed seed; default 12).
    n_best : int, optional
        How many distinct hypotheses are kept (default 8).

    Returns
    -------
    list of (float, (Ma, 2) ndarray)
        The hypotheses, best first; empty with fewer than 4 candidates.
    """
    s = settings
    C = cands.uv
    if len(C) < 4:
        return []
    n_v, n_u = shape
    img = np.full(shape, 255, np.uint8)
    ci = np.round(C).astype(int)
    ok = (ci[:, 0] >= 0) & (ci[:, 0] < n_u) & (ci[:, 1] >= 0) & (ci[:, 1] < n_v)
    img[ci[ok, 1], ci[ok, 0]] = 0
    D = cv2.distanceTransform(img, cv2.DIST_L2, 5)
    gate = float(np.clip(0.05 * grid.radius, 3.0, 15.0))
    med = np.median(cands.integral) if len(cands.integral) else 0.0
    quality = (cands.integral > 0.4 * med) & (cands.integral < 2.0 * med)
    rng = np.random.default_rng(0)
    lo, hi = s.magnification_range
    found: list[tuple[float, int, float, float, np.ndarray]] = []
    Ma = grid.Q.shape[1]
    sub = np.unique(np.linspace(0, Ma - 1, min(Ma, 8)).round().astype(int))  # a first look with 8 BBs
    good_enough = 0.8 * min(Ma, len(C))
    for i, j in _basis_pairs(C, quality, grid.radius, n_basis, rng):
        dc = C[j] - C[i]
        lc = float(np.hypot(*dc))
        ac = math.atan2(dc[1], dc[0])
        sel = (grid.length * lo <= lc) & (grid.length * hi >= lc)
        pp, kk = np.nonzero(sel)
        if len(pp) == 0:
            continue
        sc = (lc / grid.length[pp, kk]).astype(np.float32)
        th = (ac - grid.angle[pp, kk]).astype(np.float32)
        cs, sn = sc * np.cos(th), sc * np.sin(th)
        base = grid.Q32[pp, grid.pa[kk]]  # (H, 2)

        def score_of(rows, cols):
            rel = grid.Q32[pp[rows]][:, cols] - base[rows][:, None]
            x = cs[rows, None] * rel[..., 0] - sn[rows, None] * rel[..., 1] + np.float32(C[i, 0])
            y = sn[rows, None] * rel[..., 0] + cs[rows, None] * rel[..., 1] + np.float32(C[i, 1])
            xi, yi = np.rint(x).astype(np.int32), np.rint(y).astype(np.int32)
            inside = (xi >= 0) & (xi < n_u) & (yi >= 0) & (yi < n_v)
            d = np.where(inside, D[np.clip(yi, 0, n_v - 1), np.clip(xi, 0, n_u - 1)], gate)
            return np.clip(1.0 - (d / gate) ** 2, 0.0, None).sum(1), x, y

        s1, _, _ = score_of(np.arange(len(pp)), sub)
        keep = np.argsort(-s1)[:max(50, n_best * 8)]
        score, x, y = score_of(keep, np.arange(Ma))
        top = np.argsort(-score)[:n_best]
        for t in top:
            found.append((float(score[t]), int(pp[keep[t]]), 0.0, 0.0, np.stack([x[t], y[t]], 1).astype(float)))
        if found and max(f[0] for f in found) >= good_enough:
            break
    found.sort(key=lambda f: -f[0])
    out: list[tuple[float, np.ndarray]] = []
    for f in found:
        # distinct hypotheses only (the same pattern found from several bases)
        if any(np.median(np.linalg.norm(f[4] - o[1], axis=1)) < gate for o in out):
            continue
        out.append((f[0], f[4]))
        if len(out) >= n_best:
            break
    return out


# --------------------------------------------------------------------------------------------
# Stage 3: alignment
# --------------------------------------------------------------------------------------------

@dataclass
class Alignment:
    P: np.ndarray
    idx: np.ndarray  # model BB indices matched
    cidx: np.ndarray  # candidate indices
    rms: float

    @property
    def n(self) -> int:
        return len(self.idx)


def refine_alignment(model: PhantomModel, C: np.ndarray, *, pred_uv: np.ndarray | None = None,
                     P: np.ndarray | None = None, gate0: float, settings: DetectSettings,
                     min_points: int = 7, shift_search: float = 0.0,
                     radii: np.ndarray | None = None) -> Alignment | None:
    """Stage 3: labels and a 3x4 matrix from a starting prediction of the alignment BBs' positions
    (``pred_uv``, (Ma, 2), from the pose-free start) or a starting matrix ``P`` (a prediction from a
    neighbouring view). Hungarian matching within a gate, a robust DLT, re-projection, again with
    tighter gates. With ``shift_search`` (px) a shift of the prediction up to that far is voted for
    first (a neighbour's matrix misses a flexing panel's shift more than anything else).

    Parameters
    ----------
    model : PhantomModel
        The phantom (its alignment BBs and view rule).
    C : (K, 2) ndarray
        The candidates' centroids, px.
    pred_uv : (Ma, 2) ndarray, optional
        A starting prediction of the alignment BBs' positions, px.
    P : (3, 4) ndarray, optional
        A starting matrix; when given it replaces ``pred_uv``.
    gate0 : float
        The first round's matching gate, px.
    settings : DetectSettings
        Its ``gate`` (the later rounds') and ``merge_gap``.
    min_points : int, optional
        The fewest matches a fit is made from (default 7).
    shift_search : float, optional
        How far (px) a shift of the prediction is searched for first (default 0: none).
    radii : (M,) ndarray, optional
        Predicted shadow radii, px: BBs predicted to touch another are left out of the fit.

    Returns
    -------
    Alignment or None
        The last round's fit (matrix, matched BBs and candidates, RMS px); None when there is no
        starting prediction or the first round fails (too few matches, fewer than 3 in a ring of
        the view rule, a failed DLT).
    """
    s = settings
    A = model.align
    if P is not None:
        pred_uv = _apply(P, model.world[A])
        if shift_search > 0:
            pred_uv = pred_uv + _vote_shift(pred_uv, C, shift_search, gate0)
    if pred_uv is None:
        return None
    gates = (gate0, max(s.gate, 0.5 * gate0), s.gate, 0.75 * s.gate, 0.75 * s.gate)
    best, last = None, None
    for g in gates:
        r_, c_ = _match(pred_uv, C, g)
        if len(r_) < min_points:
            return best
        key = (tuple(r_), tuple(c_))
        if best is not None and key == last:
            continue  # the same matches as the last round: the same fit
        last = key
        idx = A[r_]
        if model.rule is not None and model.rule.rings:
            hit = model.labels[idx, 0]
            if any(np.sum(hit == rg) < 3 for rg in model.rule.rings):
                return best
        # a blob of two merged shadows sits between them: fit without the pairs predicted to touch
        clean = np.ones(len(idx), bool)
        if radii is not None:
            pr = pred_uv[r_]
            d = np.linalg.norm(pred_uv[None] - pr[:, None], axis=-1)
            d[np.arange(len(r_)), r_] = np.inf
            clean = (d - radii[A][None] - radii[idx][:, None]).min(1) > s.merge_gap
        fit_on = clean if clean.sum() >= min_points and off_one_plane(model.world[idx[clean]]) else np.ones(len(idx), bool)
        Pn, keep = _robust_dlt(model.world[idx[fit_on]], C[c_[fit_on]], min_points=min_points)
        if Pn is None:
            return best
        res_all = np.linalg.norm(_apply(Pn, model.world[idx]) - C[c_], axis=1)
        keep_all = np.ones(len(idx), bool)
        keep_all[np.flatnonzero(fit_on)[~keep]] = False
        idx, c_ = idx[keep_all], c_[keep_all]
        res = res_all[keep_all][fit_on[keep_all]] if fit_on[keep_all].any() else res_all[keep_all]
        best = Alignment(Pn, idx, c_, float(np.sqrt(np.mean(res ** 2))))
        pred_uv = _apply(Pn, model.world[A])
    return best


def _vote_shift(pred: np.ndarray, C: np.ndarray, radius: float, gate: float) -> np.ndarray:
    """The 2-D shift (px) that brings the most predictions within ``gate`` of a candidate, among
    the candidate-prediction differences shorter than ``radius``."""
    ok = np.all(np.isfinite(pred), 1)
    p = pred[ok]
    if len(p) == 0 or len(C) == 0:
        return np.zeros(2)
    D = (C[None] - p[:, None]).reshape(-1, 2)
    D = D[np.hypot(D[:, 0], D[:, 1]) <= radius]
    if len(D) == 0:
        return np.zeros(2)
    D = np.vstack([np.zeros((1, 2)), D])
    from scipy.spatial import cKDTree

    tree = cKDTree(C)
    dist, _ = tree.query(p[None] + D[:, None], distance_upper_bound=0.5 * gate)
    hit = np.isfinite(dist)
    score = hit.sum(1) - 0.01 * np.where(hit, dist, 0).sum(1) / max(gate, 1e-9)
    score[0] += 0.5  # ties go to no shift
    return D[int(np.argmax(score))]


# --------------------------------------------------------------------------------------------
# Stage 4: symmetry
# --------------------------------------------------------------------------------------------

def _relabel_P(model: PhantomModel, P: np.ndarray, sym: Symmetry) -> np.ndarray:
    """The camera that sees BB ``perm[j]`` where ``P`` sees BB ``j``: ``P @ S^-1``."""
    return P @ np.linalg.inv(model.world_transform(sym))


def _marker_votes(model: PhantomModel, P: np.ndarray, cands: Candidates, L: np.ndarray, radii: np.ndarray,
                  settings: DetectSettings, shape) -> tuple[list[int], int]:
    """Which symmetry hypotheses hold the marker where they predict it: (hits, undecidable)."""
    s = settings
    n_v, n_u = shape
    T, C = cands.T, cands.uv
    mk = np.flatnonzero(model.is_marker)
    ring = model.align
    pr = _apply(P, model.world[ring])
    rr = radii[ring]

    def inside(p, r):
        return (p[:, 0] - r >= 0) & (p[:, 0] + r <= n_u - 1) & (p[:, 1] - r >= 0) & (p[:, 1] + r <= n_v - 1)

    dr = np.linalg.norm(pr[:, None] - pr[None], axis=-1) + np.eye(len(pr)) * 1e9
    iso = np.flatnonzero(((dr - rr[:, None] - rr[None]).min(1) > s.merge_gap) & inside(pr, rr + 3.0))
    norms = []
    rmax = float(radii.max())
    for j in iso[:: max(1, len(iso) // 5)][:5]:
        near_j = dr[j] < 12 * rmax
        mj = _measure(T, L, pr[j], rr[j], s.window_margin, pr[near_j], rr[near_j], None, 0.0, s.window_taper)
        if mj.ok:
            norms.append(mj.integral / rr[j] ** 3)
    med_norm = float(np.median(norms)) if norms else 0.0
    # candidate marker positions, one per symmetry: under hypothesis k the marker is where P sees
    # S_k^-1 (marker)
    qs = np.array([[_apply(P, (np.linalg.inv(model.world_transform(sy)) @ np.r_[model.world[m_i], 1.0])[None, :3])[0]
                    for m_i in mk] for sy in model.sym_align])  # (S, n_markers, 2)
    hits, unknown = [], 0
    for k in range(len(model.sym_align)):
        ok_all = True
        for t, m_i in enumerate(mk):
            q = qs[k, t]
            dqq = np.hypot(*(qs[:, t] - q).T)
            dqq[k] = np.inf
            dq = np.hypot(*(pr - q).T) - rr - radii[m_i]
            if (not np.all(np.isfinite(q)) or not inside(q[None], np.array([radii[m_i] + 3.0]))[0] or med_norm <= 0
                    or dq.min() < s.merge_gap + 1.0):
                ok_all = False
                unknown += 1
                break
            if len(C) == 0 or np.min(np.hypot(*(C - q).T)) > 2.5:  # no shadow there at all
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
            hits.append(k)
    return hits, unknown


def resolve_symmetry(model: PhantomModel, P: np.ndarray, cands: Candidates, L: np.ndarray, radii: np.ndarray,
                     settings: DetectSettings, shape, *, predicted: np.ndarray | None, nominal_uv: np.ndarray,
                     rejects: dict) -> tuple[np.ndarray, str]:
    """Stage 4: the labelling among the symmetric ones. Returns (P relabelled, how).

    ``how`` is ``marker`` (the marker decided), ``tracked`` (nearest to ``predicted``, the
    neighbouring views' prediction of this view's matrix) or ``nominal-gantry`` (nearest to the
    nominal geometry's projection of the phantom file, ``nominal_uv``).

    Parameters
    ----------
    model : PhantomModel
        The phantom (its symmetries and marker).
    P : (3, 4) ndarray
        The aligned matrix (:func:`refine_alignment`).
    cands : Candidates
        The view's blobs.
    L : (rows, cols) ndarray
        Line integrals of the view (where the marker is looked for).
    radii : (M,) ndarray
        Shadow radii, px.
    settings : DetectSettings
        The thresholds.
    shape : tuple of int
        The panel's (rows, cols).
    predicted : (3, 4) ndarray or None
        The neighbouring views' prediction of this view's matrix.
    nominal_uv : (M, 2) ndarray
        The nominal geometry's projection of the phantom file's BBs, px.
    rejects : dict
        Counts of reasons, updated in place (a marker not found, ambiguous or hidden).

    Returns
    -------
    P : (3, 4) ndarray
        The matrix relabelled by the chosen symmetry.
    how : str
        ``"marker"``, ``"tracked"`` or ``"nominal-gantry"``.
    """
    syms = model.sym_align
    if len(syms) == 1:
        return P, ("tracked" if predicted is not None else "nominal-gantry")
    if model.has_marker:
        hits, unknown = _marker_votes(model, P, cands, L, radii, settings, shape)
        if len(hits) == 1:
            return _relabel_P(model, P, syms[hits[0]]), "marker"
        key = ("marker ambiguous" if len(hits) > 1 else
               "marker hidden or off the panel" if unknown else "marker not found")
        key += " (labels from the neighbouring views)" if predicted is not None else " (nominal gantry used)"
        rejects[key] = rejects.get(key, 0) + 1
    A = model.align
    ref = _apply(predicted, model.world[A]) if predicted is not None else nominal_uv[A]
    best, best_d = 0, np.inf
    for k, sy in enumerate(syms):
        q = _apply(_relabel_P(model, P, sy), model.world[A])
        d = float(np.nanmedian(np.linalg.norm(q - ref, axis=1)))
        if d < best_d:
            best, best_d = k, d
    return _relabel_P(model, P, syms[best]), ("tracked" if predicted is not None else "nominal-gantry")


# --------------------------------------------------------------------------------------------
# Stages 5-7: status, centres, consistency
# --------------------------------------------------------------------------------------------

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
    if min(p0[0] - r_out, p0[1] - r_out) < -0.5 or p0[0] + r_out > n_u - 0.5 or p0[1] + r_out > n_v - 0.5:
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
        if min(p[0] - r_out, p[1] - r_out) < -0.5 or p[0] + r_out > n_u - 0.5 or p[1] + r_out > n_v - 0.5:
            return bad  # the window would be cut by the panel's edge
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


def check_consistency(model: PhantomModel, meas: dict, radii: np.ndarray, peak: float, settings: DetectSettings,
                      status: np.ndarray, rejects: dict) -> np.ndarray:
    """Stage 7: integral, clutter and leave-one-out DLT tests; returns the BB indices that pass
    (``status`` updated for the others).

    Parameters
    ----------
    model : PhantomModel
        The phantom (its BBs, and which of them are ring BBs).
    meas : dict
        BB index -> measurement (:func:`measure_centres`).
    radii : (M,) ndarray
        Predicted shadow radii, px (integrals are compared as ``integral / r^3``).
    peak : float
        The expected BB peak line integral ``mu * d`` (smallest BB).
    settings : DetectSettings
        Its ``integral_range``, ``annulus_fraction``, ``max_moved`` and ``max_offset``.
    status : (M,) int ndarray
        The view's status codes, updated in place (:data:`BB_STATUS`).
    rejects : dict
        Counts of rejection reasons, updated in place.

    Returns
    -------
    (K,) int ndarray
        The indices of the BBs that pass.
    """
    s = settings
    ring = ~model.is_marker
    norm = {j: m.integral / radii[j] ** 3 for j, m in meas.items() if m.ok}
    if not norm:
        return np.zeros(0, int)
    med = float(np.median([v for j, v in norm.items() if ring[j]] or list(norm.values())))
    lo, hi = s.integral_range
    good = []

    def rej(j, why):
        status[j] = BB_REJECTED
        rejects[why] = rejects.get(why, 0) + 1

    for j, m in meas.items():
        if not m.ok:
            rej(j, "window off the panel or empty")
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
            rej(j, why)
            continue
        good.append(j)
    good = np.array(good, int)
    if len(good) >= 9 and off_one_plane(model.world[good]):
        X = model.world[good]
        x = np.array([meas[j].uv for j in good])
        Pf = dlt_matrix(x, X)
        r_all = np.linalg.norm(_apply(Pf, X) - x, axis=1)
        bad = r_all > s.max_offset
        for i in np.flatnonzero(r_all > 0.5 * s.max_offset):  # leave-one-out for the worst offenders
            keep_i = np.ones(len(good), bool)
            keep_i[i] = False
            if off_one_plane(X[keep_i]):
                Pi = dlt_matrix(x[keep_i], X[keep_i])
                bad[i] = np.linalg.norm(_apply(Pi, X[i:i + 1])[0] - x[i]) > s.max_offset
        for i in np.flatnonzero(bad):
            rej(good[i], "inconsistent with the other BBs")
        good = good[~bad]
    return good


# --------------------------------------------------------------------------------------------
# One view
# --------------------------------------------------------------------------------------------

@dataclass
class ViewResult:
    uv: np.ndarray
    sigma: np.ndarray
    status: np.ndarray
    labelling: str  # "marker", "tracked", "nominal-gantry" or "" (failed)
    reason: str  # why the view is not usable ("" when it is)
    rejects: dict
    extra_blobs: int
    P: np.ndarray | None  # fitted 3x4 (world of the phantom file -> pixel), None when alignment failed
    start: str = ""  # "predicted" or "pose-free"
    n_candidates: int = 0

    @property
    def score(self) -> float:
        return float(np.sum(self.status == BB_FOUND)) if self.P is not None else -1.0


def detect_view(L: np.ndarray, view: Orbit, model: PhantomModel, settings: DetectSettings | None = None, *,
                i0: float | None = None, predicted: np.ndarray | None = None, grid: PoseGrid | None = None,
                pose_free: bool = True) -> ViewResult:
    """Detect, label and localise the BBs of one projection ``L`` (line integrals, rows x cols).

    ``view`` is the nominal geometry of this view (a one-view :class:`Orbit`): only its rough
    magnification and panel are used, never the phantom's pose. ``predicted`` is a 3x4 matrix
    predicted from neighbouring views (it starts the alignment; labels follow it); without one, or
    when it does not match, the pose-free start runs (``pose_free``). ``i0`` (photons) gives
    Poisson variances, else the noise is measured.

    Parameters
    ----------
    L : (rows, cols) ndarray
        Line integrals of the projection.
    view : Orbit
        The view's nominal geometry (one view).
    model : PhantomModel
        The phantom (:meth:`PhantomModel.from_phantom`).
    settings : DetectSettings, optional
        The thresholds (default :class:`DetectSettings`).
    i0 : float, optional
        Unattenuated photons per pixel, for Poisson uncertainties.
    predicted : (3, 4) ndarray, optional
        The neighbouring views' prediction of this view's matrix.
    grid : PoseGrid, optional
        The pose-free start's grid (default :func:`pose_grid` of ``view``; a scan passes one).
    pose_free : bool, optional
        Run the pose-free start when there is no prediction or it does not match (default True).

    Returns
    -------
    ViewResult
        The BBs' centres (px), uncertainties (px) and status, the labelling, the fitted matrix
        (None when the view did not align) and why the view is not usable ("" when it is).

    Raises
    ------
    DetectError
        ``L`` of another shape than the view's detector.
    """
    s = settings or DetectSettings()
    det = view.detector
    shape = det.shape
    M = len(model.world)
    uv = np.full((M, 2), np.nan)
    sig = np.full(M, np.nan)
    status = np.full(M, BB_MISSING, int)
    rejects: dict[str, int] = {}
    if L.shape != shape:
        raise DetectError(f"projection shape {L.shape} does not match the detector {shape}")

    def fail(reason, P=None, extra=0, start=""):
        return ViewResult(uv, sig, status, "", reason, rejects, extra, P, start)

    if not np.all(np.isfinite(L)):
        return fail("non-finite pixels")
    if np.ptp(L) == 0:
        return fail("blank frame")
    nominal_radii = _shadow_radii(view, model.world, model.diameters)
    nominal_uv = view.project(model.world)[0]
    peak = model.phantom.bb_mu * float(np.min(model.diameters))
    grid = grid or pose_grid(view, model, s)

    axis_dir = model.phantom.pose.apply_dir(np.array([0.0, 1.0, 0.0]))

    def local_axis_angles(P):
        a = _apply(P, model.world - 10 * axis_dir)
        b = _apply(P, model.world + 10 * axis_dir)
        return np.arctan2(b[:, 0] - a[:, 0], b[:, 1] - a[:, 1])

    # ---- stages 1-3: candidates and alignment, from the prediction or pose-free --------------
    al, cands, start, why, extra = _align(L, view, model, s, grid, predicted, pose_free, nominal_radii)
    if al is None:
        return fail(why, extra=extra, start=start)
    P = al.P
    radii = _radii_from_P(P, model.world, model.diameters)
    # ---- stage 4: symmetry --------------------------------------------------------------------
    P, labelling = resolve_symmetry(model, P, cands, L, radii, s, shape, predicted=predicted,
                                    nominal_uv=nominal_uv, rejects=rejects)
    # ---- stages 5-7 (again when the measured centres move the prediction: blob centroids of
    # merged shadows bias the alignment's matrix, the measured centres do not) -------------------
    i0_var = (1.0 / i0) if i0 is not None else None
    previous = None
    for attempt in range(3):
        status[:] = BB_MISSING
        uv[:], sig[:] = np.nan, np.nan
        pred = _apply(P, model.world)
        on, merged, dd = predict_status(pred, radii, shape, s)
        status[~on] = BB_OUTSIDE
        status[merged] = BB_MERGED
        meas = measure_centres(cands.T, L, pred, radii, on, merged, dd, s, i0_var, previous,
                               local=(local_axis_angles(P), cands.axis_angle, cands.length),
                               expected=model.phantom.bb_mu * 4.0 / 3.0 * np.pi * 0.5 * model.diameters * radii ** 2)
        previous = (meas, pred)
        if not any(m.ok for m in meas.values()):
            return fail("no BBs measurable", P, len(cands.uv), start)
        rej_pass: dict[str, int] = {}
        good = check_consistency(model, meas, radii, peak, s, status, rej_pass)
        for j in good:
            uv[j] = meas[j].uv
            sig[j] = meas[j].sigma
            status[j] = BB_FOUND
        if len(good) >= 6 and off_one_plane(model.world[good]):
            P_new = dlt_matrix(uv[good], model.world[good])
            moved = float(np.max(np.linalg.norm(_apply(P_new, model.world[on]) - pred[on], axis=1), initial=0.0))
            P = P_new
            if attempt < 2:
                radii_new = _radii_from_P(P, model.world, model.diameters)
                on2, merged2, _ = predict_status(_apply(P, model.world), radii_new, shape, s)
                # again if the prediction moved, or if it changes what is on the panel or merged
                if moved > 0.3 or not (np.array_equal(on2, on) and np.array_equal(merged2, merged)):
                    radii = radii_new
                    continue
        break
    for k, v in rej_pass.items():
        rejects[k] = rejects.get(k, 0) + v
    why = _not_a_camera(P, view, model.world[good], uv[good], sig[good]) if len(good) >= 6 else ""
    if why:
        # a DLT bends to fit a few wrong labels; a real panel's camera has no skew, square pixels
        # and a focal length near the nominal SDD / pitch: these labels are not to be trusted
        status[good] = BB_REJECTED
        uv[good], sig[good] = np.nan, np.nan
        rejects["view's fit is not a physical camera"] = rejects.get("view's fit is not a physical camera", 0) + len(good)
        return fail(f"the fitted projection is not a physical camera ({why}): labels not trusted", None,
                    len(cands.uv), start)
    reason = model.rule.why_not(status == BB_FOUND, model.labels) if model.rule is not None else ""
    extra = max(0, len(cands.uv) - len(good))
    return ViewResult(uv, sig, status, labelling, reason, rejects, extra, P, start, len(cands.uv))


def _align(L: np.ndarray, view: Orbit, model: PhantomModel, s: DetectSettings, grid: PoseGrid,
           predicted: np.ndarray | None, pose_free: bool, nominal_radii: np.ndarray):
    """Stages 1-3 of :func:`detect_view`: candidates and alignment, from the prediction when it
    matches, else pose-free (``pose_free``). Returns (alignment or None, candidates, start, why it
    failed, blobs found when it failed)."""
    shape = view.detector.shape
    axis_dir = model.phantom.pose.apply_dir(np.array([0.0, 1.0, 0.0]))

    def axis_angle_of(P):
        c = model.phantom.pose.apply(model.centre[None])[0]
        ax = _apply(P, np.array([c - 50 * axis_dir, c + 50 * axis_dir]))
        return math.atan2(ax[1, 0] - ax[0, 0], ax[1, 1] - ax[0, 1])

    # an achiral phantom (cho24 is: a mirror plane through its axis and the marker) fits a mirrored
    # camera exactly with mirrored labels; only the nominal camera's handedness is physical
    hand0 = _handedness(view.matrices()[0], model.world)

    def proper(a):
        return _handedness(a.P, model.world) == hand0

    al, cands, start = None, None, ""
    if predicted is not None and np.all(np.isfinite(predicted)):
        radii = _radii_from_P(predicted, model.world, model.diameters)
        cands = find_candidates(L, model, radii, s, axis_angle_of(predicted))
        al = refine_alignment(model, cands.uv, P=predicted, gate0=2 * s.gate, settings=s,
                              shift_search=float(np.clip(0.15 * grid.radius, 10.0, 60.0)), radii=radii)
        on_p, merged_p, _ = predict_status(_apply(predicted, model.world[model.align]), radii[model.align], shape, s)
        n_exp = int(np.sum(on_p & ~merged_p))
        if al is not None and (al.n < max(7, 0.6 * n_exp) or not proper(al)):
            al = None
        start = "predicted"
    if al is None:
        if not pose_free:
            return None, None, "predicted", "the prediction from the neighbouring views does not match", 0
        first = find_candidates(L, model, nominal_radii, s, None)
        if len(first.uv) < 4:
            return None, None, "pose-free", "no BBs found", len(first.uv)
        best = None
        for score, q in pose_free_start(first, grid, shape, s):
            a = refine_alignment(model, first.uv, pred_uv=q, gate0=float(np.clip(0.05 * grid.radius, 3.0, 15.0)),
                                 settings=s)
            if a is not None and proper(a) and (best is None or (a.n, -a.rms) > (best.n, -best.rms)):
                best = a
            if best is not None and best.n >= 0.9 * min(len(model.align), len(first.uv)) and best.rms < 0.5:
                break
        if best is None:
            return None, None, "pose-free", "too few shadows match the phantom model in any pose", len(first.uv)
        al, start = best, "pose-free"
        radii = _radii_from_P(al.P, model.world, model.diameters)
        cands = find_candidates(L, model, radii, s, axis_angle_of(al.P))
        al2 = refine_alignment(model, cands.uv, P=al.P, gate0=s.gate, settings=s, radii=radii)
        if al2 is not None and proper(al2):
            al = al2
    return al, cands, start, "", 0


def _not_a_camera(P: np.ndarray, view: Orbit, X: np.ndarray, uv: np.ndarray, sig: np.ndarray,
                  sdd_range: tuple[float, float] = (0.6, 1.6)) -> str:
    """"" when the found BBs (world ``X``, centres ``uv`` px, ``sig``) fit a camera of the
    9-parameter model (no skew, the panel's pixels) as well as they fit the DLT ``P``, with an SDD
    near the nominal's; else what is wrong. A DLT has two more degrees of freedom than a panel and
    bends them to fit a few wrong labels; the physical model cannot."""
    from .calib.refine import refine_view
    from .geometry import GeometryError, params_from_general_matrix_mm

    if P is None or not np.all(np.isfinite(P)):
        return "no matrix"
    det = view.detector
    try:
        p0 = params_from_general_matrix_mm(det.index_to_mm @ P)[0]
    except (GeometryError, np.linalg.LinAlgError) as e:
        return str(e).split(": ", 1)[-1]
    sdd0 = float(view.param("sdd")[0])
    if not sdd_range[0] <= p0[1] / sdd0 <= sdd_range[1]:
        return f"source-detector distance {p0[1] / sdd0:.2f} x the nominal"
    try:
        p, _, _, _, ok = refine_view(p0, uv, np.maximum(sig, 1e-3), X, det, robust=False, max_nfev=100)
        res = Orbit(p[None], det).project(X)[0] - uv
    except (GeometryError, ValueError, np.linalg.LinAlgError):
        return "the 9-parameter fit failed"
    rms = float(np.sqrt(np.mean(np.sum(res ** 2, 1))))
    rms_dlt = float(np.sqrt(np.mean(np.sum((_apply(P, X) - uv) ** 2, 1))))
    if not ok or rms > max(0.3, 4.0 * rms_dlt):
        return f"a panel's camera leaves {rms:.2f} px RMS where the DLT leaves {rms_dlt:.2f}"
    return ""


# --------------------------------------------------------------------------------------------
# Many views
# --------------------------------------------------------------------------------------------

class _Frames:
    """Random access to a scan's projections, a chunk at a time (a scan is never held whole)."""

    def __init__(self, get_block: Callable[[int, int], np.ndarray], n: int, chunk: int, keep: int = 4):
        self.get_block, self.n, self.chunk, self.keep = get_block, n, max(1, chunk), keep
        self._blocks: dict[int, np.ndarray] = {}  # the last chunks read, oldest first

    def __getitem__(self, i: int) -> np.ndarray:
        s = (i // self.chunk) * self.chunk
        block = self._blocks.pop(s, None)
        if block is None:  # the sweeps go chunk by chunk; the repair pass hops between a few
            block = self.get_block(s, min(self.n, s + self.chunk))
            while len(self._blocks) >= self.keep:
                self._blocks.pop(next(iter(self._blocks)))
        self._blocks[s] = block
        return block[i - s]

    @classmethod
    def from_blocks(cls, blocks: Iterable[tuple[int, np.ndarray]], n: int) -> "_Frames":
        frames: dict[int, np.ndarray] = {}
        for start, block in blocks:
            for k in range(block.shape[0]):
                frames[start + k] = block[k]
        if len(frames) != n or set(frames) != set(range(n)):
            raise DetectError(f"only {len(frames)} of {n} projections were read")
        return cls(lambda a, b: np.stack([frames[i] for i in range(a, b)]), n, 1)


def _fit_axis(centres: np.ndarray, g: np.ndarray):
    """Rotation axis from camera centres ``c_i = o + cos(g_i) U + sin(g_i) V`` (linear least squares).

    Returns ``(o, a, U, V, rms)`` with ``a = U x V / |U x V|`` (the sources turn about ``+a`` as the
    nominal angle grows) or None when the angles span too little or the fit is not a circle."""
    if len(g) < 3 or np.ptp(g) < np.radians(15):
        return None
    A = np.stack([np.ones_like(g), np.cos(g), np.sin(g)], 1)
    keep = np.ones(len(g), bool)
    for _ in range(4):  # a mislabelled or misfitted view is far off the circle: drop it
        if keep.sum() < 3 or np.ptp(g[keep]) < np.radians(15):
            return None
        sol, *_ = np.linalg.lstsq(A[keep], centres[keep], rcond=None)
        res = np.linalg.norm(A @ sol - centres, axis=1)
        new = res < max(20.0, 5.0 * float(np.median(res[keep])))
        if np.array_equal(new, keep):
            break
        keep = new
    o, U, V = sol
    ru, rv = np.linalg.norm(U), np.linalg.norm(V)
    if not (ru > 0 and rv > 0 and 0.7 < ru / rv < 1.4 and abs(U @ V) < 0.3 * ru * rv):
        return None
    a = np.cross(U, V)
    a /= np.linalg.norm(a)
    rms = float(np.sqrt(np.mean(np.sum((A @ sol - centres)[keep] ** 2, 1))))
    return o, a, U, V, rms


def _pose_from_axis(model: PhantomModel, fit) -> tuple[np.ndarray, np.ndarray]:
    """The phantom's pose in the fixed frame (isocentre = the source circle's centre, y = rotation
    axis, z = the source's direction at nominal gantry 0): (offset mm, (tx, ty, tz) rad)."""
    o, a, U, _, _ = fit
    z = U - (U @ a) * a
    z /= np.linalg.norm(z)
    x = np.cross(a, z)
    Rwm = np.stack([x, a, z])  # file frame -> fixed frame (rows: fixed axes in file coordinates)
    pose = model.phantom.pose
    R = Rwm @ pose.rotation
    offset = Rwm @ (pose.apply(np.zeros((1, 3)))[0] - o)
    return offset, Pose.angles_of(R)


def _pose_report(model: PhantomModel, centres: np.ndarray, g: np.ndarray, seed: int = 0) -> dict | None:
    fit = _fit_axis(centres, g)
    if fit is None:
        return None
    off, ang = _pose_from_axis(model, fit)
    rng = np.random.default_rng(seed)
    boots = []
    for _ in range(64):
        k = rng.integers(0, len(g), len(g))
        f = _fit_axis(centres[k], g[k])
        if f is not None:
            o2, a2 = _pose_from_axis(model, f)
            boots.append(np.r_[o2, wrap_angle(a2 - ang)])
    b = np.array(boots) if boots else np.full((1, 6), np.nan)
    sd = np.std(b, 0) if len(b) > 1 else np.full(6, np.nan)
    return {"offset_mm": [float(v) for v in off], "offset_std_mm": [float(v) for v in sd[:3]],
            "tilt_x_deg": float(np.degrees(ang[0])), "tilt_z_deg": float(np.degrees(ang[2])),
            "turn_deg": float(np.degrees(ang[1])),
            "tilt_x_std_deg": float(np.degrees(sd[3])), "tilt_z_std_deg": float(np.degrees(sd[5])),
            "turn_std_deg": float(np.degrees(sd[4])),
            "views": int(len(g)), "orbit_radius_mm": float(0.5 * (np.linalg.norm(fit[2]) + np.linalg.norm(fit[3]))),
            "axis_fit_rms_mm": fit[4],
            "convention": "fixed frame: isocentre at the centre of the source circle, y the rotation axis, z toward "
                          "the source at nominal gantry 0; tilts as the phantom file's pose (R = Ry(turn) Rx(tilt_x) "
                          "Rz(tilt_z))"}


def _permute(r: ViewResult, perm: np.ndarray) -> None:
    """Relabel a view's results: what was BB j is BB perm[j]."""
    for name in ("uv", "sigma", "status"):
        a = getattr(r, name)
        b = a.copy()
        b[perm] = a
        setattr(r, name, b)


def detect_projections(blocks: Iterable[tuple[int, np.ndarray]] | Callable[[int, int], np.ndarray], nominal: Orbit,
                       phantom: Phantom, kind: str, i0: float | None, settings: DetectSettings | None = None, *,
                       progress: Callable[[int], None] | None = None, chunk: int = 16) -> BBDetections:
    """Detect BBs in a scan's projections: ``(first_view, block)`` chunks (all of them) or a reader
    ``get(start, stop) -> (stop - start, rows, cols)`` for random access (e.g. from a scan file).

    ``kind`` is ``"intensity"`` (needs ``i0``) or ``"line_integral"``; ``i0`` on line integrals
    means they carry Poisson noise at that dose (used for the uncertainties). Raises
    :class:`MirroredPanelError` when the views are a mirror image of the phantom.

    Parameters
    ----------
    blocks : iterable of (int, ndarray) or callable
        The projections: ``(first_view, (n, rows, cols) block)`` pairs covering every view, or a
        reader ``get(start, stop)``.
    nominal : Orbit
        The scan's nominal geometry (N views).
    phantom : Phantom
        The phantom file (its BB layout; the fitted matrices are in its frame).
    kind : str
        ``"intensity"`` or ``"line_integral"``.
    i0 : float or None
        Unattenuated intensity (photons for Poisson uncertainties).
    settings : DetectSettings, optional
        The thresholds (default :class:`DetectSettings`).
    progress : callable, optional
        Called with the number of views done since the last call.
    chunk : int, optional
        Views a reader is asked for at a time (default 16).

    Returns
    -------
    BBDetections
        The labelled centres of every view, with the fitted matrices and the measured pose.

    Raises
    ------
    DetectError
        A scan without views, a projection of another shape than the geometry's detector, or a
        phantom that detection cannot align on.
    MirroredPanelError
        Views that fit only a mirror image of the phantom.
    """
    s = settings or DetectSettings()
    model = PhantomModel.from_phantom(phantom, s)
    N, M = len(nominal), len(model.world)
    if N == 0:
        raise DetectError("the scan has no views")
    frames = _Frames(blocks, N, chunk) if callable(blocks) else _Frames.from_blocks(blocks, N)
    grid = pose_grid(nominal[0], model, s)
    g = np.unwrap(nominal.source_gantry_angles())
    results: list[ViewResult | None] = [None] * N

    def run(i, predicted=None, pose_free=True) -> ViewResult:
        img = frames[i]
        if img.shape != nominal.detector.shape:
            raise DetectError(f"projection {i} has shape {img.shape}, the geometry says {nominal.detector.shape}")
        if not np.all(np.isfinite(img)):
            return ViewResult(np.full((M, 2), np.nan), np.full(M, np.nan), np.full(M, BB_MISSING, int), "",
                              "non-finite pixels (NaN or infinity)", {}, 0, None)
        L = to_line_integral(img, kind, i0)
        return detect_view(L, nominal[i], model, s, i0=i0, predicted=predicted, grid=grid, pose_free=pose_free)

    # ---- scouts: where does tracking start ---------------------------------------------------
    scouts = np.unique(np.round(np.linspace(0, N - 1, min(N, s.scout_views))).astype(int))
    best = None
    for i in scouts:
        r = run(int(i))
        results[int(i)] = r
        if r.P is not None and not r.reason and (best is None or r.score > results[best].score):
            best = int(i)
    if best is None:  # no scout usable: take any scout that aligned at all
        al = [int(i) for i in scouts if results[int(i)].P is not None]
        best = max(al, key=lambda i: results[i].score) if al else None

    # ---- tracking both ways from the best view -------------------------------------------------
    default_axis = (model.phantom.pose.apply(np.zeros((1, 3)))[0], np.array([0.0, 1.0, 0.0]))
    axis = default_axis
    done: list[int] = []

    def refit_axis():
        nonlocal axis
        ok = [i for i in done if results[i].P is not None and not results[i].reason]
        if len(ok) >= 3:
            c = np.array([_camera_centre(results[i].P) for i in ok])
            f = _fit_axis(c, g[ok])
            if f is not None:
                axis = (f[0], f[1])

    def sweep(order, first_prior):
        last = first_prior
        for n_done, i in enumerate(order):
            pred = None
            if last is not None:
                pred = results[last].P @ _motion(axis, g[i] - g[last])
            r = run(i, pred)
            results[i] = r
            done.append(i)
            if r.P is not None and not r.reason:
                last = i
            if n_done % 10 == 9:
                refit_axis()
            if progress is not None:
                progress(1)

    if best is None:
        sweep(list(range(N)), None)
    else:
        done.append(best)
        if progress is not None:
            progress(1)
        step = abs(float(np.median(np.diff(g)))) if N > 1 else 0.0
        closed = N > 2 and abs(abs(g[-1] - g[0]) + step - 2 * np.pi) < 0.5 * step + 1e-9
        if closed:  # a full circle: the last view neighbours the first; each way covers half of it
            half = (N - 1) // 2
            sweep([(best + k) % N for k in range(1, N - half)], best)
            refit_axis()
            sweep([(best - k) % N for k in range(1, half + 1)], best)
        else:
            sweep(list(range(best + 1, N)), best)
            refit_axis()
            sweep(list(range(best - 1, -1, -1)), best)
    refit_axis()

    # ---- repair: a view that failed is tried again from the nearest usable view on either side
    # (moved about the measured axis), nearest first, so that repaired views help their neighbours
    def usable(i):
        return results[i] is not None and results[i].P is not None and not results[i].reason

    blank = ("blank", "non-finite")
    todo = [i for i in range(N) if not usable(i) and not results[i].reason.startswith(blank)]
    n_repaired = 0
    for _ in range(3):
        ok = [i for i in range(N) if usable(i)]
        if not ok or not todo:
            break
        dist = {i: min(abs(float(wrap_angle(g[i] - g[j]))) for j in ok) for i in todo}
        changed = False
        for i in sorted(todo, key=lambda i: dist[i]):
            if dist[i] > np.radians(30):
                break  # too far for a prediction to hold
            ok = [j for j in range(N) if usable(j)]
            j = min(ok, key=lambda k: (abs(float(wrap_angle(g[k] - g[i]))), results[k].labelling != "marker"))
            r = run(i, results[j].P @ _motion(axis, g[i] - g[j]), pose_free=False)
            if r.P is not None and not r.reason:
                results[i] = r
                n_repaired += 1
                changed = True
        todo = [i for i in todo if not usable(i)]
        if not changed:
            break
        refit_axis()

    # ---- over the scan: axis, sense, symmetry, consistency, pose ------------------------------
    notes_extra: dict = {"views_repaired_from_neighbours": n_repaired}
    fit, disagree, pose = _labels_over_scan(results, model, nominal, g, notes_extra)
    _withdraw_unverified(results)
    _mirrored_failures(results, frames, nominal, model, s, kind, i0, grid)
    return _assemble(results, model, nominal, s, g, fit, axis, best, disagree, pose, notes_extra)


def _labels_over_scan(results: list, model: PhantomModel, nominal: Orbit, g: np.ndarray, notes_extra: dict):
    """:func:`detect_projections` over the whole scan, once every view is tracked: the panel's sense,
    the rotation axis, the labels of the views a fallback labelled (by their reference neighbours),
    turns about the axis a phantom without a marker cannot show (nearest its file's pose), views whose
    labels disagree with both neighbours (flagged), and the phantom's pose. Relabels ``results`` in
    place and notes what it did in ``notes_extra``; returns (axis fit or None, the flagged views, the
    pose report or None). Raises :class:`MirroredPanelError`."""
    N = len(results)
    disagree: list[int] = []
    good = [i for i in range(N) if results[i].P is not None and not results[i].reason]
    if good:
        hand_nom = _handedness(nominal.matrices()[good[0]], model.world)
        hands = np.array([_handedness(results[i].P, model.world) for i in good])
        if np.mean(hands != hand_nom) > 0.5:
            raise MirroredPanelError(f"{FLIP_HINT} ({int(np.sum(hands != hand_nom))} of {len(good)} views fit only "
                                     "a mirrored camera)")
    # the views whose labels were seen (the marker) are the reference, when there are enough
    ref = [i for i in good if results[i].labelling == "marker"] if model.has_marker else []
    if len(ref) < 3 or np.ptp(g[ref]) < np.radians(15):
        ref = good

    def centres_of(idx):
        return np.array([_camera_centre(results[i].P) for i in idx]).reshape(-1, 3)

    def relabel_all(sy):
        S = model.world_transform(sy)
        for r in results:
            if r is not None:
                _permute(r, sy.perm)
                if r.P is not None:
                    r.P = r.P @ np.linalg.inv(S)

    fit = _fit_axis(centres_of(ref), g[ref]) if ref else None
    if fit is not None and fit[1] @ model.phantom.pose.apply_dir(np.array([0.0, 1.0, 0.0])) < 0:
        flip = [sy for sy in model.sym_full if sy.flips_axis]
        if not flip:
            raise MirroredPanelError(
                f"{FLIP_HINT} (the sources turn the wrong way about the phantom's axis: with this phantom that is "
                "a mirror image, or the phantom lies upside down)")
        relabel_all(flip[0])
        fit = _fit_axis(centres_of(ref), g[ref])
        notes_extra["relabelled"] = "half-turn symmetry (the phantom's axis points against the rotation axis)"
    if fit is not None and len(model.sym_align) > 1:
        _relabel_by_neighbours(results, model, g, good, ref, (fit[0], fit[1]), notes_extra)
    if not model.has_marker and fit is not None:
        # turns about the axis cannot be seen: take the one nearest the phantom file's pose
        rots = [sy for sy in model.sym_full if not sy.flips_axis]
        if len(rots) > 1:
            target = float(np.radians(model.phantom.pose.tilt_deg[1]))
            c0 = centres_of(ref)
            best_k, best_d = 0, np.inf
            for k, sy in enumerate(rots):
                S = model.world_transform(sy)
                f2 = _fit_axis(c0 @ S[:3, :3].T + S[:3, 3], g[ref])
                if f2 is None:
                    continue
                d = abs(float(wrap_angle(_pose_from_axis(model, f2)[1][1] - target)))
                if d < best_d - 1e-9:
                    best_k, best_d = k, d
            if best_k:
                relabel_all(rots[best_k])
    centres = centres_of(good)
    fit = _fit_axis(centres, g[good]) if good else None
    # consistency with the neighbours: a view whose BBs fit a symmetric relabelling of the reference
    # views' predictions on both sides much better than its own labels is flagged
    if fit is not None and len(good) >= 3 and len(model.sym_align) > 1:
        disagree = _disagreeing(results, model, g, good, ref if len(ref) >= 3 else good, (fit[0], fit[1]))
        for i in disagree:
            results[i].reason = ("labels disagree with the neighbouring views (a symmetric labelling; marker "
                                 "misread or the nominal angles are wrong)")
    pose = _pose_report(model, centres, g[good]) if fit is not None else None
    return fit, disagree, pose


def _side_refs(g: np.ndarray, i: int, pool) -> list[int]:
    """The nearest view of ``pool`` before and after view ``i`` in gantry angle ``g`` (either may be missing)."""
    d = {j: float(wrap_angle(g[j] - g[i])) for j in pool if j != i}
    before = [j for j in d if d[j] < 0]
    after = [j for j in d if d[j] > 0]
    return ([max(before, key=lambda j: d[j])] if before else []) + ([min(after, key=lambda j: d[j])] if after else [])


def _sym_distances(results: list, model: PhantomModel, g: np.ndarray, i: int, j: int, ax) -> list[float]:
    """Median image distance of view ``i``'s found BBs from view ``j``'s prediction of them (moved about
    the axis ``ax``) under every symmetric relabelling (identity first)."""
    r = results[i]
    f = np.flatnonzero(r.status == BB_FOUND)
    Pp = results[j].P @ _motion(ax, g[i] - g[j])
    return [float(np.median(np.linalg.norm(_apply(Pp, model.world[sy.perm[f]]) - r.uv[f], axis=1)))
            for sy in model.sym_align]


def _relabel_by_neighbours(results: list, model: PhantomModel, g: np.ndarray, good: list, ref: list, ax,
                           notes_extra: dict) -> None:
    """Views labelled by a fallback follow the reference views ``ref`` on either side, moved about the
    axis ``ax``: the symmetric relabelling the nearer-fitting side prefers by half is taken (in place)."""
    for i in good:
        if (i in ref and ref is not good) or np.sum(results[i].status == BB_FOUND) < 3:
            continue
        ds = [_sym_distances(results, model, g, i, j, ax) for j in _side_refs(g, i, ref)]
        if not ds:
            continue
        d = np.min(np.array(ds), 0)  # the nearer-fitting side decides each hypothesis
        k = int(np.argmin(d))
        if k and d[k] < 0.5 * d[0]:
            sy = model.sym_align[k]
            r = results[i]
            _permute(r, sy.perm)
            r.P = r.P @ np.linalg.inv(model.world_transform(sy))
            if r.labelling == "marker":
                r.labelling = "tracked"
            notes_extra["relabelled_by_neighbours"] = notes_extra.get("relabelled_by_neighbours", 0) + 1


def _disagreeing(results: list, model: PhantomModel, g: np.ndarray, good: list, pool: list, ax) -> list[int]:
    """The views of ``good`` whose BBs fit a symmetric relabelling of the predictions of ``pool``'s
    views on both sides (moved about the axis ``ax``) much better than their own labels."""
    out = []
    for i in good:
        if np.sum(results[i].status == BB_FOUND) < 3:
            continue
        nb = _side_refs(g, i, pool)
        if not nb:
            continue
        votes = []
        for j in nb:
            d = _sym_distances(results, model, g, i, j, ax)
            kk = int(np.argmin(d))
            votes.append(kk != 0 and d[kk] < 0.5 * d[0])
        if all(votes):
            out.append(i)
    return out

def _withdraw_unverified(results: list) -> None:
    """A view too poor to calibrate cannot check its own labels (few BBs, a loose fit, perhaps a
    marker hidden): its BBs are not reported as found."""
    key = "in a view too poor to calibrate (labels not verified)"
    for r in results:
        if r is not None and r.reason:
            f = r.status == BB_FOUND
            if f.any():
                r.rejects[key] = r.rejects.get(key, 0) + int(f.sum())
                r.status[f] = BB_REJECTED
                r.uv[f], r.sigma[f] = np.nan, np.nan


def _mirrored_failures(results: list, frames, nominal: Orbit, model: PhantomModel, s: DetectSettings, kind: str,
                       i0: float | None, grid) -> None:
    """A mirrored panel of a chiral phantom: nothing aligns, its mirror image does. When fewer than
    half the views aligned, the three failed views with the most candidates are tried mirrored;
    raises :class:`MirroredPanelError` when most of them then align."""
    N = len(results)
    n_ok = sum(1 for r in results if r is not None and r.P is not None and not r.reason)
    if n_ok < 0.5 * N:
        tried = sorted((i for i in range(N) if results[i] is not None and results[i].P is None),
                       key=lambda i: -results[i].n_candidates)[:3]
        hits = 0
        for i in tried:
            img = frames[i]
            if not np.all(np.isfinite(img)):
                continue
            L = to_line_integral(img, kind, i0)[:, ::-1].copy()
            r = detect_view(L, nominal[i], model, s, i0=i0, grid=grid)
            if r.P is not None and not r.reason:
                hits += 1
        if tried and hits >= max(1, (len(tried) + 1) // 2):
            raise MirroredPanelError(f"{FLIP_HINT} ({hits} of {len(tried)} failed views align when mirrored)")


def _assemble(results: list, model: PhantomModel, nominal: Orbit, s: DetectSettings, g: np.ndarray, fit, axis,
              best, disagree: list, pose, notes_extra: dict) -> BBDetections:
    """The scan's :class:`BBDetections` from the views' results: a view that did not align has its
    BBs the nearest aligned view (moved about the axis), else the nominal geometry, puts off the
    panel marked outside; the notes say how each view was labelled and started, and why views failed."""
    N, M = len(results), len(model.world)
    reasons: dict[str, str] = {}
    uv = np.full((N, M, 2), np.nan)
    sig = np.full((N, M), np.nan)
    status = np.full((N, M), BB_MISSING, int)
    view_ok = np.zeros(N, bool)
    methods = np.full(N, "", object)
    starts = np.full(N, "", object)
    rejects: dict[str, int] = {}
    extra = np.zeros(N, int)
    mats = np.full((N, 3, 4), np.nan)
    aligned = [i for i in range(N) if results[i].P is not None]
    ax = (fit[0], fit[1]) if fit is not None else axis
    for i, r in enumerate(results):
        if r.P is None:
            # no alignment: what the nearest aligned view (moved by the gantry step), else the nominal
            # geometry, puts off the panel is 'outside'; the rest stays 'not found'
            if aligned:
                j = min(aligned, key=lambda k: abs(float(wrap_angle(g[k] - g[i]))))
                Pg = results[j].P @ _motion(ax, g[i] - g[j])
            else:
                Pg = nominal.matrices()[i]
            pr = _apply(Pg, model.world)
            rad = _radii_from_P(Pg, model.world, model.diameters)
            on = predict_status(pr, rad, nominal.detector.shape, s)[0]
            r.status = np.where(on, r.status, BB_OUTSIDE)
        uv[i], sig[i], status[i] = r.uv, r.sigma, r.status
        methods[i] = (r.labelling if model.has_marker else "nominal-gantry") if r.P is not None else ""
        starts[i] = r.start
        extra[i] = r.extra_blobs
        if r.P is not None:
            mats[i] = _normalise(r.P, model.world)
        for kk, v in r.rejects.items():
            rejects[kk] = rejects.get(kk, 0) + v
        if r.reason:
            reasons[str(i)] = r.reason
        else:
            view_ok[i] = True
    counts = {k: int(np.sum(methods == k)) for k in ("marker", "tracked", "nominal-gantry")}
    used = [k for k in ("marker", "tracked", "nominal-gantry") if counts[k]]
    labelling = "+".join(used) if used else "none"
    notes = {
        "method": "line-integral; background = opening by a line along the projected phantom axis; connected components; "
                  "pose-free start (oriented model x 2-D similarity votes) or prediction from the neighbouring views; "
                  "Hungarian + robust DLT alignment; symmetry by the marker / neighbours / nominal; windowed centroid "
                  "with annulus-median background",
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(s).items()},
        "view_rule": model.rule.describe() if model.rule is not None else "",
        "labelling_per_view": {**counts, "failed": int(N - sum(counts.values()))},
        "start_per_view": {"pose-free": int(np.sum(starts == "pose-free")), "predicted": int(np.sum(starts == "predicted"))},
        "tracking_started_at_view": best,
        "views_marker_fallback": [int(i) for i in np.flatnonzero(methods != "marker") if methods[i]] if model.has_marker else [],
        "views_labels_disagree": [int(i) for i in disagree],
        "views_not_ok": reasons,
        "rejections": rejects,
        "unlabelled_blobs_per_view_max": int(extra.max()) if N else 0,
        "phantom_has_marker": model.has_marker,
        "phantom_symmetries": {"alignment_set": len(model.sym_align), "all_bbs": len(model.sym_full)},
        "phantom_pose": pose,
        **notes_extra,
    }
    return BBDetections(uv, sig, status, model.labels.copy(), view_ok, labelling, notes, view_matrix=mats, pose=pose)


def detect_scan(scan: ScanInfo | str, *, phantom: Phantom | None = None, settings: DetectSettings | None = None,
                chunk: int = 16, progress: Callable[[int], None] | None = None) -> tuple[BBDetections, ScanInfo]:
    """Detect the BBs of a scan file, reading its projections a chunk at a time. Returns
    (detections, scan info).

    ``phantom`` overrides the phantom stored in the scan (as for a real scan, whose pose nobody
    knows: only the layout is used). Raises :class:`DetectError` when no view yields the phantom's
    BB pattern (no BBs, or a phantom that does not match the scan).

    Parameters
    ----------
    scan : ScanInfo or str
        A scan file's path, or its :class:`~cbctcal.io.ScanInfo` when the caller has read it.
    phantom : Phantom, optional
        Overrides the scan's phantom.
    settings : DetectSettings, optional
        The thresholds (default :class:`DetectSettings`).
    chunk : int, optional
        Views read at a time (default 16).
    progress : callable, optional
        Called with the number of views done since the last call.

    Returns
    -------
    detections : BBDetections
        The labelled BB centres of every view.
    info : ScanInfo
        The scan's info (with ``phantom`` in place of the stored one when given).

    Raises
    ------
    DetectError
        A scan that names no phantom (and none given), projections that cannot be read, or no
        usable view.
    MirroredPanelError
        A mirrored readout (:func:`detect_projections`).
    """
    info = scan if isinstance(scan, ScanInfo) else read_scan_info(scan)
    ph = phantom or info.phantom
    if ph is None:
        raise DetectError(f"{info.path}: the scan names no phantom; give one with --phantom")
    if phantom is not None:
        info = ScanInfo(info.path, info.kind, info.i0, info.nominal, phantom, info.truth, info.simulation,
                        info.provenance)

    def get(a, b):
        for _, block in iter_projections(info.path, b - a, a, b, allow_nonfinite=True):
            return block
        raise DetectError(f"{info.path}: projections {a}..{b - 1} could not be read")

    det = detect_projections(get, info.nominal, ph, info.kind, info.i0, settings, progress=progress, chunk=chunk)
    if not det.view_ok.any():
        found = int(np.sum(det.status == BB_FOUND))
        why = "no BBs were found" if found == 0 else f"only {found} BBs were found and no view has enough"
        raise DetectError(f"{info.path}: {why}; is this a scan of phantom '{ph.name}'? "
                          f"(first reason: {next(iter(det.notes['views_not_ok'].values()), '?')})")
    return det, info


def summarise(det: BBDetections) -> dict:
    """JSON-ready summary: BBs found per view (min, median), how many dropped and why, bad views, the pose.

    Parameters
    ----------
    det : BBDetections
        The detections of a scan.

    Returns
    -------
    dict
        ``views``, ``bbs_per_view``, ``labelling``, ``found_per_view_min``/``_median``,
        ``views_ok``/``views_not_ok``, ``status_counts``, ``rejections``, the first 50
        ``views_not_ok_reasons``, ``sigma_median_px`` (None without a found BB) and
        ``phantom_pose``.
    """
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
        "phantom_pose": det.notes.get("phantom_pose"),
    }


def detect_file(scan: ScanInfo | str, output, *, phantom: Phantom | None = None,
                settings: DetectSettings | None = None, force: bool = False,
                progress: Callable[[int], None] | None = None, command: str | None = None) -> dict:
    """Detect the BBs of a scan file and write them as a ``cbctcal-bbs`` file (docs/FORMAT.md).

    Parameters
    ----------
    scan : ScanInfo or str
        A scan file's path, or its :class:`~cbctcal.io.ScanInfo` when the caller has read it.
    output : str or path
        The BB file to write (atomically; an existing one only with ``force``).
    phantom : Phantom, optional
        Overrides the phantom stored in the scan (only its layout is used, see :func:`detect_scan`).
    settings : DetectSettings, optional
        The thresholds (default: its defaults).
    force : bool, optional
        Overwrite an existing ``output`` (default False).
    progress : callable, optional
        Called with the number of views done since the last call.
    command : str, optional
        The provenance the file records (the CLI passes its command line).

    Returns
    -------
    dict
        ``output`` and :func:`summarise` of the detections (what ``cbctcal detect`` prints).

    Raises
    ------
    DetectError
        As :func:`detect_scan` (no phantom, no usable view; :class:`MirroredPanelError` a mirrored
        readout).
    cbctcal.io.FormatError
        An output refused (one that exists, without ``force``).
    """
    from .io import write_bbs

    det, info = detect_scan(scan, phantom=phantom, settings=settings, progress=progress)
    write_bbs(output, det, info, force=force, command=command)
    return {"output": str(output), **summarise(det)}
