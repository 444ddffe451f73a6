"""Single-view refinement: Levenberg-Marquardt on the sigma-weighted reprojection error over the 9 RTK
parameters, and the covariance of its solution.

Parameters are RTK's (mm, radians) with ``x_scale='jac'`` (MINPACK's column scaling), which
equalises mm and radians. The robust loss is iteratively reweighted Huber (k = 4 sigma) on each
BB's 2-D residual, so MINPACK's LM (which takes no loss function) stays the optimiser; a BB that
is down-weighted flags the view. Standard errors and correlations come from ``(J^T W J)^-1`` at the
solution with the stated BB sigmas (not rescaled by the residual: ``chi2`` is reported instead).
"""

from __future__ import annotations

import numpy as np

#: The flag bit :func:`refine_view` sets when the robust loss down-weighted a BB (one of
#: :mod:`cbctcal.calib.common`'s per-view flags, ``FLAG_NAMES``; this module imports scipy and the
#: compiled projection only when a view is refined, so that the flag costs nothing to import).
FLAG_OUTLIERS = 32
HUBER_K = 4.0


def _view_problem(params0, uv, sig, pts, detector, weights):
    from .fastproj import detector_vector, view_residuals

    dv = detector_vector(detector)
    pts = np.ascontiguousarray(pts, float)
    uv = np.ascontiguousarray(uv, float)
    wsig = np.ascontiguousarray(weights / sig, float)

    def fun(p):
        r, _, ok = view_residuals(np.asarray(p, float), pts, uv, wsig, dv, False)
        return r if ok else np.full(2 * len(pts), 1e6)

    def jac(p):
        _, j, ok = view_residuals(np.asarray(p, float), pts, uv, wsig, dv, True)
        return j if ok else np.zeros((2 * len(pts), 9))

    return fun, jac


def refine_view(params0: np.ndarray, uv: np.ndarray, sig: np.ndarray, pts: np.ndarray, detector,
                *, robust: bool = True, max_nfev: int = 200, statistics: bool = True):
    """LM from ``params0`` for one view's valid BBs. Returns (params, cov (9, 9), chi2, flags, ok).

    Parameters
    ----------
    params0 : ndarray, (9,)
        The start, RTK parameters (mm, rad).
    uv : ndarray, (K, 2)
        The view's measured BB centres, px.
    sig : ndarray, (K,)
        Their one-sigma per coordinate, px.
    pts : ndarray, (K, 3)
        The BBs' positions, mm.
    detector : Detector
        The panel (origin and pitch, mm).
    robust : bool
        Reweight by Huber (k = :data:`HUBER_K` sigma) until the weights settle (at most 4 fits);
        False: one plain least-squares fit.
    max_nfev : int
        Function evaluations per fit, at most.
    statistics : bool
        Compute the covariance and chi2 (False: returned as None and NaN, for a caller that needs
        only the fit).

    Returns
    -------
    params : ndarray, (9,)
        The fitted parameters, mm and rad.
    cov : ndarray, (9, 9)
        Their covariance ``(J^T W J)^-1`` with the stated sigmas (NaN when undetermined,
        :func:`covariance`).
    chi2 : float
        Sum of squared weighted, sigma-normalised residuals.
    flags : int
        :data:`FLAG_OUTLIERS` when a BB was down-weighted, else 0.
    ok : bool
        The optimiser converged to finite parameters.
    """
    from scipy.optimize import least_squares

    w = np.ones(len(pts))
    flags = 0
    p = np.asarray(params0, float)
    res = None
    for it in range(4):
        fun, jac = _view_problem(p, uv, sig, pts, detector, w)
        res = least_squares(fun, p, jac=jac, method="lm", x_scale="jac", max_nfev=max_nfev,
                            xtol=1e-12, ftol=1e-12, gtol=1e-12)
        p = res.x
        if not robust:
            break
        fun1, _ = _view_problem(p, uv, sig, pts, detector, np.ones(len(pts)))
        r = np.linalg.norm(fun1(p).reshape(-1, 2), axis=1)
        w_new = np.sqrt(np.where(r > HUBER_K, HUBER_K / np.maximum(r, 1e-300), 1.0))  # sqrt of Huber weight
        if np.allclose(w_new, w, atol=1e-3):
            break
        w = w_new
    if np.any(w < 1):
        flags |= FLAG_OUTLIERS
    ok = bool(res is not None and res.status > 0 and np.all(np.isfinite(p)))
    if not statistics:
        return p, None, float("nan"), flags, ok
    _, jac = _view_problem(p, uv, sig, pts, detector, w)
    j = jac(p)
    fun1, _ = _view_problem(p, uv, sig, pts, detector, w)
    chi2 = float(np.sum(fun1(p) ** 2))
    cov = covariance(j)
    return p, cov, chi2, flags, ok


def covariance(j: np.ndarray, max_cond: float = 1e13) -> np.ndarray:
    """``(J^T J)^-1``, or NaN when the data do not determine every parameter (the column-scaled
    normal matrix is singular or its condition number exceeds ``max_cond``).

    Parameters
    ----------
    j : ndarray, (2K, P)
        The (weighted) Jacobian of the residuals.
    max_cond : float
        The largest condition number of the column-scaled normal matrix that is inverted.

    Returns
    -------
    ndarray, (P, P)
        The covariance, in the parameters' units squared; all NaN when undetermined.
    """
    a = j.T @ j
    s = np.sqrt(np.diag(a))
    if not np.all(np.isfinite(a)) or np.any(s <= 0):
        return np.full(a.shape, np.nan)
    an = a / np.outer(s, s)
    try:
        if np.linalg.cond(an) > max_cond:
            return np.full(a.shape, np.nan)
        return np.linalg.inv(an) / np.outer(s, s)
    except np.linalg.LinAlgError:
        return np.full(a.shape, np.nan)
