"""Detection's use of projection matrices: a matrix's axis angle, handedness, camera centre, focal
length and shadow radii, Hungarian matching, and the nominal ones (always through
:class:`cbctcal.geometry.Orbit`; docs/DETECT.md). Projecting through a matrix and the DLT are
:mod:`cbctcal.camera`'s."""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..camera.decompose import rq3
from ..geometry import Orbit, project_points
from ..rotations import rotation_from_vector


def _axis_angle(P: np.ndarray, centre: np.ndarray, axis_dir: np.ndarray) -> float:
    """The angle (rad) of the phantom axis' image under the 3x4 matrix ``P``: the axis through
    ``centre`` along ``axis_dir`` (world), 100 mm of it projected, ``atan2(du, dv)``."""
    ax = project_points(P, np.array([centre - 50 * axis_dir, centre + 50 * axis_dir]))
    return math.atan2(ax[1, 0] - ax[0, 0], ax[1, 1] - ax[0, 1])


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


def _shadow_integral(mu: float, diam, radii):
    """A BB's expected shadow integral, px: the sum over its shadow of ``mu`` times the sphere's
    chord, ``mu d (2/3) pi r^2`` for a BB of diameter ``d`` (mm) whose shadow has radius ``r`` px."""
    return mu * 4.0 / 3.0 * np.pi * 0.5 * diam * radii ** 2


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
