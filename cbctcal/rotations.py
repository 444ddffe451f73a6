"""Generic rotation maths: the angle of a rotation, Rodrigues' formula, and the least-squares
rigid and similarity fits of two point sets (Kabsch, Umeyama). No geometry conventions live here
(those are :mod:`cbctcal.geometry`'s).
"""

from __future__ import annotations

import numpy as np


def rotation_angle_deg(m) -> np.ndarray:
    """The angle of a rotation matrix (or of each of a stack), ``arccos((trace - 1) / 2)``, deg.

    Parameters
    ----------
    m : (..., 3, 3) array_like
        Rotation matrices.

    Returns
    -------
    ndarray
        Their angles, deg, in [0, 180] (a 0-d array for one matrix).
    """
    m = np.asarray(m, float)
    return np.degrees(np.arccos(np.clip((np.trace(m, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)))


def rotation_from_vector(w) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis * angle, radians), Rodrigues' formula.

    Parameters
    ----------
    w : (3,) array_like
        The rotation vector, rad.

    Returns
    -------
    (3, 3) ndarray
        The rotation (first order below an angle of 1e-15 rad).
    """
    w = np.asarray(w, float).reshape(3)
    th = np.linalg.norm(w)
    if th < 1e-15:
        return np.eye(3) + np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    k = w / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * (kx @ kx)


def similarity_fit(model: np.ndarray, measured: np.ndarray, *,
                   scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares scale k, rotation R and translation t with ``measured ~ k R model + t``.

    Kabsch's SVD of the centred point sets' cross-covariance gives R (a reflection is turned into
    the nearest proper rotation); Umeyama's closed form gives k from the same singular values.

    Parameters
    ----------
    model, measured : (N, 3) array_like
        Corresponding points (mm), N >= 3 and not on one line.
    scale : bool
        Fit the scale too; otherwise k = 1 (a rigid motion, :func:`rigid_fit`).

    Returns
    -------
    k : float
        Scale (1.0 when ``scale`` is False).
    r : (3, 3) ndarray
        Proper rotation.
    t : (3,) ndarray
        Translation (mm).
    """
    a = np.asarray(model, float)
    b = np.asarray(measured, float)
    ca, cb = a.mean(0), b.mean(0)
    h = (a - ca).T @ (b - cb)
    u, sv, vt = np.linalg.svd(h)
    dd = np.array([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    r = vt.T @ np.diag(dd) @ u.T
    k = float((sv * dd).sum() / np.sum((a - ca) ** 2)) if scale else 1.0
    return k, r, cb - k * (r @ ca)


def rigid_fit(model: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation R and translation t with ``measured ~ R model + t`` (Kabsch).

    Parameters
    ----------
    model, measured : (N, 3) array_like
        Corresponding points (mm), N >= 3 and not on one line.

    Returns
    -------
    r : (3, 3) ndarray
        Proper rotation.
    t : (3,) ndarray
        Translation (mm).
    """
    _, r, t = similarity_fit(model, measured, scale=False)
    return r, t
