"""Checked calibration inputs and the per-view result container."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..camera.refine import FLAG_OUTLIERS
from ..camera.rule import MIN_TOTAL_FLOOR, CalibrationError, ViewRule, view_rule
from ..geometry import Detector, Orbit, wrap_angle

#: Per-view flag bits (``CalibrationResult.flags``).
FLAG_TOO_FEW = 1        # too few BBs: not calibrated
FLAG_FILLED = 2         # parameters filled from neighbouring views in gantry angle
FLAG_FAILED = 4         # the fit failed (closed form or optimiser)
FLAG_RESIDUAL = 8       # residuals above the threshold: do not trust
FLAG_FALLBACK = 16      # the closed-form start (Cho's; the DLT without two rings) failed: another start
# FLAG_OUTLIERS = 32: some BBs were down-weighted by the robust loss (cbctcal.camera.refine sets it)
FLAG_DEVIATES = 64      # smooth: view deviates from the smooth orbit; its own estimate is kept
FLAG_MISSING_BBS = 128  # some BBs missing (larger uncertainty; see std errors)
FLAG_STEP = 256         # smooth: a step in the orbit was detected at this view
FLAG_NAMES = {
    FLAG_TOO_FEW: "too few BBs", FLAG_FILLED: "filled from neighbours", FLAG_FAILED: "fit failed",
    FLAG_RESIDUAL: "residual above threshold", FLAG_FALLBACK: "closed-form start failed (DLT or nominal start)",
    FLAG_OUTLIERS: "outliers down-weighted", FLAG_DEVIATES: "deviates from smooth orbit",
    FLAG_MISSING_BBS: "BBs missing", FLAG_STEP: "orbit step here",
}
#: Flags that mean "this view's geometry is not a good measurement".
BAD_FLAGS = FLAG_TOO_FEW | FLAG_FILLED | FLAG_FAILED | FLAG_RESIDUAL


def flag_words(bits: int) -> list[str]:
    """The names of the flags set in ``bits``.

    Parameters
    ----------
    bits : int
        A view's flag bit mask (``FLAG_*``).

    Returns
    -------
    list of str
        :data:`FLAG_NAMES` of the bits set, in bit order.
    """
    return [name for b, name in FLAG_NAMES.items() if bits & b]


@dataclass(frozen=True)
class Observations:
    """Checked per-view BB observations; never changed in place: a calibration stage that changes
    them (the phase-bias correction, the measured phantom) makes new ones with
    :func:`dataclasses.replace`.

    points : (M, 3) BB centres in the calibration frame (the phantom as placed by its pose), mm.
    uv : (N, M, 2) measured pixel indices, NaN where missing.
    sigma : (N, M) one-sigma per coordinate, px (NaN where missing).
    mask : (N, M) usable observation.
    labels : (M, 2) (ring, index); ring -1 = marker.
    usable : (N,) enough BBs to calibrate (``rule``, and the caller's ``view_ok``).
    rule : the :class:`cbctcal.camera.rule.ViewRule` that decided ``usable``.
    """

    points: np.ndarray
    uv: np.ndarray
    sigma: np.ndarray
    mask: np.ndarray
    labels: np.ndarray
    usable: np.ndarray
    detector: Detector
    nominal: Orbit
    rule: ViewRule | None = None

    @property
    def n_views(self) -> int:
        return self.uv.shape[0]


def fit_usable_views(obs: Observations, fit_view, failures: tuple, progress=None) -> tuple[np.ndarray, dict]:
    """One closed-form start per usable view (the DLT's and Cho's): ``fit_view(i)`` gives view i's
    9 parameters or raises one of ``failures``.

    Parameters
    ----------
    obs : Observations
        The checked observations (``usable`` decides which views are fitted).
    fit_view : callable
        ``fit_view(i)`` -> (9,) RTK parameters of view ``i``, mm and rad.
    failures : tuple of exception types
        The exceptions that mean "this view's fit failed" (recorded, not raised).
    progress : callable, optional
        ``progress(1)`` after each view, usable or not.

    Returns
    -------
    params : (N, 9) ndarray
        NaN rows where the view is not usable or its fit failed.
    why : dict
        ``{view: reason}`` of the failed fits.
    """
    out = np.full((obs.n_views, 9), np.nan)
    why = {}
    for i in range(obs.n_views):
        if obs.usable[i]:
            try:
                out[i] = fit_view(i)
            except failures as e:
                why[i] = str(e)
        if progress:
            progress(1)
    return out, why


def check_observations(uv, sigma, labels, points, nominal: Orbit, view_ok=None, *,
                       min_per_ring: int | None = None, min_total: int | None = None,
                       default_sigma: float = 0.1) -> Observations:
    """Validate arrays and decide which views can be calibrated (:func:`cbctcal.camera.rule.view_rule`, its defaults
    from the phantom's layout unless ``min_per_ring`` / ``min_total`` are given); raises
    :class:`CalibrationError`.

    Parameters
    ----------
    uv : array_like, (N, M, 2)
        Measured BB centres, px (pixel indices), NaN where not found.
    sigma : array_like (N, M), or None
        Their one-sigma per coordinate, px; None: ``default_sigma`` everywhere.
    labels : array_like, (M, 2)
        (ring, index) of each BB; ring -1 = marker.
    points : array_like, (M, 3)
        BB positions in the calibration frame, mm.
    nominal : Orbit
        The nominal geometry, one view per row of ``uv``.
    view_ok : array_like (N,) of bool, optional
        Views detect marked usable; the others are not calibrated.
    min_per_ring, min_total : int, optional
        Override :func:`cbctcal.camera.rule.view_rule`'s defaults.
    default_sigma : float
        The sigma (px) used when ``sigma`` is None.

    Returns
    -------
    Observations
        The checked arrays (missing entries NaN in ``uv`` and ``sigma``), the mask, the usable
        views and the rule.

    Raises
    ------
    CalibrationError
        Malformed or non-finite BB positions, a phantom of too few BBs for the rule, coplanar or
        with two BBs at one place, shapes that disagree with each other or with the orbit, a found
        BB without a positive finite sigma, absurd pixel values, or no view that can be calibrated
        (with the best view's reason).
    """
    uv = np.array(uv, dtype=float)
    pts = np.asarray(points, float)
    labels = np.asarray(labels)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise CalibrationError("phantom BB positions must be finite, shape (M, 3)")
    m = pts.shape[0]
    if m < MIN_TOTAL_FLOOR:
        raise CalibrationError(f"the phantom has {m} BBs; a view's 9 parameters need at least {MIN_TOTAL_FLOOR} "
                               f"off one plane (the DLT start)")
    sv = np.linalg.svd(pts - pts.mean(0), compute_uv=False)
    if not sv[0] > 0 or sv[2] < 1e-3 * sv[0]:
        raise CalibrationError(f"the phantom's {m} BBs are coplanar or collinear: they cannot determine a view's "
                               "9 parameters (BBs off one plane are needed)")
    dup = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(m) * 1e9
    if dup.min() < 1e-6 * sv[0]:
        i, j = np.unravel_index(np.argmin(dup), dup.shape)
        raise CalibrationError(f"phantom BBs {min(i, j)} and {max(i, j)} are at the same position")
    if uv.ndim != 3 or uv.shape[2] != 2 or uv.shape[1] != m:
        raise CalibrationError(f"BB positions must have shape (views, {m}, 2), got {uv.shape}")
    n = uv.shape[0]
    if n != len(nominal):
        raise CalibrationError(f"{n} views of BBs but the nominal orbit has {len(nominal)} views")
    if labels.shape != (m, 2):
        raise CalibrationError(f"BB labels must have shape ({m}, 2), got {labels.shape}")
    rule = view_rule(labels, pts, min_total=min_total, min_per_ring=min_per_ring)
    if m < rule.min_total:
        raise CalibrationError(f"the phantom has {m} BBs but a view needs {rule.describe()}")
    if sigma is None:
        sigma = np.full((n, m), default_sigma)
    sigma = np.array(sigma, dtype=float)
    if sigma.shape != (n, m):
        raise CalibrationError(f"BB sigma must have shape ({n}, {m}), got {sigma.shape}")
    mask = np.all(np.isfinite(uv), -1)
    bad_sigma = mask & ~(np.isfinite(sigma) & (sigma > 0))
    if np.any(bad_sigma):
        v, b = np.argwhere(bad_sigma)[0]
        raise CalibrationError(f"view {v}, BB {b}: a position without a positive finite uncertainty (sigma)")
    if np.any(np.abs(uv[mask]) > 1e7):
        raise CalibrationError("BB positions are absurdly large (not pixel indices?)")
    uv[~mask] = np.nan
    sigma = np.where(mask, sigma, np.nan)
    enough = rule.usable(mask, labels)
    usable = enough.copy()
    if view_ok is not None:
        usable &= np.asarray(view_ok, bool)
    if not np.any(usable):
        if np.any(enough):
            raise CalibrationError(f"no view can be calibrated: the {int(enough.sum())} views with enough BBs are "
                                   "all marked unusable by detect (view_ok)")
        best = int(np.argmax(mask.sum(1)))
        raise CalibrationError(f"no view has enough BBs to calibrate (need {rule.describe()}); "
                               f"best view {best}: {rule.why_not(mask[best], labels)}")
    return Observations(pts, uv, sigma, mask, labels, usable, nominal.detector, nominal, rule)


def unwrap_gantry(params: np.ndarray, nominal_params: np.ndarray) -> np.ndarray:
    """Put each angle within pi of the nominal one (angles come back wrapped from decompositions).

    Parameters
    ----------
    params : ndarray, (N, 9)
        RTK parameters, mm and rad.
    nominal_params : ndarray, (N, 9)
        The nominal ones.

    Returns
    -------
    ndarray, (N, 9)
        A copy with gantry, out-of-plane and in-plane angles (columns 2, 5, 6) within pi of the
        nominal ones.
    """
    p = np.array(params, float)
    for k in (2, 5, 6):
        p[:, k] = nominal_params[:, k] + wrap_angle(p[:, k] - nominal_params[:, k])
    return p


def physical_solution(p: np.ndarray, cov: np.ndarray, pts: np.ndarray) -> bool:
    """A usable solution of one view: positive SID and SDD, every BB in front of the source and of the
    panel, and a finite, non-singular covariance (the data determine all 9 parameters).

    Parameters
    ----------
    p : numpy.ndarray
        (9,) the view's RTK parameters, mm and rad.
    cov : numpy.ndarray
        (9, 9) their covariance.
    pts : numpy.ndarray
        (M, 3) the BBs the view saw, mm.

    Returns
    -------
    bool
        Whether the solution is usable.
    """
    if not (np.all(np.isfinite(p)) and p[0] > 0 and p[1] > 0):
        return False
    from ..geometry import rotation_matrices

    z = pts @ rotation_matrices(p)[0][2]
    if np.any(z >= p[0]) or np.any(z <= p[0] - p[1]):
        return False
    d = np.diag(cov)
    return bool(np.all(np.isfinite(cov)) and np.all(d > 0))


def fill_from_neighbours(params: np.ndarray, good: np.ndarray, nominal_params: np.ndarray) -> np.ndarray:
    """Replace rows not ``good`` by interpolating the deviation from nominal in gantry angle (periodic).

    Parameters
    ----------
    params : ndarray, (N, 9)
        RTK parameters, mm and rad.
    good : ndarray, (N,) bool
        The rows kept; at least one.
    nominal_params : ndarray, (N, 9)
        The nominal parameters (column 2, the gantry angle, is the interpolation's abscissa).

    Returns
    -------
    ndarray, (N, 9)
        A copy with the other rows filled; the interpolation is periodic when the orbit spans
        more than 1.5 pi.
    """
    p = np.array(params, float)
    if np.all(good):
        return p
    g = nominal_params[:, 2]
    dev = unwrap_gantry(p, nominal_params) - nominal_params
    gg = g[good]
    order = np.argsort(gg)
    span = g.max() - g.min()
    period = 2 * np.pi if span > 1.5 * np.pi else None
    for k in range(9):
        if period is not None:
            p[~good, k] = nominal_params[~good, k] + np.interp(g[~good], gg[order], dev[good, k][order], period=period)
        else:
            p[~good, k] = nominal_params[~good, k] + np.interp(g[~good], gg[order], dev[good, k][order])
    return p


@dataclass
class ViewFits:
    """Per-view calibration results (all views; see ``flags``).

    params : (N, 9) RTK parameters, mm and radians.
    std : (N, 9) standard errors, same units (NaN where not computed).
    corr : (N, 9, 9) correlation matrices (NaN where not computed).
    rms_px, max_px : (N,) reprojection residual of the BBs used, px.
    chi2 : (N,) sum of squared sigma-normalised residuals; ``dof`` (N,) its degrees of freedom.
    n_bbs : (N,) BBs used.
    flags : (N,) bit mask of ``FLAG_*``.
    shared : (N, 9, R) or None: the errors the views share (``smooth``: the series' coefficients),
    as a factor, same units: views v and w covary by ``shared[v] @ shared[w].T``; None: the views'
    errors are independent (per-view fits).
    """

    params: np.ndarray
    std: np.ndarray
    corr: np.ndarray
    rms_px: np.ndarray
    max_px: np.ndarray
    chi2: np.ndarray
    dof: np.ndarray
    n_bbs: np.ndarray
    flags: np.ndarray
    info: dict = field(default_factory=dict)
    shared: np.ndarray | None = None

    @classmethod
    def empty(cls, n: int) -> "ViewFits":
        """Results for ``n`` views before any fit.

        Parameters
        ----------
        n : int
            The number of views.

        Returns
        -------
        ViewFits
            NaN parameters, errors and residuals; zero BBs, degrees of freedom and flags.
        """
        nan = np.full(n, np.nan)
        return cls(np.full((n, 9), np.nan), np.full((n, 9), np.nan), np.full((n, 9, 9), np.nan), nan.copy(),
                   nan.copy(), nan.copy(), np.zeros(n, int), np.zeros(n, int), np.zeros(n, int))

    def set_covariance(self, cov: np.ndarray, take: np.ndarray) -> None:
        """``std`` and ``corr`` of the views where ``take`` (N,) from the covariances ``cov`` (N, 9, 9).

        Parameters
        ----------
        cov : ndarray, (N, 9, 9)
            Covariances, (mm, rad) squared.
        take : ndarray, (N,) bool
            The views updated; the others keep their values.
        """
        sd = np.sqrt(np.abs(np.diagonal(cov, axis1=1, axis2=2)))
        self.std = np.where(take[:, None], sd, self.std)
        with np.errstate(invalid="ignore", divide="ignore"):
            self.corr = np.where(take[:, None, None], cov / (sd[:, :, None] * sd[:, None, :]), self.corr)


def scaled_pinv(a: np.ndarray, rcond: float) -> np.ndarray:
    """Pseudo-inverse of a symmetric matrix whose diagonal spans many decades (a normal matrix in
    mixed units, a covariance with near-gauge directions): inverted at unit diagonal, ``rcond``
    relative to that scaled matrix's largest eigenvalue, then scaled back.

    Parameters
    ----------
    a : ndarray, (P, P)
        A symmetric matrix.
    rcond : float
        Singular values below ``rcond`` times the largest of the scaled matrix are cut.

    Returns
    -------
    ndarray, (P, P)
        The pseudo-inverse, in the inverse units of ``a``.
    """
    sc = np.sqrt(np.abs(np.diag(a)))
    sc[sc == 0] = 1.0
    return np.linalg.pinv(a / np.outer(sc, sc), rcond=rcond, hermitian=True) / np.outer(sc, sc)


def residual_stats(params: np.ndarray, obs: Observations, views=None):
    """Reprojection residual RMS and max (px) and chi2 per view at ``params`` (all views or ``views``).

    Parameters
    ----------
    params : ndarray, (N, 9)
        RTK parameters of every view, mm and rad.
    obs : Observations
        The observations.
    views : array_like of int, optional
        The views to evaluate; default all.

    Returns
    -------
    rms, max : ndarray
        Per view, the RMS and the largest 2-D residual of the usable BBs, px.
    chi2 : ndarray
        Per view, the sum of squared sigma-normalised residuals.
    n_bbs : ndarray of int
        Per view, the usable BBs counted.
    """
    from ..camera.jacobian import project_with_jacobian

    idx = np.arange(obs.n_views) if views is None else np.asarray(views)
    uv = project_with_jacobian(params[idx], obs.detector, obs.points, jacobian=False)
    d = uv - obs.uv[idx]
    m = obs.mask[idx]
    r2 = np.where(m, np.sum(d ** 2, -1), 0.0)
    nb = m.sum(1)
    rms = np.sqrt(r2.sum(1) / np.maximum(nb, 1))
    mx = np.sqrt(r2.max(1))
    chi2 = np.sum(np.where(m, r2 / np.where(m, obs.sigma[idx], 1.0) ** 2, 0.0), 1)
    return rms, mx, chi2, nb
