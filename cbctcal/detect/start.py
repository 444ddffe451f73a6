"""Stage 2: the pose-free start (:func:`pose_free_start`): the phantom's BBs projected for a grid of
3-D orientations (:func:`pose_grid`), candidate pairs voting for the 2-D similarity that maps a
pair of projected BBs onto them (docs/DETECT.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import Orbit, rot_y
from ..rotations import rotation_from_vector
from .candidates import Candidates
from .matrices import shadow_radii
from .model import PhantomModel
from .settings import DetectSettings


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

    @property
    def gate(self) -> float:
        """The pose-free start's matching gate, px: 5 % of the pattern's radius, 3 to 15 px (its
        hypotheses are scored, told apart and first matched within it)."""
        return float(np.clip(0.05 * self.radius, 3.0, 15.0))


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
    radii = shadow_radii(view, p + 0.0, model.diameters[model.align])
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
    gate = grid.gate
    med = np.median(cands.integral) if len(cands.integral) else 0.0
    quality = (cands.integral > 0.4 * med) & (cands.integral < 2.0 * med)
    rng = np.random.default_rng(0)
    lo, hi = s.magnification_range
    found: list[tuple[float, np.ndarray]] = []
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
            found.append((float(score[t]), np.stack([x[t], y[t]], 1).astype(float)))
        if found and max(f[0] for f in found) >= good_enough:
            break
    found.sort(key=lambda f: -f[0])
    out: list[tuple[float, np.ndarray]] = []
    for f in found:
        # distinct hypotheses only (the same pattern found from several bases)
        if any(np.median(np.linalg.norm(f[1] - o[1], axis=1)) < gate for o in out):
            continue
        out.append(f)
        if len(out) >= n_best:
            break
    return out
