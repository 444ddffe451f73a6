"""The normalised DLT (Hartley & Zisserman, Alg. 7.1): a general 3x4 camera matrix from >= 6
non-coplanar correspondences, and its robust form (outliers removed by refitting) that detection uses.

The one DLT: detect's camera fits (pixel indices), calibrate's starts and report's drawing (detector mm).
"""

from __future__ import annotations

import numpy as np

from ..geometry import project_points
from .rule import off_one_plane


class DLTFailure(Exception):
    """The DLT of one view failed: too few points, or a degenerate configuration."""


def dlt_matrix(xy: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """3x4 matrix P with ``xy ~ P [pts, 1]`` from >= 6 non-coplanar correspondences.

    Parameters
    ----------
    xy : (N, 2) ndarray
        Image positions, in the units the matrix is to map into (detector mm, or pixel indices).
    pts : (N, 3) ndarray
        World positions (mm).

    Returns
    -------
    (3, 4) ndarray
        The matrix, up to scale and sign. Raises :class:`DLTFailure` for fewer than 6 points or a
        degenerate configuration.
    """
    x, X = np.asarray(xy, float), np.asarray(pts, float)
    n = len(x)
    if n < 6:
        raise DLTFailure(f"{n} points; the DLT needs 6")
    cx, cX = x.mean(0), X.mean(0)
    sx = np.sqrt(2) / max(np.mean(np.linalg.norm(x - cx, axis=1)), 1e-12)
    sX = np.sqrt(3) / max(np.mean(np.linalg.norm(X - cX, axis=1)), 1e-12)
    xn, Xh = (x - cx) * sx, np.concatenate([(X - cX) * sX, np.ones((n, 1))], 1)
    a = np.zeros((2 * n, 12))
    a[0::2, 0:4] = Xh
    a[0::2, 8:12] = -xn[:, :1] * Xh
    a[1::2, 4:8] = Xh
    a[1::2, 8:12] = -xn[:, 1:2] * Xh
    _, sv, vt = np.linalg.svd(a)
    if sv[-2] < 1e-9 * sv[0]:
        raise DLTFailure("degenerate configuration (coplanar or collinear BBs)")
    t2 = np.array([[sx, 0, -sx * cx[0]], [0, sx, -sx * cx[1]], [0, 0, 1]])
    t3 = np.eye(4)
    t3[:3, :3] *= sX
    t3[:3, 3] = -sX * cX
    return np.linalg.inv(t2) @ vt[-1].reshape(3, 4) @ t3


def robust_dlt(X, x, min_points: int, tol: float = 0.75):
    """The DLT with outlier removal: refit on the points within ``max(tol, 4 median)`` px of the
    last fit's projection until the inliers settle (at most 5 fits).

    Parameters
    ----------
    X : (K, 3) ndarray
        World positions, mm.
    x : (K, 2) ndarray
        Their image positions (pixel indices).
    min_points : int
        The fewest inliers a fit may keep (and that must be off one plane).
    tol : float
        The smallest residual, px, that makes a point an outlier (default 0.75).

    Returns
    -------
    P : (3, 4) ndarray or None
        The matrix (None when too few inliers, a plane, or a failed DLT).
    keep : (K,) ndarray of bool or None
        The inliers (None with ``P``).
    """
    keep = np.ones(len(x), bool)
    P = None
    for _ in range(5):
        if keep.sum() < min_points or not off_one_plane(X[keep]):
            return None, None
        try:
            P = dlt_matrix(x[keep], X[keep])
        except DLTFailure:
            return None, None
        r = np.linalg.norm(project_points(P, X) - x, axis=1)
        lim = max(tol, 4.0 * float(np.median(r[keep])))
        new = r < lim
        if np.array_equal(new, keep):
            break
        keep = new
    if keep.sum() < min_points or not off_one_plane(X[keep]):
        return None, None
    return P, keep
