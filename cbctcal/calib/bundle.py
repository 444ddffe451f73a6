"""Phantom self-calibration: joint bundle adjustment of every view's 9 parameters and the BB positions.

Unknowns: ``N x 9`` RTK parameters (mm, rad) and ``M x 3`` BB centres (mm, calibration frame).
Residuals: each observed BB's sigma-normalised reprojection error (u, v). The problem has an exact
7-DOF gauge freedom: a rigid motion of the whole scene (6) and a scale about the origin (1) -
scaling every BB and every camera centre by ``s`` with the rotations, SDD and piercing point
unchanged leaves every image identical, because the pinhole image ``K R (X - C)`` is invariant
under ``X, C -> s X, s C``. The gauge is fixed explicitly by 7 constraint rows (weighted residuals,
exactly satisfied at the optimum because the data have no gradient along the gauge):

* centroid: the mean of the measured BBs equals the mean of the nominal BBs (3 rows);
* orientation: the best-fit (Procrustes) rotation from the nominal to the measured BBs is the
  identity, i.e. ``sum_b (X0_b - c0) x X_b = 0`` (3 rows, linear once the centroid is fixed);
* scale: by default the least-squares (Umeyama) scale of the measured BBs to the nominal ones is
  1, ``sum_b (X0_b - c0) . X_b = sum_b |X0_b - c0|^2`` (1 row, linear; with the orientation rows,
  the best similarity from the drawing to the measured BBs is the identity) - the maximum-likelihood
  scale when the BBs scatter about the drawing independently and isotropically (the fabrication
  tolerance of :class:`ShapePrior`), using every BB; or ``|X_I - X_J| = D`` for a pair of BBs
  measured by the user (1 row).

The Jacobian is sparse (each observation touches its view's 9 parameters and its BB's 3
coordinates); the optimiser is ``scipy.optimize.least_squares`` (trust region reflective, LSMR
inner solver, Huber loss) in block-whitened coordinates (see ``_Problem.set_whitening``), started
from the per-view solutions and the nominal BBs. Standard errors come from the normal matrix by the Schur complement on
the BB block (block-diagonal 9x9 camera blocks), with the gauge rows at a large weight (their
artificial uncertainty along the gauge is then ~1e-12 mm^2).

Outliers: after the robust fit, observations whose 2-D normalised residual exceeds ``outlier_k``
times the robust residual scale are excluded and the fit is repeated; excluded observations are
reported per BB (a BB knocked loose part-way through the scan: a run of views) and per view (a
wrong label), never absorbed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

from ..rotations import similarity_fit
from ..threads import single_threaded_blas
from .common import Observations, scaled_pinv
from ..camera.rule import CalibrationError
from ..camera.fastproj import detector_vector, point_residual, view_matrices

#: Weight of the gauge rows during the optimisation (per mm) and for the covariance.
GAUGE_WEIGHT = 1e3
GAUGE_WEIGHT_COV = 1e7

#: Views a BB must be seen in to be measured; one seen in fewer is held at its drawing.
MIN_VIEWS_PER_BB = 3
#: Standard deviation (mm) of the stiff prior that holds an unmeasurable BB at its drawing.
_HELD_MM = 1e-6
#: Systematic floor of a measured BB position in the drawing test (mm, per coordinate, on every
#: non-gauge mode): detection's deterministic centre error does not average over the views as noise
#: does. Measured on an RTK-rendered scan of a perfect phantom (360 views, docs/CALIBRATE.md): the
#: marker's mean centre error of -0.0013 px in v moves its axial position by 0.0006 mm, 5 standard
#: deviations of that mode's noise-only 0.0001 mm.
SYSTEMATIC_FLOOR_MM = 0.001


@numba.njit(cache=True, nogil=True)
def _bundle_eval(params, pts, vi, bi, uv, wsig, det, jac):
    """Residuals (2K,) and, if ``jac``, Jacobian values (2K, 12): 9 camera then 3 BB columns."""
    k_obs = vi.shape[0]
    n = params.shape[0]
    res = np.empty(2 * k_obs)
    jv = np.zeros((2 * k_obs, 12)) if jac else np.zeros((1, 12))
    rs = np.empty((n, 3, 3))
    dgs = np.empty((n, 3, 3))
    douts = np.empty((n, 3, 3))
    for v in range(n):
        rs[v], dgs[v], douts[v] = view_matrices(params[v])
    ok = True
    for k in range(k_obs):
        v = vi[k]
        b = bi[k]
        if not point_residual(params[v], rs[v], dgs[v], douts[v], pts[b, 0], pts[b, 1], pts[b, 2], uv[k], wsig[k],
                              det, res, jv, k, jac, True):
            ok = False
    return res, jv, ok


@dataclass
class Gauge:
    """The explicit gauge: nominal BB positions (centroid, orientation) and the scale.

    ``pair`` is ``None`` for the similarity scale of all BBs to ``ref`` (``distance``: the nominal
    BBs' RMS distance from their centroid, which the measured BBs' projection on the nominal
    shape must equal), else ``(i, j)`` with ``distance`` their known separation; mm.
    """

    ref: np.ndarray
    distance: float
    pair: tuple[int, int] | None = None

    @classmethod
    def default(cls, ref: np.ndarray, labels: np.ndarray, known_distance=None) -> "Gauge":
        """The gauge of a phantom: its nominal BBs, and the scale from ``known_distance`` or else
        the least-squares similarity of all BBs to the nominal ones.

        Parameters
        ----------
        ref : (M, 3) ndarray
            The nominal BB positions, mm.
        labels : (M, 2) ndarray
            (ring, index) per BB.
        known_distance : tuple (int, int, float), optional
            ``(i, j, d)``: BBs ``i`` and ``j`` are ``d`` mm apart (``--known-distance I J MM``).

        Returns
        -------
        Gauge
            The gauge.

        Raises
        ------
        CalibrationError
            A known distance whose BBs are not two different BBs of the phantom or whose distance
            is not positive; without one, nominal BBs that all coincide.
        """
        ref = np.asarray(ref, float)
        m = len(ref)
        if known_distance is not None:
            i, j, d = known_distance
            i, j = int(i), int(j)
            if not (0 <= i < m and 0 <= j < m) or i == j:
                raise CalibrationError(f"--known-distance: BB indices must be two different BBs in 0..{m - 1}")
            if not (np.isfinite(d) and d > 0):
                raise CalibrationError(f"--known-distance: the distance must be positive, got {d}")
            return cls(ref, float(d), (i, j))
        g = cls(ref, 0.0, None)
        g.distance = g._spread()
        if not g.distance > 0:
            raise CalibrationError("the phantom's BBs all coincide: nothing to take the scale from")
        return g

    def describe(self) -> str:
        """What fixes the gauge, in one line.

        Returns
        -------
        str
            The centroid and orientation, and the scale (the similarity of all BBs, or the BB pair), mm.
        """
        if self.pair is None:
            return (f"centroid, orientation and scale of the nominal BBs (least-squares similarity; RMS radius "
                    f"{self.distance:.4f} mm)")
        return (f"centroid and orientation of the nominal BBs; scale: |BB {self.pair[0]} - BB {self.pair[1]}| = "
                f"{self.distance:.4f} mm")

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """The 7 constraint values (mm, mm^2 / mm-scaled) at BB positions ``x`` (M, 3).

        Parameters
        ----------
        x : (M, 3) ndarray
            BB positions, mm.

        Returns
        -------
        (7,) ndarray
            Centroid (3), orientation (3) and distance (1) rows; 0 where the gauge holds.
        """
        m = len(self.ref)
        c0 = self.ref.mean(0)
        cen = x.mean(0) - c0
        rot = np.sum(np.cross(self.ref - c0, x), 0) / (m * self._spread())
        return np.concatenate([cen, rot, [self._distance(x) - self.distance]])

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """(7, 3M) derivatives of :meth:`residuals`.

        Parameters
        ----------
        x : (M, 3) ndarray
            BB positions, mm.

        Returns
        -------
        (7, 3M) ndarray
            d rows / d X, the BB coordinates in order (x, y, z per BB).
        """
        m = len(self.ref)
        g = np.zeros((7, m, 3))
        for a in range(3):
            g[a, :, a] = 1.0 / m
        d = (self.ref - self.ref.mean(0)) / (m * self._spread())
        # d/dX_b of sum_b d_b x X_b: row a of [d_b]_x
        for b in range(m):
            dx = np.array([[0, -d[b, 2], d[b, 1]], [d[b, 2], 0, -d[b, 0]], [-d[b, 1], d[b, 0], 0]])
            g[3:6, b, :] = dx
        if self.pair is None:
            g[6] = d  # (X0_b - c0) / (M spread): linear
        else:
            i, j = self.pair
            e = x[i] - x[j]
            e /= np.linalg.norm(e)
            g[6, i, :] += e
            g[6, j, :] -= e
        return g.reshape(7, 3 * m)

    def _spread(self) -> float:
        return float(np.sqrt(np.mean(np.sum((self.ref - self.ref.mean(0)) ** 2, 1))))

    def _distance(self, x: np.ndarray) -> float:
        if self.pair is None:  # spread x the Umeyama scale at the identity rotation
            c0 = self.ref - self.ref.mean(0)
            return float(np.sum(c0 * (x - x.mean(0))) / (len(x) * self._spread()))
        i, j = self.pair
        return float(np.linalg.norm(x[i] - x[j]))


@dataclass
class BundleResult:
    """Output of :func:`bundle_adjust`.

    params : (N, 9) per-view parameters (views not calibrated keep ``params0``).
    points : (M, 3) measured BB positions, calibration frame, mm; points_cov : (M, 3, 3) mm^2.
    points_cov_full : (3M, 3M) the joint covariance of all BB coordinates (x, y, z of BB 0, then BB
        1, ...), mm^2: the BBs' errors are strongly correlated (see :func:`joint_bound`), which a
        later combination of several scans' measurements (``phantom measure A B ...``) needs.
    view_cov : (N, 9, 9) per-view covariance (marginal over the BB positions).
    excluded : (N, M) observations excluded as not fitting; residual_px : (N, M) 2-D residual.
    report : outliers per BB and per view (JSON-serialisable); info : optimiser figures.
    """

    params: np.ndarray
    points: np.ndarray
    points_cov: np.ndarray
    points_cov_full: np.ndarray
    view_cov: np.ndarray
    excluded: np.ndarray
    residual_px: np.ndarray
    chi2: np.ndarray
    n_used: np.ndarray
    gauge: Gauge
    report: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    @property
    def points_std(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diagonal(self.points_cov, axis1=1, axis2=2), 0))


class _Problem:
    """Residual and sparse Jacobian of the joint problem over the views ``views`` and observations ``use``."""

    def __init__(self, obs: Observations, views: np.ndarray, use: np.ndarray, gauge: Gauge, gauge_weight: float,
                 prior: "ShapePrior | None" = None):
        self.obs, self.gauge, self.gw = obs, gauge, gauge_weight
        self.views = views
        self.nv, self.m = len(views), obs.points.shape[0]
        # prior rows (ShapePrior): 3M of them, each may touch every BB coordinate
        self.prior = prior if prior is not None and prior.active else None
        sel = use[views]
        vloc, b = np.nonzero(sel)
        self.vi, self.bi = vloc.astype(np.int64), b.astype(np.int64)
        self.rows_v, self.rows_b = np.repeat(self.vi, 2), np.repeat(self.bi, 2)  # view / BB of each residual row
        gv = views[vloc]
        self.uv = np.ascontiguousarray(obs.uv[gv, b], float)
        self.wsig = np.ascontiguousarray(1.0 / obs.sigma[gv, b], float)
        self.det = detector_vector(obs.detector)
        k = len(self.vi)
        self.k = k
        ncam = 9 * self.nv
        self.n = ncam + 3 * self.m
        cols = np.concatenate([9 * self.vi[:, None] + np.arange(9), ncam + 3 * self.bi[:, None] + np.arange(3)], 1)
        data_cols = np.repeat(cols, 2, axis=0)  # (2K, 12)
        gauge_cols = np.tile(np.arange(ncam, self.n), (7, 1))
        npr = 0 if self.prior is None else 3 * self.m  # a prior row may touch every BB coordinate
        prior_cols = np.tile(np.arange(ncam, self.n), (npr, 1))
        self.indices = np.concatenate([data_cols.ravel(), gauge_cols.ravel(), prior_cols.ravel()]).astype(np.int32)
        nnz_rows = np.concatenate([np.full(2 * k, 12), np.full(7, 3 * self.m), np.full(npr, 3 * self.m)])
        self.indptr = np.concatenate([[0], np.cumsum(nnz_rows)]).astype(np.int32)
        self.shape = (2 * k + 7 + npr, self.n)

    def split(self, x):
        return x[: 9 * self.nv].reshape(self.nv, 9), x[9 * self.nv:].reshape(self.m, 3)

    def fun(self, x):
        p, pts = self.split(x)
        r, _, ok = _bundle_eval(p, pts, self.vi, self.bi, self.uv, self.wsig, self.det, False)
        if not ok:
            r = np.full_like(r, 1e6)
        return np.concatenate([r, self.gw * self.gauge.residuals(pts), self.prior_residuals(pts)])

    def prior_residuals(self, pts):
        """The prior rows' values (none without a prior)."""
        return np.zeros(0) if self.prior is None else self.prior.residuals(pts)

    # -- block-Jacobi whitening: x = x_ref + T z -------------------------------------------------
    # Within one view the 9 parameters are nearly degenerate (correlations 0.997-0.998 between SID
    # and the along-beam positions, tilts and offsets), which makes the joint normal matrix very
    # ill-conditioned and LSMR slow (~60 s for 360 views). In coordinates whitened by each view's
    # and each BB's own 9x9 / 3x3 information block (T_v = R_v^-1 with U_v = R_v^T R_v), only the
    # coupling between blocks is left for LSMR. Same sparsity; the solution is unchanged.
    def set_whitening(self, x):
        _, _, u, v = self.information_blocks(x)
        if self.prior is not None:  # a BB without data is held by its prior
            ata = self.prior.information(self.split(x)[1])
            v = v + _bb_blocks(ata)
        self.tc = np.stack([_inv_chol(a) for a in u])  # (nv, 9, 9)
        self.tp = np.stack([_inv_chol(a) for a in v])  # (m, 3, 3)
        self.x_ref = np.array(x, float)

    def x_of(self, z):
        zc, zp = z[: 9 * self.nv].reshape(self.nv, 9), z[9 * self.nv:].reshape(self.m, 3)
        dx = np.concatenate([np.einsum("vij,vj->vi", self.tc, zc).ravel(), np.einsum("bij,bj->bi", self.tp, zp).ravel()])
        return self.x_ref + dx

    def fun_z(self, z):
        return self.fun(self.x_of(z))

    def jac_z(self, z, *_):
        x = self.x_of(z)
        p, pts = self.split(x)
        _, jv, _ = _bundle_eval(p, pts, self.vi, self.bi, self.uv, self.wsig, self.det, True)
        jc = np.einsum("ki,kij->kj", jv[:, :9], self.tc[self.rows_v])
        jp = np.einsum("ki,kij->kj", jv[:, 9:], self.tp[self.rows_b])
        g = (self.gw * self.gauge.jacobian(pts)).reshape(7, self.m, 3)
        g = np.einsum("rbi,bij->rbj", g, self.tp).reshape(7, 3 * self.m)
        pr = np.zeros((0, 3 * self.m)) if self.prior is None else np.einsum(
            "rbi,bij->rbj", self.prior.jacobian(pts).reshape(-1, self.m, 3), self.tp).reshape(-1, 3 * self.m)
        data = np.concatenate([np.concatenate([jc, jp], 1).ravel(), g.ravel(), pr.ravel()])
        return sp.csr_matrix((data, self.indices, self.indptr), shape=self.shape)

    def blocks(self, x):
        """Per-observation Jacobian values (2K, 12) at x (no robust weights)."""
        p, pts = self.split(x)
        return _bundle_eval(p, pts, self.vi, self.bi, self.uv, self.wsig, self.det, True)[1]

    def information_blocks(self, x):
        """Jacobian values at x by the camera (2K, 9) and BB (2K, 3) columns, and the diagonal blocks
        of the normal matrix: per view (nv, 9, 9) and per BB (m, 3, 3) (gauge rows not included)."""
        jv = self.blocks(x)
        jc, jp = jv[:, :9], jv[:, 9:]
        u = np.zeros((self.nv, 9, 9))
        np.add.at(u, self.rows_v, jc[:, :, None] * jc[:, None, :])
        v = np.zeros((self.m, 3, 3))
        np.add.at(v, self.rows_b, jp[:, :, None] * jp[:, None, :])
        return jc, jp, u, v


def _inv_chol(a: np.ndarray) -> np.ndarray:
    """``R^-1`` with ``a = R^T R`` (a small ridge keeps it defined for a nearly singular block)."""
    k = a.shape[0]
    ridge = 1e-12 * max(np.trace(a) / k, 1e-300)
    try:
        low = np.linalg.cholesky(a + ridge * np.eye(k))
    except np.linalg.LinAlgError:
        return np.eye(k) / np.sqrt(max(np.trace(a) / k, 1e-300))
    return np.linalg.inv(low.T)


@dataclass
class JointCovariance:
    """Covariances of the joint problem at one point (from the Fisher information, see :func:`_covariance`).

    points : (3M, 3M) all BB coordinates, mm^2 (gauge fixed by the constraint rows).
    views : (nv, 9, 9) each view's parameters, marginal over the BB positions (BBs unknown).
    views_known : (nv, 9, 9) each view's parameters were the BB positions known exactly
        (the per-view Cramer-Rao bound of a perfect phantom file).
    """

    points: np.ndarray
    views: np.ndarray
    views_known: np.ndarray


def _bb_blocks(a: np.ndarray) -> np.ndarray:
    """The (M, 3, 3) diagonal blocks of a (3M, 3M) matrix over BB coordinates: each BB's own."""
    return np.stack([a[3 * b:3 * b + 3, 3 * b:3 * b + 3] for b in range(a.shape[0] // 3)])


def _covariance(prob: _Problem, x: np.ndarray, prior: "ShapePrior | None" = None) -> JointCovariance:
    """Schur complement on the BB block of the normal matrix (camera blocks are 9x9 block-diagonal);
    ``prior``: its information added to the BB block (none: the data alone)."""
    uinv, uw, s_inv = _schur(prob, x, prior)
    cov_v = uinv + np.einsum("vai,ij,vbj->vab", uw, s_inv, uw)
    return JointCovariance(s_inv, cov_v, uinv)


def _schur(prob: _Problem, x: np.ndarray, prior: "ShapePrior | None"):
    """The pieces of the joint covariance: per-view ``U_v^-1`` (nv, 9, 9), ``U_v^-1 W_v`` (nv, 9, 3M)
    and the BB block's covariance ``S^-1`` (3M, 3M); the covariance of views v and w is
    ``delta_vw U_v^-1 + (U_v^-1 W_v) S^-1 (U_w^-1 W_w)^T``."""
    jc, jp, u, vmat = prob.information_blocks(x)
    nv, m = prob.nv, prob.m
    # W_v: (nv, 9, 3M)
    w = np.zeros((nv, 9, m, 3))
    np.add.at(w, (prob.rows_v, slice(None), prob.rows_b), jc[:, :, None] * jp[:, None, :])
    w = w.reshape(nv, 9, 3 * m)
    big = np.zeros((3 * m, 3 * m))
    for b in range(m):
        big[3 * b:3 * b + 3, 3 * b:3 * b + 3] = vmat[b]
    _, pts = prob.split(x)
    g = GAUGE_WEIGHT_COV * prob.gauge.jacobian(pts)
    big += g.T @ g
    if prior is not None:
        big += prior.information(pts)
    try:
        uinv = np.linalg.inv(u)
    except np.linalg.LinAlgError:
        uinv = np.linalg.pinv(u)
    uw = uinv @ w  # (nv, 9, 3M)
    s = big - np.einsum("vai,vaj->ij", w, uw)
    s_inv = scaled_pinv(s, 1e-15)
    return uinv, uw, 0.5 * (s_inv + s_inv.T)


def joint_bound(obs: Observations, params: np.ndarray, points: np.ndarray, views, gauge: Gauge, *,
                tolerance_mm: float | None = None) -> JointCovariance:
    """The Cramer-Rao bound of phantom self-calibration at a given geometry, independent of any estimator.

    ``params`` (N, 9) and ``points`` (M, 3) are the geometry at which the Fisher information is
    evaluated (the truth, in a simulation), ``obs`` gives which BBs are observed in which view and
    their sigmas (its ``uv`` are not used), ``views`` (bool (N,)) the views in the problem. Returns
    the covariances with the BBs unknown (joint) and known (a perfect phantom file); the ratio of
    the two per-view bounds is the least price any unbiased estimator pays for not knowing the
    phantom. ``tolerance_mm``: with the fabrication-tolerance prior (:class:`ShapePrior` about
    ``gauge.ref``): the Bayesian bound of the regularised fit.

    Parameters
    ----------
    obs : Observations
        Which BBs are observed in which view (``mask``) and their sigmas, px.
    params : (N, 9) ndarray
        RTK parameters per view at which the information is taken, mm and rad.
    points : (M, 3) ndarray
        BB positions at which it is taken, mm.
    views : (N,) array_like of bool
        The views in the problem.
    gauge : Gauge
        The gauge (:meth:`Gauge.default`).
    tolerance_mm : float, optional
        The fabrication tolerance, mm, one sigma per coordinate (None: no prior).

    Returns
    -------
    JointCovariance
        ``points`` (3M, 3M) mm^2; ``views`` (joint) and ``views_known`` (BBs known), each
        (nv, 9, 9) in mm and rad, for the views in ``views``.
    """
    prob, _, x, prior = _bound_problem(obs, params, points, views, gauge, tolerance_mm)
    return _covariance(prob, x, prior)


def _bound_problem(obs: Observations, params: np.ndarray, points: np.ndarray, views, gauge: Gauge,
                   tolerance_mm: float | None):
    """The joint problem of :func:`joint_bound` and :func:`heldout_bound` (their arguments): the
    problem over every observation of ``views``, those views' parameters (nv, 9), the point ``x``
    and the prior (None without ``tolerance_mm``)."""
    views = np.flatnonzero(np.asarray(views, bool))
    use = obs.mask.copy()
    use[~np.isin(np.arange(obs.n_views), views)] = False
    prob = _Problem(obs, views, use, gauge, GAUGE_WEIGHT)
    p = np.asarray(params, float)[views]
    x = np.concatenate([p.ravel(), np.asarray(points, float).ravel()])
    prior = None if tolerance_mm is None else ShapePrior(gauge.ref, tolerance_mm, np.zeros(len(gauge.ref), bool))
    return prob, p, x, prior


def heldout_bound(obs: Observations, params: np.ndarray, points: np.ndarray, views, gauge: Gauge,
                  grid: np.ndarray, *, tolerance_mm: float | None = None) -> dict:
    """The Cramer-Rao bound of the held-out reprojection error as the benches score it.

    The score (:func:`cbctcal.calib.orbit.accuracy`) projects the points ``grid`` with the
    calibrated and the true orbit after the rigid motion (6 DOF) that best aligns the two; its
    expected square is ``tr(P C P) / (views x points)``, ``C`` the covariance of all the views'
    projections of ``grid`` (correlated between views through the BBs, :func:`joint_bound`) and
    ``P`` the projector off the alignment's 6 directions. Without the alignment it is the RMS over
    views of each view's own propagated standard deviation.

    Parameters
    ----------
    obs, params, points, views, gauge, tolerance_mm
        As :func:`joint_bound`.
    grid : (K, 3) ndarray
        The held-out points, mm (:func:`cbctcal.calib.orbit.fov_grid`).

    Returns
    -------
    dict
        ``joint`` and ``known`` (BBs unknown / known: a perfect phantom file), px RMS after the
        alignment, and ``joint_unaligned`` / ``known_unaligned`` without it.
    """
    from ..camera.jacobian import project_with_jacobian
    from ..rotations import rotation_from_vector

    prob, p, x, prior = _bound_problem(obs, params, points, views, gauge, tolerance_mm)
    uinv, uw, s_inv = _schur(prob, x, prior)
    grid = np.asarray(grid, float)
    base, jac = project_with_jacobian(p, obs.detector, grid)
    nv, k = base.shape[:2]
    jac = jac.reshape(nv, 2 * k, 9)
    ja = np.zeros((nv, 2 * k, 6))  # d(projections)/d(rigid motion of the grid), by differences
    for i in range(6):
        e = np.zeros(6)
        e[i] = 1e-6
        moved = (grid - e[3:]) @ rotation_from_vector(e[:3])
        ja[:, :, i] = ((project_with_jacobian(p, obs.detector, moved, jacobian=False) - base) / 1e-6).reshape(nv, 2 * k)
    jb = np.einsum("vri,vij->vrj", jac, uw)  # (nv, 2K, 3M)
    known = np.einsum("vri,vij,vrj->", jac, uinv, jac)
    joint = known + np.einsum("vri,ij,vrj->", jb, s_inv, jb)
    jaj = np.einsum("vri,vrj->vij", ja, jac)
    a_known = np.einsum("vai,vij,vbj->ab", jaj, uinv, jaj)
    jab = np.einsum("vri,vrj->ij", ja, jb)
    a_joint = a_known + jab @ s_inv @ jab.T
    ata_inv = np.linalg.inv(np.einsum("vri,vrj->ij", ja, ja))
    n = nv * k
    return {"joint": float(np.sqrt((joint - np.trace(ata_inv @ a_joint)) / n)),
            "known": float(np.sqrt((known - np.trace(ata_inv @ a_known)) / n)),
            "joint_unaligned": float(np.sqrt(joint / n)), "known_unaligned": float(np.sqrt(known / n))}


def bundle_adjust(obs: Observations, params0: np.ndarray, views, *, gauge: Gauge | None = None,
                  known_distance=None, robust: bool = True, outlier_k: float = 5.0, max_rounds: int = 3,
                  huber: float = 3.0, polish: bool = True, tolerance_mm: float | None = None,
                  min_views_per_bb: int = MIN_VIEWS_PER_BB) -> BundleResult:
    """Joint adjustment of the views ``views`` and the BB positions (see the module docstring).

    Runs with numpy's BLAS on one thread (LSMR makes ~4e4 BLAS-1 calls).

    Parameters
    ----------
    obs : Observations
        The BB observations; ``obs.points`` are the BBs the fit starts from (the drawing, or an
        earlier round's BBs).
    params0 : (N, 9) ndarray
        Per-view RTK parameters to start from (mm, rad).
    views : (N,) bool array_like
        The views to adjust (at least 3); the others keep ``params0``.
    gauge : Gauge, optional
        The gauge (its ``ref`` is the drawing); default :meth:`Gauge.default` of ``obs.points``.
    known_distance : (int, int, float), optional
        ``(i, j, mm)``: the scale from the distance of BBs i and j instead of the similarity to the drawing.
    robust : bool
        Huber loss and the exclusion of observations that do not fit.
    outlier_k : float
        Exclusion threshold, in robust residual scales.
    max_rounds : int
        Fit / exclusion rounds at most.
    huber : float
        Huber threshold, in residual scales of the round before.
    polish : bool
        Finish each view with an exact per-view fit at the adjusted BBs.
    tolerance_mm : float, optional
        The phantom's fabrication tolerance (mm): a Gaussian prior of that standard deviation per
        coordinate about the drawing (None or infinite: none; 0: the drawing is exact).
    min_views_per_bb : int
        A BB seen in fewer of ``views`` is held at its drawing (``report["bbs_unseen"]``).

    Returns
    -------
    BundleResult
        Parameters, BB positions and their covariances, exclusions, residuals and reports.
    """
    with single_threaded_blas():
        return _bundle_adjust(obs, params0, views, gauge=gauge, known_distance=known_distance, robust=robust,
                              outlier_k=outlier_k, max_rounds=max_rounds, huber=huber, polish=polish,
                              tolerance_mm=tolerance_mm, min_views_per_bb=min_views_per_bb)


def _bundle_adjust(obs: Observations, params0: np.ndarray, views, *, gauge: Gauge | None, known_distance,
                   robust: bool, outlier_k: float, max_rounds: int, huber: float, polish: bool,
                   tolerance_mm: float | None, min_views_per_bb: int) -> BundleResult:
    """:func:`bundle_adjust`'s work (on however many BLAS threads the caller left)."""
    views = np.flatnonzero(np.asarray(views, bool))
    if len(views) < 3:
        raise CalibrationError(f"phantom refinement needs at least 3 calibrated views, got {len(views)}")
    gauge = gauge or Gauge.default(obs.points, obs.labels, known_distance)
    n, m = obs.n_views, obs.points.shape[0]
    seen = obs.mask[views].sum(0)
    fixed = seen < min_views_per_bb
    if fixed.all():
        raise CalibrationError(f"no BB is seen in {min_views_per_bb} or more calibrated views; nothing to refine")
    prior_fix, prior_all = ShapePrior(gauge.ref, None, fixed), ShapePrior(gauge.ref, tolerance_mm, fixed)
    use = obs.mask.copy()
    use[~np.isin(np.arange(n), views)] = False
    start_pts = np.where(fixed[:, None], gauge.ref, np.asarray(obs.points, float))
    x = np.concatenate([np.asarray(params0, float)[views].ravel(), start_pts.ravel()])
    info = {"rounds": [], "gauge": gauge.describe(),
            "min_views_per_bb": int(min_views_per_bb),
            "prior": {"fabrication_tolerance_mm": _finite_or_none(tolerance_mm),
                      "bbs_held_at_drawing": [int(b) for b in np.flatnonzero(fixed)]}}
    excluded = np.zeros((n, m), bool)
    moved: dict = {}
    # Residual scale at the start (per-view solutions, nominal BBs), in units of the stated sigmas.
    # Started from the drawing, every residual is large (the phantom is what is wrong); a gross
    # outlier (a wrong label, a BB that moved) is large even against that scale.
    norm0 = _norm_residuals(obs, views, np.asarray(params0, float)[views], np.asarray(obs.points, float), use)
    scale = _robust_scale(norm0)
    if robust:
        excluded[views] = np.nan_to_num(norm0, nan=0.0) > 10 * outlier_k * max(scale, 1.0)
    for rnd in range(max_rounds):
        prob = _Problem(obs, views, use & ~excluded, gauge, GAUGE_WEIGHT, prior_all)
        # Huber loss at ``huber`` times the residual scale of the round before (the first round's
        # scale is that of the drawing's misfit, so the phantom's error is not taken for outliers)
        loss = "huber" if robust else "linear"
        prob.set_whitening(x)
        rho = _huber_on_data(2 * prob.k) if robust else "linear"  # the gauge and prior rows stay Gaussian
        lsmr_tol = 1e-12  # looser inner solves in the first round were tried: more outer iterations, slower
        res = least_squares(prob.fun_z, np.zeros_like(x), jac=prob.jac_z, method="trf", tr_solver="lsmr",
                            loss=rho, f_scale=huber * max(scale, 1.0), xtol=1e-10, ftol=1e-10, gtol=1e-10,
                            max_nfev=200, tr_options={"atol": lsmr_tol, "btol": lsmr_tol})
        x = prob.x_of(res.x)
        p, pts = prob.split(x)
        # residuals of every observation of the calibrated views (excluded ones included)
        norm = _norm_residuals(obs, views, p, pts, use)
        scale = _robust_scale(np.where(excluded[views], np.nan, norm))
        thr = outlier_k * max(scale, 1.0)
        new = np.zeros((n, m), bool)
        new[views], moved = _exclusions(obs, views, p, pts, use, norm, thr, scale, prob.det) if robust else (
            np.nan_to_num(norm, nan=0.0) > thr, {})
        info["rounds"].append({"loss": loss, "nfev": int(res.nfev), "status": int(res.status),
                               "cost": float(res.cost), "excluded": int(new.sum()), "residual_scale": scale})
        if np.array_equal(new, excluded):
            break
        excluded = new
    prob = _Problem(obs, views, use & ~excluded, gauge, GAUGE_WEIGHT, prior_all)
    p, pts = prob.split(x)
    if polish:
        _polish_views(obs, views, p, pts, use & ~excluded, robust)
        x = np.concatenate([p.ravel(), pts.ravel()])
    cov = _covariance(prob, x, prior_all)
    cov_data = cov if prior_all.tolerance is None else _covariance(prob, x, prior_fix)
    params = np.array(params0, float).copy()
    params[views] = p
    view_cov = np.full((n, 9, 9), np.nan)
    view_cov[views] = cov.views
    resid = np.full((n, m), np.nan)
    r2 = _residuals_2d(obs, views, p, pts)
    resid[views] = np.where(use[views], np.sqrt(np.sum(r2 ** 2, -1)), np.nan)
    z2 = np.where(use & ~excluded, (resid / np.where(obs.mask, obs.sigma, 1.0)) ** 2, 0.0)
    chi2 = np.where(np.isin(np.arange(n), views), np.nansum(z2, 1), np.nan)
    n_used = (use & ~excluded).sum(1)
    info["gauge_residuals"] = [float(v) for v in gauge.residuals(pts)]
    info["chi2_per_dof"] = float(np.nansum(z2) / max(2 * n_used.sum() - 9 * len(views) - 3 * m + 7, 1))
    report = _bb_report(obs, views, excluded, moved, info["prior"], seen, fixed)
    info["drawing_test"] = drawing_test(pts - gauge.ref, cov_data.points,
                                        prior_all.tolerance_information(pts), fixed,
                                        max(info["chi2_per_dof"], 1.0))
    points_cov_full = _unseen_covariance(cov.points, fixed, tolerance_mm)
    return BundleResult(params, pts, _bb_blocks(points_cov_full), points_cov_full, view_cov, excluded, resid, chi2,
                        n_used, gauge, report, info)


def _polish_views(obs: Observations, views: np.ndarray, p: np.ndarray, pts: np.ndarray, keep: np.ndarray,
                  robust: bool) -> None:
    """Finish each view exactly at the adjusted BBs ``pts``: ``p`` (one row per view of ``views``) in
    place. The inexact (LSMR) trust-region steps get the BB positions right but stop early along the
    views' near-null directions (along-beam positions, tilts: flat cost, ftol). With the BBs fixed,
    each view is an independent 9-parameter problem: per-view LM on its ``keep`` observations."""
    from ..camera.refine import refine_view

    for k, v in enumerate(views):
        mk = keep[v]
        try:
            pv, _, _, _, ok = refine_view(p[k], obs.uv[v, mk], obs.sigma[v, mk], pts[mk], obs.detector,
                                          robust=robust)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):  # a start the solver cannot use
            ok = False
        if ok:
            p[k] = pv


def _bb_report(obs: Observations, views: np.ndarray, excluded: np.ndarray, moved: dict, prior: dict,
               seen: np.ndarray, fixed: np.ndarray) -> dict:
    """:class:`BundleResult`'s ``report``: the outliers per BB and per view (:func:`outlier_report`),
    the BBs that moved part-way (``moved``) or do not fit, the prior, the BBs held unseen."""
    report = outlier_report(excluded, views, obs.labels)
    for d in report["bbs"]:
        if d["bb"] in moved:
            d.update(moved[d["bb"]])
            d["does_not_fit"] = True
    report["bbs_not_fitting"] = [d["bb"] for d in report["bbs"] if d["does_not_fit"]]
    report["bbs_moved"] = {str(b): v for b, v in moved.items()}
    report["prior"] = prior
    report["bbs_unseen"] = [{"bb": int(b), "label": [int(v) for v in obs.labels[b]], "views": int(seen[b])}
                            for b in np.flatnonzero(fixed)]
    return report

def _huber_on_data(n_data: int):
    """scipy's Huber loss ``rho(z)`` on the first ``n_data`` residuals (the observations), linear on
    the rest (the gauge and prior rows), as a ``least_squares`` loss callable."""
    def rho(z):
        out = np.empty((3, z.size))
        out[0], out[1], out[2] = z, 1.0, 0.0
        zd = z[:n_data]
        big = zd > 1
        sq = np.sqrt(np.where(big, zd, 1.0))
        out[0, :n_data] = np.where(big, 2 * sq - 1, zd)
        out[1, :n_data] = np.where(big, 1 / sq, 1.0)
        out[2, :n_data] = np.where(big, -0.5 / sq ** 3, 0.0)
        return out
    return rho


def _finite_or_none(v):
    return float(v) if v is not None and np.isfinite(v) else None


class ShapePrior:
    """The prior rows of the joint fit: the drawing ``X0`` and what is known of it.

    * BBs in ``fixed`` (held at the drawing): ``(X_b - X0_b) / _HELD_MM``, a stiff prior.
    * The other BBs, with a fabrication tolerance ``tol`` (mm, one sigma per coordinate): their
      *shape* is the drawing's within ``tol``: ``(S(X) - X0) / tol`` over those BBs, ``S`` the
      similarity (rotation, translation, scale) that best fits ``X`` onto the drawing. The images
      cannot tell a similarity (the gauge fixes it), so neither may the prior, and this one is
      invariant under any similarity of ``X``: a plain ``(X - X0) / tol`` pulls along those 7
      directions against the gauge rows and bends the gauge (measured: the ring separation 1.3e-4 mm
      off at 0.05 mm; 3e-6 mm with the fit the other way round, ``X - S(X0)``, whose size scales
      with ``X``). Its Jacobian is taken as ``k Q Pi / tol`` (``k, Q`` the fit's scale and rotation,
      ``Pi`` the projection off the similarity directions at ``X``): exact to first order in the
      deformation and exactly blind to the gauge, so the gauge rows hold to rounding.

    ``tolerance_mm`` None or infinite: no fabrication prior (only the held BBs).
    """

    def __init__(self, ref: np.ndarray, tolerance_mm: float | None, fixed: np.ndarray):
        self.ref = np.asarray(ref, float)
        self.fixed = np.asarray(fixed, bool)
        m = len(self.ref)
        if tolerance_mm is not None and np.isfinite(tolerance_mm) and tolerance_mm < 0:
            raise CalibrationError(f"the fabrication tolerance must be >= 0 mm, got {tolerance_mm}")
        finite = tolerance_mm is not None and np.isfinite(tolerance_mm) and np.sum(~self.fixed) >= 3
        self.tolerance = max(float(tolerance_mm), _HELD_MM) if finite else None
        self.free3 = np.repeat(~self.fixed, 3)
        self.held3 = np.repeat(self.fixed, 3)
        self.active = bool(self.fixed.any() or self.tolerance is not None)
        self.m = m

    def _similarity(self, x: np.ndarray):
        """``x``'s free BBs moved onto the drawing's by the best similarity (Umeyama): (moved, k, Q)."""
        a = x[~self.fixed]
        k, q, t = similarity_fit(a, self.ref[~self.fixed])
        return k * a @ q.T + t, k, q

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """(3M,) row values: held BBs' coordinates, then the free BBs' shape rows (in BB order).

        Parameters
        ----------
        x : (M, 3) ndarray
            BB positions, mm.

        Returns
        -------
        (3M,) ndarray
            The rows, each a displacement over its sigma (``_HELD_MM`` or the tolerance);
            dimensionless.
        """
        out = np.zeros(3 * self.m)
        d = (x - self.ref).ravel()
        out[self.held3] = d[self.held3] / _HELD_MM
        if self.tolerance is not None:
            out[self.free3] = (self._similarity(x)[0] - self.ref[~self.fixed]).ravel() / self.tolerance
        return out

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """(3M, 3M) d rows / d X (mm^-1).

        Parameters
        ----------
        x : (M, 3) ndarray
            BB positions, mm.

        Returns
        -------
        (3M, 3M) ndarray
            The Jacobian of :meth:`residuals`, mm^-1.
        """
        j = np.zeros((3 * self.m, 3 * self.m))
        h = np.flatnonzero(self.held3)
        j[h, h] = 1.0 / _HELD_MM
        if self.tolerance is not None:
            _, scale, rot = self._similarity(x)
            y = x[~self.fixed]
            k = len(y)
            basis = np.zeros((k, 3, 7))
            for a in range(3):
                e = np.zeros(3)
                e[a] = 1.0
                basis[:, a, a] = 1.0  # translations
                basis[:, :, 3 + a] = np.cross(e, y)  # rotations about the origin
            basis[:, :, 6] = y  # scale about the origin
            q, _ = np.linalg.qr(basis.reshape(3 * k, 7))
            kq = np.kron(np.eye(k), scale * rot)
            j[np.ix_(self.free3, self.free3)] = kq @ (np.eye(3 * k) - q @ q.T) / self.tolerance
        return j

    def information(self, x: np.ndarray) -> np.ndarray:
        """(3M, 3M) ``J^T J``, mm^-2.

        Parameters
        ----------
        x : (M, 3) ndarray
            BB positions, mm.

        Returns
        -------
        (3M, 3M) ndarray
            The prior's information, mm^-2.
        """
        j = self.jacobian(x)
        return j.T @ j

    def tolerance_information(self, x: np.ndarray) -> np.ndarray:
        """(3M, 3M) the information of the fabrication-tolerance rows alone: :meth:`information`
        less the held BBs' stiff rows (zero without a tolerance), mm^-2.

        Parameters
        ----------
        x : (M, 3) ndarray
            BB positions, mm.

        Returns
        -------
        (3M, 3M) ndarray
            The drawing's prior information on the free BBs' shape, mm^-2.
        """
        j = self.jacobian(x)
        j[self.held3] = 0.0  # the held rows touch only held coordinates
        return j.T @ j


def _unseen_covariance(cov: np.ndarray, fixed: np.ndarray, tolerance_mm) -> np.ndarray:
    """The joint BB covariance with each BB held at its drawing given what is known of it: its
    fabrication tolerance (uncorrelated with the others), NaN without one."""
    if not fixed.any():
        return cov
    out = cov.copy()
    idx = np.flatnonzero(np.repeat(fixed, 3))
    out[idx, :] = 0.0
    out[:, idx] = 0.0
    t = _finite_or_none(tolerance_mm)
    out[idx, idx] = t ** 2 if t is not None else np.nan
    return out


def drawing_test(shift: np.ndarray, cov_data: np.ndarray, prior_info: np.ndarray, fixed: np.ndarray,
                 scale2: float = 1.0, *, floor_mm: float = SYSTEMATIC_FLOOR_MM, rel_cut: float = 1e-7) -> dict:
    """Is the drawing consistent with the data? A chi-square test of the BB displacements.

    ``shift`` (M, 3): the fitted BBs minus the drawing (gauge frame), estimated with the prior of
    information ``prior_info`` (3M, 3M) (1/mm^2; zero: none); ``cov_data`` (3M, 3M): their
    covariance from the data alone (gauge fixed). The data-alone estimate is
    ``d = shift + C P shift`` (the prior's pull undone, to first order), and under the hypothesis
    "the BBs are where the drawing puts them" ``d' C^+ d`` is chi-square with as many degrees of
    freedom as ``C`` has non-gauge directions over the measured BBs (``3 M_free - 7``) - the
    likelihood-ratio test of the drawing against free BBs, in its Wald form. Each mode's variance is
    ``scale2 * lambda + floor_mm^2``: ``scale2`` is the joint fit's reduced chi-square when above 1
    (the centres' sigmas too small by that much), ``floor_mm`` the systematic floor
    (:data:`SYSTEMATIC_FLOOR_MM`). Returns the statistic (and ``chi2_no_floor``, the same with
    neither), its degrees of freedom, the p-value, the largest standardised modes and the BBs'
    scatter about the drawing that the data show (:func:`scatter_estimate` over the same modes).

    Parameters
    ----------
    shift : (M, 3) ndarray
        Fitted BBs minus the drawing, mm (gauge frame).
    cov_data : (3M, 3M) ndarray
        Their covariance from the data alone, mm^2.
    prior_info : (3M, 3M) ndarray
        The information of the prior they were estimated with, mm^-2 (zero: none).
    fixed : (M,) array_like of bool
        BBs held at the drawing (left out of the test).
    scale2 : float
        The residual variance factor (the joint fit's reduced chi-square when above 1; default 1).
    floor_mm : float
        The systematic floor per mode, mm (:data:`SYSTEMATIC_FLOOR_MM`).
    rel_cut : float
        Modes of variance below ``rel_cut`` times the largest are gauge modes, left out (default
        1e-7).

    Returns
    -------
    dict
        ``chi2``, ``dof``, ``p_value``, ``residual_scale2``, ``systematic_floor_mm``,
        ``chi2_no_floor``, ``data_shift_rms_mm`` (mm), ``scatter_mm`` (mm) and ``largest_modes``
        (up to 3, each ``z``, ``shift_mm``, ``std_mm``).
    """
    from scipy.stats import chi2 as chi2_dist

    free = np.repeat(~np.asarray(fixed, bool), 3)
    c = np.asarray(cov_data, float)[np.ix_(free, free)]
    s = np.asarray(shift, float).ravel()[free]
    pinfo = np.asarray(prior_info, float)[np.ix_(free, free)]
    d = s + c @ (pinfo @ s)
    lam, vec = np.linalg.eigh(0.5 * (c + c.T))
    keep = lam > rel_cut * lam.max()
    proj = vec[:, keep].T @ d
    lk = lam[keep]
    var = scale2 * lk + floor_mm ** 2
    z = proj / np.sqrt(var)
    stat = float(np.sum(z ** 2))
    dof = int(keep.sum())
    order = np.argsort(-np.abs(z))[:3]
    return {"chi2": stat, "dof": dof, "p_value": float(chi2_dist.sf(stat, dof)), "residual_scale2": float(scale2),
            "systematic_floor_mm": float(floor_mm), "chi2_no_floor": float(np.sum(proj ** 2 / lk)),
            "data_shift_rms_mm": float(np.sqrt(np.mean(d.reshape(-1, 3) ** 2) * 3)),
            "scatter_mm": scatter_estimate(proj, var),
            "largest_modes": [{"z": float(z[k]), "shift_mm": float(proj[k]), "std_mm": float(np.sqrt(lk[k]))}
                              for k in order]}


def scatter_estimate(shift: np.ndarray, var: np.ndarray) -> float:
    """How far the BBs scatter about the drawing, from the data: the maximum-likelihood (type-II,
    empirical-Bayes) standard deviation ``tau`` of the model ``shift_k ~ N(0, var_k + tau^2)``.

    ``shift`` are the data-alone displacements along the non-gauge modes and ``var`` their
    variances under the drawing (noise and the systematic floor): a phantom made as drawn has
    ``tau = 0``; one whose BBs scatter by ``t`` mm per coordinate has ``tau ~ t``. The prior's width
    of the joint fit follows it (:func:`cbctcal.calibrate.calibrate`, ``refine_phantom``), so BBs
    move only as far as the data say they are off.

    Parameters
    ----------
    shift : (K,) ndarray
        Displacements along the modes, mm.
    var : (K,) ndarray
        Their variances with the BBs at the drawing, mm^2.

    Returns
    -------
    float
        ``tau``, mm (0 when the likelihood is largest at 0).
    """
    from scipy.optimize import minimize_scalar

    p2, v = np.asarray(shift, float) ** 2, np.asarray(var, float)
    if not len(p2):
        return 0.0

    def nll(log_t):  # -2 log L in log(tau^2), up to a constant
        t = np.exp(log_t)
        return float(np.sum(np.log(v + t) + p2 / (v + t)))

    at_zero = float(np.sum(np.log(v) + p2 / v))
    grid = np.linspace(np.log(max(v.min() * 1e-6, 1e-30)), np.log(max(p2.max(), v.max()) * 10), 200)
    k = int(np.argmin([nll(g) for g in grid]))  # the likelihood can have more than one maximum
    r = minimize_scalar(nll, bounds=(grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]), method="bounded",
                        options={"xatol": 1e-6})
    return float(np.sqrt(np.exp(r.x))) if nll(r.x) < at_zero else 0.0


def _exclusions(obs, views, p, pts, use, norm, thr, scale, det, *, min_seg: int = 3):
    """Observations to exclude (len(views), M) and the BBs found to have moved during the scan.

    Each observation above ``thr`` is excluded; but a BB with more than 20 % of its observations
    above it is first tested for a change point (it was knocked to a new place part-way through
    the scan, in acquisition = view order): the split that lowers its chi2 most, with each part's
    position fitted (linearised, views fixed). If the split explains the misfit, the part with fewer
    views is excluded as a whole and the move reported; otherwise at most half of the BB's
    observations (the worst) are excluded, so that no BB loses its support.
    """
    bad = np.nan_to_num(norm, nan=0.0) > thr
    out = bad.copy()
    moved: dict = {}
    used = use[views]
    for b in range(norm.shape[1]):
        nb = int(used[:, b].sum())
        if nb == 0 or bad[:, b].sum() <= 0.2 * nb:
            continue
        cp = _change_point(obs, views, p, pts, b, used[:, b], det, min_seg)
        if cp is not None and cp["chi2_all"] - cp["chi2_split"] > max(100 * max(scale, 1.0) ** 2,
                                                                     0.5 * cp["chi2_all"]):
            loc = np.flatnonzero(used[:, b])
            before, after = loc[:cp["k"]], loc[cp["k"]:]
            minority = after if len(after) <= len(before) else before
            keep = before if minority is after else after
            out[:, b] = False
            out[minority, b] = True  # the kept part is judged again once its own position is fitted
            moved[b] = {"moved_at_view": int(views[after[0]]), "moved_by_mm": cp["shift_mm"],
                        "kept_views": [int(views[keep[0]]), int(views[keep[-1]])]}
        elif bad[:, b].sum() > 0.5 * nb:
            loc = np.flatnonzero(used[:, b])
            worst = loc[np.argsort(-norm[loc, b])[: nb // 2]]
            out[:, b] = False
            out[worst, b] = True
    return out, moved


def _change_point(obs, views, p, pts, b, used_b, det, min_seg):
    """Best single change point of BB ``b``'s position over its observed views (linearised)."""
    loc = np.flatnonzero(used_b)
    k_obs = len(loc)
    if k_obs < 2 * min_seg:
        return None
    g_views = views[loc]
    r, jv, ok = _bundle_eval(p, pts, loc.astype(np.int64), np.full(k_obs, b, np.int64),
                             np.ascontiguousarray(obs.uv[g_views, b]), np.ascontiguousarray(1.0 / obs.sigma[g_views, b]),
                             det, True)
    if not ok:
        return None
    j = jv[:, 9:].reshape(k_obs, 2, 3)
    r = r.reshape(k_obs, 2)
    a = np.einsum("kai,kaj->kij", j, j)
    g = np.einsum("kai,ka->ki", j, r)
    rr = np.sum(r ** 2, 1)
    ca = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(a, 0)])
    cg = np.concatenate([np.zeros((1, 3)), np.cumsum(g, 0)])
    cr = np.concatenate([[0.0], np.cumsum(rr)])

    def seg(lo, hi):
        aa, gg = ca[hi] - ca[lo], cg[hi] - cg[lo]
        d = -np.linalg.solve(aa + 1e-12 * np.eye(3), gg)
        return cr[hi] - cr[lo] + gg @ d, d

    chi_all, _ = seg(0, k_obs)
    best = None
    for k in range(min_seg, k_obs - min_seg + 1):
        c1, d1 = seg(0, k)
        c2, d2 = seg(k, k_obs)
        if best is None or c1 + c2 < best[0]:
            best = (c1 + c2, k, d1, d2)
    return {"chi2_all": float(chi_all), "chi2_split": float(best[0]), "k": int(best[1]),
            "shift_mm": float(np.linalg.norm(best[3] - best[2]))}


def _norm_residuals(obs, views, p, pts, use) -> np.ndarray:
    """(len(views), M) 2-D residual norm / sigma; NaN where not observed."""
    r2 = _residuals_2d(obs, views, p, pts)
    norm = np.sqrt(np.sum(r2 ** 2, -1)) / np.where(obs.mask[views], obs.sigma[views], 1.0)
    return np.where(use[views], norm, np.nan)


def _robust_scale(norm: np.ndarray) -> float:
    """Scale of 2-D normalised residuals from their median (median of chi2_2 is 2 ln 2)."""
    v = norm[np.isfinite(norm)]
    return float(np.sqrt(np.median(v ** 2) / (2 * np.log(2)))) if v.size else 1.0


def _residuals_2d(obs: Observations, views: np.ndarray, p: np.ndarray, pts: np.ndarray) -> np.ndarray:
    from ..camera.jacobian import project_with_jacobian

    pred = project_with_jacobian(p, obs.detector, pts, jacobian=False)
    return pred - obs.uv[views]


def _runs(idx: np.ndarray) -> list[list[int]]:
    out: list[list[int]] = []
    for i in idx:
        if out and i == out[-1][1] + 1:
            out[-1][1] = int(i)
        else:
            out.append([int(i), int(i)])
    return out


def outlier_report(excluded: np.ndarray, views: np.ndarray, labels: np.ndarray, *,
                   bb_fraction: float = 0.05, min_view: int = 2) -> dict:
    """Excluded observations per BB (with the runs of views) and per view (JSON-serialisable).

    A BB with more than ``bb_fraction`` of its observations excluded is reported as not fitting
    (it moved during the scan, or is mislabelled often); a view with ``min_view`` or more excluded
    BBs is reported (a wrong label swaps two BBs; a shaken view moves all).

    Parameters
    ----------
    excluded : (V, M) ndarray of bool
        The excluded observations, one row per view (the row is the view reported).
    views : ndarray
        The views of the fit (their number is the denominator of a BB's fraction).
    labels : (M, 2) ndarray
        (ring, index) per BB.
    bb_fraction : float
        Above this fraction of its observations excluded a BB does not fit (default 0.05).
    min_view : int
        A view with this many excluded BBs or more is reported (default 2).

    Returns
    -------
    dict
        ``excluded_observations`` (count), ``bbs`` (per BB with exclusions: ``bb``, ``label``,
        ``excluded_views``, ``fraction``, ``view_runs``, ``does_not_fit``), ``views`` (``view``,
        ``excluded_bbs``), ``bbs_not_fitting`` and ``views_not_fitting``.
    """
    n_obs = max(len(views), 1)
    bbs = []
    for b in np.flatnonzero(excluded.any(0)):
        e = np.flatnonzero(excluded[:, b])
        frac = len(e) / n_obs
        bbs.append({"bb": int(b), "label": [int(x) for x in labels[b]], "excluded_views": int(len(e)),
                    "fraction": float(frac), "view_runs": _runs(e)[:20],
                    "does_not_fit": bool(frac > bb_fraction)})
    vws = [{"view": int(v), "excluded_bbs": [int(b) for b in np.flatnonzero(excluded[v])]}
           for v in np.flatnonzero(excluded.sum(1) >= min_view)]
    return {"excluded_observations": int(excluded.sum()), "bbs": bbs, "views": vws,
            "bbs_not_fitting": [d["bb"] for d in bbs if d["does_not_fit"]],
            "views_not_fitting": [d["view"] for d in vws]}
