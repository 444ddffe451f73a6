"""Checked calibration inputs and the per-view result container."""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from ..errors import CbctcalError
from ..geometry import Detector, Orbit, wrap_angle

#: Per-view flag bits (``CalibrationResult.flags``).
FLAG_TOO_FEW = 1        # too few BBs: not calibrated
FLAG_FILLED = 2         # parameters filled from neighbouring views in gantry angle
FLAG_FAILED = 4         # the fit failed (closed form or optimiser)
FLAG_RESIDUAL = 8       # residuals above the threshold: do not trust
FLAG_FALLBACK = 16      # the closed-form start (Cho's; the DLT without two rings) failed: another start
FLAG_OUTLIERS = 32      # some BBs were down-weighted by the robust loss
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


class CalibrationError(CbctcalError, ValueError):
    """Input that cannot be calibrated (no usable view, malformed arrays)."""


#: A general (not two-ring) layout's default BBs per view; see :func:`view_rule`.
MIN_TOTAL_GENERAL = 7
#: The DLT start's minimum (11 unknowns, 2 equations per BB); no rule may ask for fewer.
MIN_TOTAL_FLOOR = 6
#: Found BBs are "off one plane" when the smallest principal extent of their positions is at least
#: this fraction of the largest (the DLT and the 9 parameters are undetermined for a plane).
MIN_THICKNESS = 0.05
#: The edge-on alternative of a two-ring view rule (:func:`view_rule`): one ring with this many
#: BBs ...
EDGE_ON_FULL = 10
#: ... and every other ring with at least this many (an edge-on ring's two ends).
EDGE_ON_MIN = 2


def off_one_plane(points: np.ndarray) -> bool:
    """Whether at least :data:`MIN_TOTAL_FLOOR` points are off one plane (and off one line): their
    smallest principal extent is at least :data:`MIN_THICKNESS` of the largest, so a DLT through
    them is determined (:meth:`ViewRule.usable` asks the same of a view's found BBs).

    Parameters
    ----------
    points : array_like, (K, 3)
        Positions, mm (any units: the test is a ratio).

    Returns
    -------
    bool
        At least :data:`MIN_TOTAL_FLOOR` points whose smallest singular value about their mean is
        at least :data:`MIN_THICKNESS` of the largest.
    """
    x = np.asarray(points, float)
    if len(x) < MIN_TOTAL_FLOOR:
        return False
    sv = np.linalg.svd(x - x.mean(0), compute_uv=False)
    return bool(sv[2] >= MIN_THICKNESS * sv[0])


@dataclass(frozen=True)
class ViewRule:
    """How many BBs a view needs to be calibrated: the one home of that rule (detect and calibrate).

    min_total : BBs found in the view, every labelled BB counted (markers included).
    min_per_ring : BBs found in each ring of ``rings`` (0 when the layout has no rings).
    rings : ring ids that must each hold ``min_per_ring`` (``()`` for a general layout).
    points : (M, 3) BB positions, mm, or None; when given, a view's found BBs must also be off
        one plane (smallest principal extent >= :data:`MIN_THICKNESS` of the largest).
    edge_full, edge_min : the edge-on alternative (0: none): a view whose ring falls short of
        ``min_per_ring`` is still usable when another ring holds ``edge_full`` BBs and every ring at
        least ``edge_min`` (a ring seen edge-on merges its near and far BBs and keeps only its ends;
        the open ring's homography and the other ring's BBs off its plane fix the view).
    """

    min_total: int
    min_per_ring: int
    rings: tuple[int, ...]
    points: np.ndarray | None = field(default=None, repr=False, compare=False)
    edge_full: int = 0
    edge_min: int = 0

    def _rings_ok(self, per_ring: np.ndarray) -> np.ndarray:
        """(N,) whether each view's ring counts meet the rule (or its edge-on alternative)."""
        ok = np.all(per_ring >= self.min_per_ring, 1)
        if self.edge_full and per_ring.shape[1]:
            ok |= (per_ring.max(1) >= self.edge_full) & np.all(per_ring >= self.edge_min, 1)
        return ok

    def _ok(self, f: np.ndarray, total: np.ndarray, per_ring: np.ndarray) -> np.ndarray:
        """(N,) the rule on :meth:`_counts`' results: enough BBs, in the rings, off one plane."""
        return (total >= self.min_total) & self._rings_ok(per_ring) & self._thick(f)

    def edge_on(self, found_row: np.ndarray, labels: np.ndarray) -> bool:
        """Whether a usable view is usable by the edge-on alternative only (a ring short of
        ``min_per_ring``).

        Parameters
        ----------
        found_row : ndarray, (M,) bool
            The BBs found in the view.
        labels : ndarray, (M, 2)
            (ring, index) of each BB.

        Returns
        -------
        bool
        """
        f, total, per_ring = self._counts(found_row, labels)
        return bool(self._ok(f, total, per_ring)[0] and np.any(per_ring[0] < self.min_per_ring))

    def _counts(self, found: np.ndarray, labels: np.ndarray):
        f = np.atleast_2d(np.asarray(found, bool))
        lab = np.asarray(labels)
        if f.shape[-1] != lab.shape[0]:
            raise CalibrationError(f"found has {f.shape[-1]} BBs but the labels {lab.shape[0]}")
        per_ring = np.stack([f[:, lab[:, 0] == r].sum(1) for r in self.rings], 1) if self.rings else \
            np.zeros((f.shape[0], 0), int)
        return f, f.sum(1), per_ring

    def _thick(self, f: np.ndarray) -> np.ndarray:
        """(N,) whether each row's found BBs are off one plane (True where no points are known)."""
        if self.points is None:
            return np.ones(f.shape[0], bool)
        x = np.asarray(self.points, float)
        w = f.astype(float)
        n = np.maximum(w.sum(1), 1.0)
        mean = w @ x / n[:, None]
        d = x[None] - mean[:, None]
        cov = np.einsum("nm,nmi,nmj->nij", w, d, d) / n[:, None, None]
        ev = np.linalg.eigvalsh(cov)  # ascending
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.sqrt(np.maximum(ev[:, 0], 0) / ev[:, 2]) >= MIN_THICKNESS

    def usable(self, found: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """found : (N, M) or (M,) bool, the BBs found in each view. Returns (N,) or scalar bool.

        Parameters
        ----------
        found : ndarray, (N, M) or (M,) bool
            The BBs found in each view (or in one view).
        labels : ndarray, (M, 2)
            (ring, index) of each BB; ring -1 = marker.

        Returns
        -------
        ndarray (N,) of bool, or bool
            Whether each view (the one view) meets the rule.

        Raises
        ------
        CalibrationError
            ``found`` and ``labels`` disagree on the number of BBs.
        """
        ok = self._ok(*self._counts(found, labels))
        return ok if np.ndim(found) == 2 else bool(ok[0])

    def why_not(self, found_row: np.ndarray, labels: np.ndarray) -> str:
        """"" when the view is usable, else one readable reason.

        Parameters
        ----------
        found_row : ndarray, (M,) bool
            The BBs found in the view.
        labels : ndarray, (M, 2)
            (ring, index) of each BB.

        Returns
        -------
        str
            ``""``, or e.g. "too few BBs (5 found, need 9; per ring [3, 2], need 4)".
        """
        f, total, per_ring = self._counts(found_row, labels)
        t, pr = int(total[0]), [int(c) for c in per_ring[0]]
        if t < self.min_total or not self._rings_ok(per_ring)[0]:
            ring = f"; per ring {pr}, need {self.min_per_ring}" if self.rings else ""
            if self.rings and self.edge_full and not self._rings_ok(per_ring)[0]:
                ring += f" (or {self.edge_full} in one and {self.edge_min} in the other)"
            return f"too few BBs ({t} found, need {self.min_total}{ring})"
        if not self._thick(f)[0]:
            return (f"the {t} BBs found lie (nearly) in one plane; a view's 9 parameters need BBs off it "
                    f"(smallest extent >= {MIN_THICKNESS:g} of the largest)")
        return ""

    def describe(self) -> str:
        """The rule in words, e.g. ">= 4 BBs in each of rings (0, 1) and >= 9 in all".

        Returns
        -------
        str
            The rule, for messages.
        """
        ring = f">= {self.min_per_ring} BBs in each of rings {self.rings} and " if self.rings else ""
        if self.rings and self.edge_full:
            ring = (f">= {self.min_per_ring} BBs in each of rings {self.rings} (or, a ring edge-on, >= {self.edge_full} "
                    f"in one and >= {self.edge_min} in every other) and ")
        plane = ", not all in one plane" if self.points is not None else ""
        return f"{ring}>= {self.min_total} BBs in all (markers included){plane}"


def view_rule(labels, points, *, min_total: int | None = None, min_per_ring: int | None = None) -> ViewRule:
    """The BBs a view needs, from the phantom's layout (labels (M, 2), points (M, 3) mm).

    * Two-ring (Cho's closed form applies, :func:`cbctcal.calib.cho.two_ring_layout`): >= 4 in
      each of rings 0 and 1 and >= 9 in all. Cho needs 5 per ring for its conics; a view with 4
      starts from the DLT instead (flagged as a fallback). A ring seen edge-on (the phantom's tilt
      cancels the cone angle: its near and far BBs merge, its two ends stay apart) leaves a view
      with one ring whole: >= :data:`EDGE_ON_FULL` in one ring and >= :data:`EDGE_ON_MIN` in the
      other also passes (the open ring's 12 coplanar BBs fix a homography, 8 of the DLT's 11
      unknowns; the other ring's BBs, off that plane, the other 3 with redundancy; the thickness
      test still applies). Overriding ``min_per_ring`` drops this alternative.
    * Any other layout (a ``bb-list`` helix or scattered BBs): >= 7 BBs off one plane, no ring
      counted. The start is a normalised DLT: 11 unknowns, 2 equations per BB, so 6 non-coplanar
      BBs determine it and leave 1 redundant equation; 7 leave 3 for the DLT and 2 * 7 - 9 = 5
      residual degrees of freedom for the 9-parameter refine, enough for its chi-square and the
      robust loss to see a wrong BB. The 9-BB helix (8 + marker) passes with 2 BBs merged or lost.

    ``min_total`` / ``min_per_ring`` override the defaults; ``min_total`` below 6 (the DLT's
    minimum) is refused.

    Parameters
    ----------
    labels : array_like, (M, 2)
        (ring, index) of each BB; ring -1 = marker.
    points : array_like, (M, 3)
        BB positions, mm.
    min_total : int, optional
        BBs per view in all (default: 9 for two rings, :data:`MIN_TOTAL_GENERAL` otherwise).
    min_per_ring : int, optional
        BBs per ring (default: 4 for two rings; no ring is counted for another layout).

    Returns
    -------
    ViewRule
        The rule, holding a read-only copy of ``points`` for the off-one-plane test.

    Raises
    ------
    CalibrationError
        ``min_total`` below :data:`MIN_TOTAL_FLOOR` or ``min_per_ring`` negative.
    """
    from .cho import two_ring_layout

    lab = np.asarray(labels)
    pts = np.array(points, float)
    pts.setflags(write=False)
    edge = (0, 0)
    if two_ring_layout(pts, lab):
        rings, mt, mpr = (0, 1), 9, 4
        n_ring = min(int(np.sum(lab[:, 0] == r)) for r in rings)
        if min_per_ring is None and n_ring >= EDGE_ON_FULL:
            edge = (EDGE_ON_FULL, EDGE_ON_MIN)
    else:
        rings, mt, mpr = (), MIN_TOTAL_GENERAL, 0
    mt = mt if min_total is None else int(min_total)
    mpr = mpr if min_per_ring is None else int(min_per_ring)
    if mt < MIN_TOTAL_FLOOR:
        raise CalibrationError(f"a view needs at least {MIN_TOTAL_FLOOR} BBs (the DLT start), not {mt}")
    if mpr < 0:
        raise CalibrationError(f"BBs per ring must be >= 0, not {mpr}")
    return ViewRule(mt, mpr if rings else 0, rings, pts, *edge)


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
    rule : the :class:`ViewRule` that decided ``usable``.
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
    """Validate arrays and decide which views can be calibrated (:func:`view_rule`, its defaults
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
        Override :func:`view_rule`'s defaults.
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
    from ..geometry import project_with_jacobian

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


@contextmanager
def single_threaded_blas():
    """Run the block with numpy's BLAS on one thread (restored afterwards), via ``threadpoolctl``.

    Calibration makes many small BLAS calls (LSMR's ~4e4 vector norms in the joint adjustment,
    9x9 and ~160x160 solves elsewhere). On a shared, oversubscribed machine OpenBLAS's worker
    threads wait for a core on every call: measured here at load average ~3 on 2 cores, the norm
    of a 15000-vector took 8 ms on 2 threads and 8 us on 1. Only the BLAS that numpy itself ships
    (``numpy.libs``) is limited; scipy's own BLAS keeps its threads. Does nothing where numpy's
    BLAS is not one threadpoolctl knows.
    """
    from threadpoolctl import ThreadpoolController

    ctl = ThreadpoolController()
    with ctl.select(filepath=_numpy_blas_paths(ctl)).limit(limits=1):
        yield


def _numpy_blas_paths(ctl) -> list[str]:
    """The file paths of the BLAS libraries loaded from numpy's own ``numpy.libs`` folder."""
    import os

    libdir = os.path.realpath(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs")) + os.sep
    return [c.filepath for c in ctl.lib_controllers
            if c.user_api == "blas" and os.path.realpath(c.filepath).startswith(libdir)]


def view_ranges(views) -> str:
    """View indices as ranges, e.g. ``"3-7, 12"`` (``"none"`` if empty).

    Parameters
    ----------
    views : iterable of int
        View indices.

    Returns
    -------
    str
    """
    v = sorted(int(x) for x in views)
    if not v:
        return "none"
    out, start = [], v[0]
    for a, b in zip(v, v[1:] + [None]):
        if b != a + 1:
            out.append(f"{start}-{a}" if a > start else f"{a}")
            start = b
    return ", ".join(out)
