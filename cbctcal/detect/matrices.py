"""Detection's use of projection matrices: a matrix's axis angle, handedness, focal length and
shadow radii, the motion between views about the rotation axis, and the nominal ones (always through
:class:`cbctcal.geometry.Orbit`; docs/DETECT.md). Projecting through a matrix and the DLT are
:mod:`cbctcal.camera`'s."""

from __future__ import annotations

import math

import numpy as np

from ..camera.decompose import rq3
from ..geometry import Orbit, project_points
from ..rotations import rotation_from_vector


def axis_angle(P: np.ndarray, centre: np.ndarray, axis_dir: np.ndarray) -> float:
    """The angle of the phantom axis' image under a camera: the axis through ``centre`` along
    ``axis_dir`` (world), 100 mm of it projected, ``atan2(du, dv)``.

    Parameters
    ----------
    P : numpy.ndarray
        The 3x4 projection matrix.
    centre : numpy.ndarray
        A point of the phantom axis (world, mm).
    axis_dir : numpy.ndarray
        The axis' unit direction (world).

    Returns
    -------
    float
        The image's angle, rad.
    """
    ax = project_points(P, np.array([centre - 50 * axis_dir, centre + 50 * axis_dir]))
    return math.atan2(ax[1, 0] - ax[0, 0], ax[1, 1] - ax[0, 1])


def normalise(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Scale ``P`` so that its third row's first three entries have unit norm and the depth of the
    points ``X`` is positive; the depth is then in mm along the principal ray.

    Parameters
    ----------
    P : numpy.ndarray
        The 3x4 projection matrix.
    X : numpy.ndarray
        Points in front of the camera (world, mm), (N, 3): their mean fixes the sign.

    Returns
    -------
    numpy.ndarray
        The scaled 3x4 matrix.
    """
    P = P / np.linalg.norm(P[2, :3])
    w = np.concatenate([X.mean(0), [1.0]]) @ P[2]
    return -P if w < 0 else P


def handedness(P: np.ndarray, X: np.ndarray) -> int:
    """The handedness of a camera: the sign of the determinant of its left 3x3 block, once
    normalised (:func:`normalise`) against the points ``X``.

    Parameters
    ----------
    P : numpy.ndarray
        The 3x4 projection matrix.
    X : numpy.ndarray
        Points in front of the camera (world, mm), (N, 3).

    Returns
    -------
    int
        +1 or -1 (0 for a degenerate matrix).
    """
    Pn = normalise(P, X)
    return int(np.sign(np.linalg.det(Pn[:, :3])))


def _focal_px(P: np.ndarray) -> float:
    k, _ = rq3(P[:, :3])
    k = k / k[2, 2]
    return float(math.sqrt(abs(k[0, 0] * k[1, 1])))


def radii_from_P(P: np.ndarray, world: np.ndarray, diam: np.ndarray) -> np.ndarray:
    """Shadow radius (px) of each BB under the camera ``P``: ``d / 2 * f / depth``.

    Parameters
    ----------
    P : numpy.ndarray
        The 3x4 projection matrix.
    world : numpy.ndarray
        The BB centres (world, mm), (N, 3).
    diam : numpy.ndarray
        The BB diameters, mm, (N,).

    Returns
    -------
    numpy.ndarray
        The shadow radii, px, (N,).
    """
    Pn = normalise(P, world)
    depth = np.concatenate([world, np.ones((len(world), 1))], 1) @ Pn[2]
    return 0.5 * diam * _focal_px(Pn) / np.maximum(depth, 1e-6)


def shadow_radii(view: Orbit, world: np.ndarray, diam: np.ndarray) -> np.ndarray:
    """Predicted shadow radius of each BB, px (nominal magnification).

    Parameters
    ----------
    view : Orbit
        One view of the nominal orbit.
    world : numpy.ndarray
        The BB centres (world, mm), (N, 3).
    diam : numpy.ndarray
        The BB diameters, mm, (N,).

    Returns
    -------
    numpy.ndarray
        The shadow radii, px, (N,).
    """
    src = view.source_positions()[0]
    _, _, n = view.detector_axes()
    depth = (src - world) @ n[0]
    sdd = view.param("sdd")[0]
    pitch = 0.5 * (view.detector.pitch_u + view.detector.pitch_v)
    return 0.5 * diam * sdd / depth / pitch


def shadow_integral(mu: float, diam, radii):
    """A BB's expected shadow integral, px: the sum over its shadow of ``mu`` times the sphere's
    chord, ``mu d (2/3) pi r^2`` for a BB of diameter ``d`` (mm) whose shadow has radius ``r`` px.

    Parameters
    ----------
    mu : float
        The BB's attenuation, 1/mm.
    diam : float or numpy.ndarray
        The BB diameter(s) ``d``, mm.
    radii : float or numpy.ndarray
        The shadow radius (radii) ``r``, px.

    Returns
    -------
    float or numpy.ndarray
        The expected integral(s), of the broadcast shape.
    """
    return mu * 4.0 / 3.0 * np.pi * 0.5 * diam * radii ** 2


def motion(axis: tuple[np.ndarray, np.ndarray], dg: float) -> np.ndarray:
    """4x4 world (file frame) transform that brings view ``g + dg``'s camera onto view ``g``'s:
    a rotation by ``-dg`` about the rotation axis (point, unit direction), so that
    ``P(g + dg) = P(g) @ motion``.

    Parameters
    ----------
    axis : tuple of numpy.ndarray
        The rotation axis: a point on it (mm) and its unit direction (world).
    dg : float
        The gantry angle step, rad.

    Returns
    -------
    numpy.ndarray
        The 4x4 transform.
    """
    o, a = axis
    r = rotation_from_vector(-dg * np.asarray(a, float))
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = o - r @ o
    return out
