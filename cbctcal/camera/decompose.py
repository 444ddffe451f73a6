"""A general 3x4 camera matrix taken apart: RQ decomposition and the nearest 9-parameter geometry
(what a DLT's 11 degrees of freedom mean in RTK's parameters).
"""

from __future__ import annotations

import numpy as np

from ..geometry import GeometryError, camera_centre, euler_from_rotation


def rq3(a) -> tuple[np.ndarray, np.ndarray]:
    """RQ decomposition of a 3x3 matrix: ``a = k @ q`` with ``k`` upper triangular, ``q`` orthogonal.

    Parameters
    ----------
    a : (3, 3) array_like
        The matrix.

    Returns
    -------
    k : (3, 3) ndarray
        Upper triangular (its diagonal's signs not normalised).
    q : (3, 3) ndarray
        Orthogonal.
    """
    a = np.asarray(a, float)
    flip = np.eye(3)[::-1]
    q_, r_ = np.linalg.qr((flip @ a).T)
    k = flip @ r_.T @ flip
    q = flip @ q_.T
    return k, q


def params_from_general_matrix_mm(m) -> np.ndarray:
    """Nearest 9-parameter geometry to general 3x4 matrices (world mm -> detector mm), (N, 9).

    A DLT matrix has 11 degrees of freedom (skew and unequal focal lengths included); the
    9-parameter model has none of these. RQ-decompose ``M[:, :3] = K Q``, keep the rotation ``Q``
    and the camera centre (the matrix's null vector, exact for any ``K``), and take ``sdd`` as the
    mean of the two focal lengths and the piercing point from ``K``'s last column; skew is dropped.
    Exact for a matrix of the model. Raises :class:`cbctcal.geometry.GeometryError` for a degenerate or mirrored
    camera.

    Parameters
    ----------
    m : (N, 3, 4) or (3, 4) array_like
        Matrices, world mm -> detector mm (homogeneous), any scale and sign.

    Returns
    -------
    (N, 9) ndarray
        RTK parameters (:data:`cbctcal.geometry.PARAM_NAMES`), mm and rad.

    Raises
    ------
    GeometryError
        A degenerate matrix, a negative source-detector distance, or a mirrored detector or an
        isocentre behind the source.
    """
    m = np.asarray(m, dtype=float).reshape(-1, 3, 4)
    out = np.empty((m.shape[0], 9))
    for i, mi in enumerate(m):
        a = mi[:, :3]
        if not np.all(np.isfinite(mi)) or abs(np.linalg.det(a)) < 1e-300:
            raise GeometryError(f"view {i}: degenerate projection matrix")
        c = camera_centre(mi)
        k, q = rq3(a)
        # normalise: K[2,2] = 1 with q's third row = unit normal (toward the source: RTK's r2)
        s = np.diag(np.sign(np.diag(k)))
        k, q = k @ s, s @ q  # now diag(k) > 0
        k = k / k[2, 2]
        # RTK: M[:, :3] ~ [[-sdd, 0, u0], [0, -sdd, v0], [0, 0, 1]] R, so flip rows 0, 1 of q.
        f2 = np.diag([-1.0, -1.0, 1.0])
        k, q = k @ f2, f2 @ q
        if np.linalg.det(q) < 0:  # M's overall sign is arbitrary: -M = K (-Q)
            q = -q
        sdd = -0.5 * (k[0, 0] + k[1, 1])
        if sdd <= 0:
            raise GeometryError(f"view {i}: matrix implies a negative source-detector distance")
        s_r = q @ c
        if s_r[2] <= 0:
            raise GeometryError(f"view {i}: matrix implies a mirrored detector or an isocentre behind the source")
        u0, v0 = k[0, 2], k[1, 2]
        g, out_, in_ = euler_from_rotation(q)[0]
        out[i] = (s_r[2], sdd, g, s_r[0] - u0, s_r[1] - v0, out_, in_, s_r[0], s_r[1])
    return out
