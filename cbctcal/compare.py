"""``cbctcal compare``: has the machine drifted? Tonight's flexmap against a baseline flexmap.

For every view of tonight's calibration the baseline is interpolated at tonight's nominal gantry
angle (periodically for a full-circle baseline; views outside a short baseline arc are left out),
and tonight's orbit is rigidly moved onto it (the phantom is never put back exactly where it was:
a 6-DOF frame change is not drift). Which rigid motion is a choice of frame, made twice:

* **reprojection shift**: after the motion that best explains the reprojection of held-out
  points filling the field of view (:func:`cbctcal.calib.orbit.align_rigid`), the per-view RMS
  shift of those points, in mm at the isocentre (detector mm x SID/SDD): what a reconstruction
  would smear by. This is the headline check.
* **drift per quantity and gantry angle**: the machine's parts in the source orbit's own frame
  (:func:`source_frame`: the motion that makes the source positions, lateral and axial, agree;
  its centre, axis and the gantry angle's zero, as Cho et al. define the geometry). Source and
  detector positions in the view's own frame (u lateral, v axial, w along the beam), the detector
  rotations eta / theta / phi, the piercing point, and the 9 RTK parameters. The image's frame
  would take most of a constant axial shift of the panel for the phantom's (it moves every
  projection alike); this one keeps it on the panel. A constant lateral or axial offset of the
  source itself is this frame: between two scans of a placed phantom it cannot be told from the
  panel moving the other way (it reads as detector_v, or as ODD / SID of it in detector_u with a
  rotation phi). Per-view calibration noise is reduced by a moving average over gantry angle
  (``smooth_deg``) before the maximum is taken.

Every difference is a measurement with an error (issue 23): each check's standard error comes from
both flexmaps' per-view covariances (``std``, ``corr``) propagated through numerical Jacobians of the
quantity, the baseline's interpolation, the frame fitted to the sources and the smoothing; views
that share errors (``smooth``: the Fourier series' coefficients) through the factor the flexmap
stores (``shared_error``), exactly, else (a jointly refined phantom) by the bound of perfectly
correlated views; or from the data's own scatter about the smoothed curve, whichever is larger. A
check is ``drift`` when its lower confidence bound exceeds the tolerance, per view or for the
orbit's mean (never larger than the largest value: a constant offset is found with all the views'
weight), ``pass`` when every view's upper bound is within it, else ``inconclusive``; the
confidence (one-sided 99 %) holds for all the quantities, gantry positions and means looked at
together (Sidak). docs/INTEROP.md gives the formulas and the measured rates.

Tolerances: ``tol_mm`` for lengths, ``tol_deg`` for angles (0.5 mm and 0.1 deg by default). Along
the beam (source_w, detector_w) a per-view calibration is poorly determined: those are judged for
a drift only (:data:`ALONG_BEAM`: DRIFT when it is certain, never a reason for an inconclusive
verdict), and only between calibrations of one method (two methods' biases along the beam differ
by up to ~1 mm). The piercing point (it moves by SDD x the tilt error, correlation ~0.997) and the
RTK parameters (strongly correlated with each other) are reported but do not decide the verdict
unless ``strict``. A rigid motion of the whole orbit is indistinguishable from phantom placement
and is reported as the alignment, not as drift (``align=False`` to judge it too).

A view filled from its neighbours (flagged, not measured) is never compared and never passes:
each file's coverage is a gating check, with the policy of ``calibrate`` (at most 5 % of the views
filled, no arc wider than 10 deg without a measured view; :func:`cbctcal.calibrate.coverage`).

Two flexmaps from different panels (another pitch, size or origin: a binned and an unbinned
readout of the same machine) are compared in mm: the RTK parameters are in detector millimetres
and the pixel grid only maps them to indices, so tonight's geometry is expressed on the baseline's
panel (the same physical orbit, the baseline's pixel grid) before anything is projected; the
positions, piercing points and reprojection shifts then refer to one detector frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .calib.common import BAD_FLAGS
from .checks import Check
from .calib.orbit import align_rigid, fov_grid, phys_difference, physical_local
from .errors import CbctcalError
from .results import Result, rfield
from .geometry import ANGLE_PARAMS, PARAM_NAMES, Orbit, transform_orbit, wrap_angle
from .rotations import rotation_angle_deg, rotation_from_vector

DEFAULT_TOL_MM = 0.5
DEFAULT_TOL_DEG = 0.1
DEFAULT_SMOOTH_DEG = 15.0
#: One-sided confidence of a verdict, for all the quantities and gantry positions looked at together.
DEFAULT_CONFIDENCE = 0.99
#: Half-widths of the central differences of the numerical Jacobians (mm, rad).
_STEP_MM, _STEP_RAD = 1e-3, 1e-6

#: (name, units, decides the verdict by default)
QUANTITIES: tuple[tuple[str, str, bool], ...] = (
    ("source_u", "mm", True), ("source_v", "mm", True), ("source_w", "mm", False),
    ("detector_u", "mm", True), ("detector_v", "mm", True), ("detector_w", "mm", False),
    ("eta", "deg", True), ("theta", "deg", True), ("phi", "deg", True), ("gantry", "deg", False),
    ("piercing_u", "mm", False), ("piercing_v", "mm", False),
) + tuple((f"rtk_{n}", "deg" if n in ANGLE_PARAMS else "mm", False) for n in PARAM_NAMES)


#: Along the beam: poorly determined per view, judged for a drift only (a confident drift is
#: DRIFT; their noise does not hold a pass back), when both calibrations are of one method.
ALONG_BEAM = ("source_w", "detector_w")


class CompareError(CbctcalError):
    """Two flexmaps that cannot be compared."""


@dataclass(kw_only=True)
class DriftDetails(Result):
    """What a drift check (the reprojection shift, each quantity of :data:`QUANTITIES`) reports beside
    its value, as compare's JSON writes it in the check: where the largest value lies
    (``at_gantry_deg``), for the shift what it is (``statistic``), for a quantity its largest and
    mean raw drift (``raw_max``, ``mean``), the standard error there (``error``), the ``verdict``
    (pass / drift / inconclusive) with its largest confidence bounds (``lower``, ``upper``) and where
    it was decided (``decided_at_gantry_deg``); for a quantity also how (``decided_by``: per view or
    orbit mean), the orbit mean of the smoothed drift and its error, the error's propagated and
    empirical parts, and ``judged_for_drift`` (True: not gating, but a drift of it is DRIFT; None
    otherwise). The keys a check does not have are not written."""

    at_gantry_deg: float
    statistic: str | None = rfield(None, omit="none")
    raw_max: float | None = rfield(None, omit="none")
    mean: float | None = rfield(None, omit="none")
    error: float
    verdict: str
    lower: float
    upper: float
    decided_at_gantry_deg: float
    decided_by: str | None = rfield(None, omit="none")
    orbit_mean: float | None = rfield(None, omit="none")
    orbit_mean_error: float | None = rfield(None, omit="none")
    error_propagated: float | None = rfield(None, omit="none")
    error_empirical: float | None = rfield(None, omit="none")
    judged_for_drift: bool | None = rfield(None, omit="none")


@dataclass
class CoverageDetails(Result):
    """What a coverage check (views filled from neighbours, the widest gap) reports beside its value:
    where (``at_gantry_deg``: the first filled view, the gap's start; NaN: none), the filled views
    (``views``; the gap check has none) and what the value is (``statistic``)."""

    at_gantry_deg: float
    views: list | None = rfield(None, omit="none")
    statistic: str = ""


@dataclass
class CompareAlignment(Result):
    """The rigid alignment of tonight's orbit to the baseline's that takes out the phantom's
    placement (the summary's ``alignment``): whether it was ``applied``, its rotation (deg),
    translation (mm) and residual (RMS, px) when it was, a ``note`` when it could not be (one view),
    and the per-part alignment's summary (``parts``) when the parts were aligned too."""

    applied: bool
    rotation_deg: float | None = rfield(None, omit="none")
    translation_mm: list | None = rfield(None, omit="none")
    residual_rms_px: float | None = rfield(None, omit="none")
    note: str | None = rfield(None, omit="none")
    parts: dict | None = rfield(None, omit="none")


@dataclass
class CompareSummary(Result):
    """The verdict of a comparison, as ``cbctcal compare --json`` prints it (:meth:`to_dict`).

    ``checks``: the reprojection shift, the drift of every quantity (:data:`QUANTITIES`) and the
    coverage of each file, as :class:`cbctcal.checks.Check`, each with its standard error and
    confidence bounds in its details; ``verdict``: ``pass`` (every gating check within its
    tolerance with confidence), ``drift`` (one over it with confidence), ``inconclusive`` (neither:
    the calibrations' noise is too large, ``inconclusive_reason`` says what to do) or
    ``incomplete`` (only the coverage failed); ``failed``: the gating checks found over their
    tolerance (drift) or failing coverage; ``inconclusive``: the gating checks that could not be
    judged; ``confidence``: the level, the number of looks it is corrected for and the z used. ``baseline`` / ``tonight``: the files compared (when read
    from files); ``note``: what the reader should know (e.g. flexmaps of different panels);
    ``vendor_correction``: the vendor's offsets per view (``compare --vendor``,
    :func:`cbctcal.compare_vendor.compare_with_vendor`). The last four are written only when set.
    """

    passed: bool
    verdict: str
    failed: list
    inconclusive: list
    inconclusive_reason: str | None
    confidence: dict
    tolerances: dict
    smoothing_deg: float
    strict: bool
    views_compared: int
    views_not_covered: int
    views_flagged_tonight: int
    views_flagged_baseline: int
    views_not_measured_tonight: list
    compared_on: str
    alignment: CompareAlignment
    reprojection_shift_mm: dict
    checks: list
    baseline: dict | None = rfield(None, omit="none")
    tonight: dict | None = rfield(None, omit="none")
    note: str | None = rfield(None, omit="none")
    vendor_correction: dict | None = rfield(None, omit="none")


@dataclass
class Comparison:
    """Everything :func:`compare_flexmaps` measured; ``summary`` is the verdict (:class:`CompareSummary`)."""

    summary: CompareSummary
    gantry_deg: np.ndarray  # (M,) tonight's nominal gantry angles of the compared views
    views: np.ndarray  # (M,) their indices in tonight's file
    drift: dict  # name -> (M,) raw drift (mm / deg)
    smoothed: dict  # name -> (M,) moving average over gantry angle
    shift_mm: np.ndarray  # (M,) RMS reprojection shift at the isocentre
    smoothed_err: dict = field(default_factory=dict)  # name -> (M,) standard error of ``smoothed``
    shift_err: np.ndarray | None = None  # (M,) standard error of ``shift_mm``

    @property
    def passed(self) -> bool:
        return bool(self.summary.passed)


# --------------------------------------------------------------------------------------------
# Interpolation over gantry angle
# --------------------------------------------------------------------------------------------

def _coverage(g: np.ndarray) -> tuple[bool, float, float]:
    """Is an orbit's set of angles (radians) a full circle? Returns (full, start, arc) with the
    arc measured from ``start`` counter-clockwise."""
    a = np.sort(np.mod(g, 2 * np.pi))
    if a.size < 2:
        return False, float(a[0]) if a.size else 0.0, 0.0
    gaps = np.diff(np.concatenate([a, a[:1] + 2 * np.pi]))
    k = int(np.argmax(gaps))
    step = float(np.median(gaps))
    full = gaps[k] <= 2.5 * step
    start = float(a[(k + 1) % a.size])
    return bool(full), start, float(2 * np.pi - gaps[k])


def interpolate_over_gantry(g_src: np.ndarray, values: np.ndarray, g_dst: np.ndarray):
    """Linear interpolation of ``values`` (N, K) given at angles ``g_src`` to ``g_dst`` (radians).

    Periodic if the source angles cover the circle; otherwise angles outside the source arc are
    not covered. Returns ``(out (M, K), covered (M,) bool)``.

    Parameters
    ----------
    g_src : numpy.ndarray
        (N,) the source angles, rad.
    values : numpy.ndarray
        (N, K) the values at them.
    g_dst : numpy.ndarray
        (M,) the angles to interpolate at, rad.

    Returns
    -------
    out : numpy.ndarray
        (M, K) the interpolated values.
    covered : numpy.ndarray
        (M,) bool, whether each angle lies within the source arc (all True for a full circle).
    """
    full, start, arc = _coverage(g_src)
    x = np.mod(np.asarray(g_src, float) - start, 2 * np.pi)
    order = np.argsort(x, kind="stable")
    x, v = x[order], np.asarray(values, float)[order]
    xd = np.mod(np.asarray(g_dst, float) - start, 2 * np.pi)
    if full:
        x = np.concatenate([x - 2 * np.pi, x, x + 2 * np.pi])
        v = np.concatenate([v, v, v])
        covered = np.ones(xd.shape, bool)
    else:
        eps = 1e-9
        xd = np.where(xd > 2 * np.pi - eps, xd - 2 * np.pi, xd)
        covered = (xd >= -eps) & (xd <= arc + eps)
    out = np.stack([np.interp(xd, x, v[:, k]) for k in range(v.shape[1])], 1)
    return out, covered


def moving_average(g: np.ndarray, values: np.ndarray, window_deg: float, periodic: bool) -> np.ndarray:
    """Mean of ``values`` (M, K) over the views within +/- window/2 of each view's gantry angle.

    Parameters
    ----------
    g : numpy.ndarray
        (M,) gantry angles, rad.
    values : numpy.ndarray
        (M, K) the values per view.
    window_deg : float
        The window's full width, deg (<= 0: no smoothing).
    periodic : bool
        Whether the angles wrap (a full circle).

    Returns
    -------
    numpy.ndarray
        (M, K) the averages.
    """
    if window_deg <= 0 or len(g) < 2:
        return np.asarray(values, float).copy()
    return _smoother(g, window_deg, periodic) @ np.asarray(values, float)


def _smoother(g: np.ndarray, window_deg: float, periodic: bool) -> np.ndarray:
    """The (M, M) matrix of :func:`moving_average`: row m averages the views within +/- window/2
    of view m (the identity for no window)."""
    if window_deg <= 0 or len(g) < 2:
        return np.eye(len(g))
    d = g[:, None] - g[None, :]
    d = np.abs(wrap_angle(d)) if periodic else np.abs(d)
    w = (d <= np.radians(window_deg) / 2 + 1e-12).astype(float)
    return w / w.sum(1, keepdims=True)


# --------------------------------------------------------------------------------------------
# The comparison
# --------------------------------------------------------------------------------------------

def measured_views(fm) -> np.ndarray:
    """The flexmap's views that are good measurements (no flag of :data:`cbctcal.calib.common.BAD_FLAGS`).

    Parameters
    ----------
    fm : FlexmapFile
        The flexmap.

    Returns
    -------
    (N,) bool ndarray
    """
    return (np.asarray(fm.flags, int) & BAD_FLAGS) == 0


def compare_orbits(base: Orbit, base_nominal: Orbit, tonight: Orbit, tonight_nominal: Orbit, *,
                   base_good=None, tonight_good=None, tol_mm: float = DEFAULT_TOL_MM,
                   tol_deg: float = DEFAULT_TOL_DEG, smooth_deg: float = DEFAULT_SMOOTH_DEG,
                   align: bool = True, strict: bool = False, max_filled_fraction: float | None = None,
                   max_gap_deg: float | None = None, base_cov=None, tonight_cov=None,
                   base_correlated: bool = False, tonight_correlated: bool = False,
                   base_shared=None, tonight_shared=None, along_beam: bool = True,
                   confidence: float = DEFAULT_CONFIDENCE) -> Comparison:
    """Compare two calibrated orbits view by view at tonight's nominal gantry angles.

    ``base_good`` / ``tonight_good``: the measured views (the others are not compared, and their
    share and largest gap are gating checks against ``max_filled_fraction`` and ``max_gap_deg``,
    default calibrate's). Orbits on different panels are compared on the baseline's panel.

    Parameters
    ----------
    base, base_nominal : Orbit
        The baseline's calibrated and nominal orbits (view for view).
    tonight, tonight_nominal : Orbit
        Tonight's calibrated and nominal orbits (view for view).
    base_good, tonight_good : array_like or None
        (N,) bool, the measured (not filled) views of each (None: all).
    tol_mm : float
        Tolerance of the lengths and the reprojection shift, mm (:data:`DEFAULT_TOL_MM`).
    tol_deg : float
        Tolerance of the angles, deg (:data:`DEFAULT_TOL_DEG`).
    smooth_deg : float
        Width of the moving average over gantry angle, deg (:data:`DEFAULT_SMOOTH_DEG`).
    align : bool
        Rigidly align tonight's orbit to the baseline first (a placement is not drift).
    strict : bool
        Every quantity decides the verdict, not only the well-determined ones.
    max_filled_fraction : float or None
        Coverage policy, a fraction of the views (None: calibrate's
        :data:`cbctcal.calibrate.DEFAULT_MAX_FILLED_FRACTION`).
    max_gap_deg : float or None
        Coverage policy, deg (None: :data:`cbctcal.calibrate.DEFAULT_MAX_GAP_DEG`).
    base_cov, tonight_cov : array_like or None
        (N, 9, 9) each calibration's per-view covariance of the RTK parameters, (mm, rad) squared
        (:func:`covariances` from a flexmap's ``std`` and ``corr``); None: unknown, the noise is
        then estimated from the data alone.
    base_correlated, tonight_correlated : bool
        Whether that calibration's views are correlated with each other (``smooth``, a refined
        phantom): their errors are then not averaged down by the smoothing (an upper bound),
        unless the correlation itself is given (``base_shared``, ``tonight_shared``).
    base_shared, tonight_shared : array_like or None
        (N, 9, R) the errors that calibration's views share, as a factor (a flexmap's
        ``shared_error``, ``smooth``): views v and w covary by ``F[v] @ F[w].T`` and the rest of
        each view's covariance is its own. With it the correlated views' errors are propagated
        exactly; None: independent views, or the bound of ``*_correlated``.
    along_beam : bool
        Judge the positions along the beam (:data:`ALONG_BEAM`) for a drift: a drift beyond the
        tolerance with confidence is DRIFT, their noise never makes the verdict inconclusive
        (False: reported only, as for two calibrations by different methods, whose biases along
        the beam differ). ``strict`` makes them gate fully.
    confidence : float
        One-sided confidence of the verdict over every gating quantity and gantry position
        (:data:`DEFAULT_CONFIDENCE`), Sidak-corrected per look.

    Returns
    -------
    Comparison
        The verdict (:class:`CompareSummary`), the per-view drift, smoothed drift and shifts and
        the smoothed drift's standard errors.

    Raises
    ------
    CompareError
        A tolerance not positive, orbits without their nominal view for view, fewer than 2 usable
        baseline views, or no view of tonight's to compare.
    """
    from .calibrate import DEFAULT_MAX_FILLED_FRACTION, DEFAULT_MAX_GAP_DEG

    max_filled_fraction = DEFAULT_MAX_FILLED_FRACTION if max_filled_fraction is None else max_filled_fraction
    max_gap_deg = DEFAULT_MAX_GAP_DEG if max_gap_deg is None else max_gap_deg
    if not (tol_mm > 0 and tol_deg > 0):
        raise CompareError("tolerances must be positive")
    if not 0.5 <= confidence < 1:
        raise CompareError(f"the confidence must lie in [0.5, 1), got {confidence}")
    if len(base) != len(base_nominal) or len(tonight) != len(tonight_nominal):
        raise CompareError("each orbit needs its nominal orbit, view for view")
    rebased = not _same_panel(base.detector, tonight.detector)
    if rebased:  # the same physical geometry on the baseline's pixel grid (RTK parameters are in mm)
        tonight, tonight_nominal = Orbit(tonight.params, base.detector), Orbit(tonight_nominal.params, base.detector)
    bg = np.ones(len(base), bool) if base_good is None else np.asarray(base_good, bool)
    tg = np.ones(len(tonight), bool) if tonight_good is None else np.asarray(tonight_good, bool)
    if bg.sum() < 2:
        raise CompareError(f"the baseline has {int(bg.sum())} usable (unflagged) views; at least 2 are needed")
    gt_all = tonight_nominal.param("gantry")
    p_base, covered = _baseline_at(base, base_nominal, bg, gt_all)
    t_cov = _fill_cov(tonight_cov, len(tonight))
    b_cov = _fill_cov(base_cov, len(base))
    if _same_calibration(base, base_nominal, tonight, tonight_nominal):
        t_cov = b_cov = None  # one measurement twice: its errors cancel in the difference
    sel = covered & tg
    if sel.sum() < 1:
        raise CompareError("no view of tonight's calibration lies within the baseline's gantry arc"
                           if not covered.any() else "every overlapping view of tonight's calibration is flagged")
    views = np.flatnonzero(sel)
    b_orbit = Orbit(p_base[sel], base.detector)
    t_orbit = tonight[views]
    t_nom = tonight_nominal[views]
    grid = fov_grid(t_nom)
    t_raw = t_orbit
    t_img, alignment, qt_img = _align(t_orbit, b_orbit, grid, align)
    t_orbit, gauge = _align_parts(t_raw, t_img, qt_img, b_orbit, t_nom)
    if gauge is not None:
        alignment.parts = gauge["summary"]
    drift = _drift(t_orbit, b_orbit, t_nom)
    gdeg = np.degrees(gt_all[views])
    g = gt_all[views]
    smoothed = _smoothed(g, drift, smooth_deg)
    shift, s_pts = _reprojection_shift(t_img, b_orbit, grid)
    wb = interpolate_over_gantry(base_nominal.param("gantry")[bg], np.eye(int(bg.sum())), g)[0]
    t_sh, b_sh = _shared(tonight_shared, len(tonight), t_cov), _shared(base_shared, len(base), b_cov)
    err = _errors(t_raw, b_orbit, t_nom, grid, (qt_img, None if gauge is None else gauge["qt"]), gauge, g,
                  smooth_deg, drift, wb, None if t_cov is None else t_cov[views], None if b_cov is None else b_cov[bg],
                  tonight_correlated, base_correlated, None if t_sh is None else t_sh[views],
                  None if b_sh is None else b_sh[bg])
    names_gating = [q[0] for q in QUANTITIES if q[2] or strict]
    drift_only = () if strict or not along_beam else ALONG_BEAM
    looks = _looks(g, smooth_deg, len(names_gating))
    z = _z(confidence, looks)
    # a drift is also looked for in each gating quantity's orbit mean, and along the beam
    looks_drift = looks + len(names_gating) + _looks(g, smooth_deg, len(drift_only)) - len(g) + len(drift_only)
    z_drift = _z(confidence, looks_drift)
    checks = _drift_checks(shift, drift, smoothed, gdeg, err, z, z_drift, tol_mm=tol_mm, tol_deg=tol_deg,
                           strict=strict, drift_only=drift_only)
    for who, nom, good in (("tonight", tonight_nominal, tg), ("baseline", base_nominal, bg)):
        checks.extend(_coverage_checks(who, nom, good, max_filled_fraction, max_gap_deg))
    failed, verdict, inconclusive = _verdict(checks)
    summary = CompareSummary(
        passed=verdict == "pass",
        verdict=verdict,
        failed=failed,
        inconclusive=inconclusive,
        inconclusive_reason=_inconclusive_reason(checks, inconclusive) if verdict == "inconclusive" else None,
        confidence={"level": confidence, "looks": looks, "z": z, "correction": "Sidak",
                    "shared_errors": {"baseline": b_sh is not None, "tonight": t_sh is not None},
                    "looks_drift": looks_drift, "z_drift": z_drift,
                    "scales": [f"{smooth_deg:g} deg moving average", "the orbit's mean"],
                    "errors_from": err["source"], "views_correlated": {"baseline": bool(base_correlated),
                                                                       "tonight": bool(tonight_correlated)}},
        tolerances={"mm": tol_mm, "deg": tol_deg},
        smoothing_deg=smooth_deg,
        strict=strict,
        views_compared=int(len(views)),
        views_not_covered=int((~covered).sum()),
        views_flagged_tonight=int((covered & ~tg).sum()),
        views_flagged_baseline=int((~bg).sum()),
        views_not_measured_tonight=[int(i) for i in np.flatnonzero(~tg)],
        compared_on="the baseline's panel (tonight's is another)" if rebased else "the common panel",
        alignment=alignment,
        reprojection_shift_mm=_shift_summary(shift, s_pts, gdeg, grid),
        checks=checks,
    )
    return Comparison(summary, gdeg, views, drift, smoothed, shift, err["smoothed"], err["shift"])


# --------------------------------------------------------------------------------------------
# Uncertainty: standard errors of the drift, confidence bounds, verdicts
# --------------------------------------------------------------------------------------------

def covariances(std, corr) -> np.ndarray | None:
    """Per-view covariances of the RTK parameters from a flexmap's ``std`` and ``corr``.

    Parameters
    ----------
    std : array_like or None
        (N, 9) standard errors, mm and rad (:class:`cbctcal.io.FlexmapFile` in memory).
    corr : array_like or None
        (N, 9, 9) correlation matrices (None: uncorrelated).

    Returns
    -------
    numpy.ndarray or None
        (N, 9, 9) covariances, (mm, rad) squared, NaN where a view's were not computed; None when
        ``std`` is None.
    """
    if std is None:
        return None
    sd = np.asarray(std, float)
    c = np.tile(np.eye(9), (len(sd), 1, 1)) if corr is None else np.asarray(corr, float)
    return c * sd[:, :, None] * sd[:, None, :]


def _fill_cov(cov, n: int) -> np.ndarray | None:
    """``cov`` (N, 9, 9) with each view whose covariance is not finite replaced by the element-wise
    largest of the finite ones' diagonals (uncorrelated); None if none is finite."""
    if cov is None:
        return None
    cov = np.array(cov, float)
    if cov.shape != (n, 9, 9):
        raise CompareError(f"a covariance per view is (N, 9, 9) with N = {n}; got {cov.shape}")
    ok = np.isfinite(cov).all((1, 2))
    if not ok.any():
        return None
    if not ok.all():
        cov[~ok] = np.diag(np.max(np.diagonal(cov[ok], axis1=1, axis2=2), 0))
    return cov


def _shared(shared, n: int, cov) -> np.ndarray | None:
    """A calibration's shared-error factor (N, 9, R) checked, NaN rows (views without a covariance)
    set to zero (their filled covariance is then their own); None without it or without ``cov``."""
    if shared is None or cov is None:
        return None
    f = np.array(shared, float)
    if f.ndim != 3 or f.shape[:2] != (n, 9):
        raise CompareError(f"a shared-error factor is (N, 9, R) with N = {n}; got {f.shape}")
    f[~np.isfinite(f).all((1, 2))] = 0.0
    return f


def _evaluate(tp: np.ndarray, bp: np.ndarray, t_det, b_det, t_nom: Orbit, grid: np.ndarray, qts):
    """The per-view drift (M, Q) of :data:`QUANTITIES` and the FOV points' displacement (M, P, 2), mm at
    the isocentre, of tonight's raw parameters ``tp`` against the baseline's ``bp``; ``qts``: the
    frame changes ``(image, parts)`` applied to tonight's first (the displacement's, the drift's;
    None: none; parts None: the image's)."""
    qt_img, qt_parts = qts
    to = Orbit(tp, t_det)
    ti = to if qt_img is None else transform_orbit(to, *qt_img)
    tq = ti if qt_parts is None else transform_orbit(to, *qt_parts)
    bo = Orbit(bp, b_det)
    dr = _drift(tq, bo, t_nom)
    d_mm, mag = _displacement_mm(ti, bo, grid)
    return np.stack([dr[q[0]] for q in QUANTITIES], 1), d_mm * mag[:, None, None]


def _jacobians(tp, bp, t_det, b_det, t_nom: Orbit, grid, qts) -> dict:
    """Central-difference Jacobians of :func:`_evaluate` with respect to each view's own 9 RTK
    parameters, tonight's (``"t"``) and the baseline's (``"b"``), the frame changes held fixed:
    ``{which: (J (M, Q, 9), Jd (M, P, 2, 9))}``. All 36 perturbed orbits are evaluated at once, as
    one orbit of 36 M views."""
    m = len(tp)
    h = np.array([_STEP_RAD if n in ANGLE_PARAMS else _STEP_MM for n in PARAM_NAMES])
    steps = np.concatenate([np.diag(h), -np.diag(h)])  # (18, 9): +h_k, then -h_k
    z = np.zeros_like(steps)
    dt = np.concatenate([steps, z])[:, None, :]  # (36, 1, 9)
    db = np.concatenate([z, steps])[:, None, :]
    tp_all = (tp[None] + dt).reshape(-1, 9)
    bp_all = (bp[None] + db).reshape(-1, 9)
    nom_all = Orbit(np.tile(t_nom.params, (36, 1)), t_nom.detector)
    q, d = _evaluate(tp_all, bp_all, t_det, b_det, nom_all, grid, qts)
    q = q.reshape(36, m, -1)
    d = d.reshape(36, m, *d.shape[1:])
    out = {}
    for i, which in enumerate(("t", "b")):
        o = 18 * i
        jq = (q[o:o + 9] - q[o + 9:o + 18]) / (2 * h[:, None, None])
        jd = (d[o:o + 9] - d[o + 9:o + 18]) / (2 * h[:, None, None, None])
        out[which] = (np.moveaxis(jq, 0, -1), np.moveaxis(jd, 0, -1))
    return out


def _variance(a: np.ndarray, cov: np.ndarray, correlated: bool) -> np.ndarray:
    """Variance (K,) of ``y_m = sum_i a[:, m, i] . x_i``: the views' errors ``x_i`` (9,) with
    covariances ``cov`` (N, 9, 9), ``a`` (9, K, N). Independent views: the variances add; correlated
    ones (``correlated``): the standard errors add (the bound for any correlation)."""
    qf = np.maximum(np.einsum("kmi,ikl,lmi->mi", a, cov, a, optimize=True), 0.0)
    return np.sqrt(qf).sum(1) ** 2 if correlated else qf.sum(1)


def _sensitivity(smooth, w, jac: np.ndarray, coupling=None) -> np.ndarray:
    """``a`` (9, K, N) of :func:`_variance` for ``smooth @ (jac . (w @ x))``: the views' errors
    ``x`` (N, 9), mapped to the compared views by ``w`` (M, N; None: the identity, N = M), through
    each view's gradient ``jac`` (M, 9) and the smoothing ``smooth`` (K, M; dense without ``w``, a
    scipy sparse matrix or dense with it). ``coupling``: ``(B (K, 6), C (N, 6, 9))``, the part that
    reaches every view through the frame fitted to the data (:func:`_align_parts`): ``- B @ C x``."""
    if w is None:  # tonight's own views: a[k, m, i] = smooth[m, i] jac[i, k]
        a = np.asarray(smooth)[None] * jac.T[:, None, :]
    else:
        a = np.stack([np.asarray(smooth @ (jac[:, k, None] * w)) for k in range(9)])  # (9, K, N)
    if coupling is not None:
        b, c = coupling
        a = a - np.einsum("mj,njk->kmn", b, c, optimize=True)
    return a


def _errors(t_raw: Orbit, b_orbit: Orbit, t_nom: Orbit, grid: np.ndarray, qts, gauge, g: np.ndarray,
            smooth_deg: float, drift: dict, wb: np.ndarray, t_cov, b_cov, t_corr: bool, b_corr: bool,
            t_shared=None, b_shared=None) -> dict:
    """The standard errors of the smoothed drift (``smoothed``: name -> (M,)), of its orbit mean
    (``mean``: name -> float) and of the per-view reprojection shift (``shift`` (M,)), and where
    they came from (``source``).

    Propagated: both calibrations' covariances through numerical Jacobians of every quantity and
    the smoothing (the baseline's views through the interpolation ``wb``; views that share errors
    through their factor ``*_shared``, exactly, else by the bound of ``*_corr``), including what reaches
    every view through the parts' frame fitted to the source positions (``gauge``,
    :func:`_align_parts`). Empirical: each quantity's scatter about a moving average at least 3
    views wide, scaled to the per-view noise of the difference (``sum r^2 / ||I - S_e||_F^2``),
    then through the smoothing as independent views. The larger of the two is taken, view by view."""
    m = len(g)
    names = [q[0] for q in QUANTITIES]
    full = _periodic(g)
    smooth = _smoother(g, smooth_deg, full)
    mean_op = smooth.mean(0, keepdims=True)  # (1, M): the orbit mean of the smoothed curve
    smooth_sp = None
    prop_var = np.zeros((m, len(names)))
    mean_var = np.zeros(len(names))
    shift_var = np.zeros((m, grid.shape[0], 2))
    sources = []
    jac = None
    iu, iv = names.index("source_u"), names.index("source_v")
    for which, cov, w, corr, sh in (("t", t_cov, None, t_corr, t_shared), ("b", b_cov, wb, b_corr, b_shared)):
        if cov is None:
            continue
        own = cov if sh is None else cov - np.einsum("ikr,ilr->ikl", sh, sh)  # each view's own part

        def var(a, own=own, corr=corr, sh=sh):
            if sh is None:
                return _variance(a, cov, corr)
            return _variance(a, own, False) + np.sum(np.einsum("kmi,ikr->mr", a, sh, optimize=True) ** 2, 1)

        sources.append("tonight's covariances" if which == "t" else "the baseline's covariances")
        if jac is None:
            jac = _jacobians(t_raw.params, b_orbit.params, t_raw.detector, b_orbit.detector, t_nom, grid, qts)
        jq, jd = jac[which]
        if w is not None and smooth_sp is None:
            from scipy.sparse import csr_matrix

            smooth_sp = csr_matrix(smooth)  # a moving average: a band of the views in the window
        c = None
        if gauge is not None:  # d(frame) = -L (d source_u, d source_v) of each view: C (N, 6, 9)
            lu, lv = gauge["L"][:, :m], gauge["L"][:, m:]
            if w is None:
                c = lu.T[:, :, None] * jq[:, iu, None, :] + lv.T[:, :, None] * jq[:, iv, None, :]
            else:
                c = (np.einsum("jm,mk,mn->njk", lu, jq[:, iu, :], w, optimize=True)
                     + np.einsum("jm,mk,mn->njk", lv, jq[:, iv, :], w, optimize=True))
        for i in range(len(names)):
            cs = cm = None
            if c is not None:
                jg = gauge["Jg"][:, i, :]  # (M, 6): the quantity's response to the frame
                cs, cm = (smooth @ jg, c), (mean_op @ jg, c)
            prop_var[:, i] += var(_sensitivity(smooth if w is None else smooth_sp, w, jq[:, i, :], cs))
            mean_var[i] += var(_sensitivity(mean_op, w, jq[:, i, :], cm))[0]
        # the shift per view (not smoothed): each view's interpolated covariance (an upper bound
        # by Jensen's inequality where the baseline's views are correlated)
        cmv = cov if w is None else np.einsum("mi,ikl->mkl", w if corr else w ** 2, cov)
        shift_var += np.maximum(np.einsum("mpck,mkl,mpcl->mpc", jd, cmv, jd, optimize=True), 0.0)
    # the shift's error: |RMS(d + e) - RMS(d)| <= RMS(e), whose mean square is the points' mean variance
    shift_err = np.sqrt(shift_var.sum(2).mean(1))
    prop = np.sqrt(prop_var)
    prop_mean = np.sqrt(mean_var)
    emp = np.zeros((m, len(names)))
    emp_mean = np.zeros(len(names))
    if m >= 3:
        s_e = _smoother(g, max(smooth_deg, 3.0 * _step_deg(g)), full)
        r_op = np.eye(m) - s_e
        dof = float(np.sum(r_op ** 2))
        if dof > 0.5:
            x = np.stack([drift[n] for n in names], 1)
            sig2 = np.sum((r_op @ x) ** 2, 0) / dof  # (Q,) per-view noise variance of the difference
            emp = np.sqrt(np.sum(smooth ** 2, 1))[:, None] * np.sqrt(sig2)[None, :]
            emp_mean = np.sqrt(np.sum(mean_op ** 2)) * np.sqrt(sig2)
            sources.append("the scatter about the smoothed curve")
    sd = np.maximum(prop, emp)
    sd_mean = np.maximum(prop_mean, emp_mean)
    return {"smoothed": {n: sd[:, i] for i, n in enumerate(names)}, "shift": shift_err,
            "mean": {n: float(sd_mean[i]) for i, n in enumerate(names)},
            "propagated": {n: prop[:, i] for i, n in enumerate(names)},
            "empirical": {n: emp[:, i] for i, n in enumerate(names)},
            "source": sources}


def _looks(g: np.ndarray, smooth_deg: float, n_quantities: int) -> int:
    """How many independent looks a verdict takes: per gating quantity the arc over the smoothing
    window (the independent gantry positions after smoothing, at most the views), plus every
    view's reprojection shift (not smoothed)."""
    m = len(g)
    if m < 2:
        return n_quantities + 1
    full, _, arc = _coverage(g)
    arc_deg = 360.0 if full else np.degrees(arc)
    n_eff = int(min(m, max(1, np.ceil(arc_deg / max(smooth_deg, _step_deg(g), 1e-9)))))
    return int(n_quantities * n_eff + m)


def _z(confidence: float, looks: int) -> float:
    """The one-sided normal quantile of each look for ``confidence`` over ``looks`` (Sidak)."""
    from scipy.stats import norm

    alpha = -np.expm1(np.log(confidence) / max(looks, 1))  # 1 - confidence ** (1 / looks)
    return float(norm.isf(alpha))


def _judge(a: np.ndarray, sd: np.ndarray, tol: float, z: float, z_drift: float | None = None,
           mean: tuple[float, float] | None = None) -> tuple[str, float, float, int, str]:
    """Per view |drift| ``a`` with standard errors ``sd``: the state (pass / drift / inconclusive),
    the largest lower and upper confidence bounds, the view that decides and the scale that does.

    PASS: every view's upper bound (``z``) within ``tol``. DRIFT: a lower bound over it, at
    ``z_drift`` (default ``z``), of a view or of the orbit's mean ``mean`` = (|mean|, its error):
    the mean of the smoothed curve is never larger than its largest value, so a mean beyond the
    tolerance with confidence is a drift beyond it somewhere."""
    zd = z if z_drift is None else z_drift
    lo, hi = a - zd * sd, a + z * sd
    lo_m = -np.inf if mean is None else mean[0] - zd * mean[1]
    if lo_m > max(lo.max(), tol):
        return "drift", float(lo_m), float(hi.max()), int(np.argmax(a)), "orbit mean"
    if lo.max() > tol:
        return "drift", float(lo.max()), float(hi.max()), int(np.argmax(lo)), "per view"
    low = float(max(lo.max(), lo_m))
    if hi.max() <= tol:
        return "pass", low, float(hi.max()), int(np.argmax(hi)), "per view"
    return "inconclusive", low, float(hi.max()), int(np.argmax(hi)), "per view"


def _baseline_at(base: Orbit, base_nominal: Orbit, bg: np.ndarray, gt_all: np.ndarray):
    """The baseline's parameters at tonight's nominal angles ``gt_all`` (rad): its measured views'
    (``bg``) deviation from nominal and their nominal parameters, interpolated over gantry angle.
    Returns ``(params (M, 9), covered (M,) bool)``."""
    gb = base_nominal.param("gantry")[bg]
    dev = base.params[bg] - base_nominal.params[bg]
    for n in ANGLE_PARAMS:
        k = PARAM_NAMES.index(n)
        dev[:, k] = wrap_angle(dev[:, k])
    nom_b = base_nominal.params[bg].copy()
    vals, covered = interpolate_over_gantry(gb, np.concatenate([dev, nom_b], 1), gt_all)
    gidx = PARAM_NAMES.index("gantry")
    p_base = vals[:, 9:] + vals[:, :9]
    p_base[:, gidx] = gt_all + vals[:, gidx]
    return p_base, covered


def _align(t_orbit: Orbit, b_orbit: Orbit, grid: np.ndarray, align: bool) -> tuple[Orbit, CompareAlignment]:
    """Tonight's orbit rigidly aligned to the baseline on the FOV points ``grid`` (if ``align`` and
    at least 2 views), the summary's ``alignment`` entry and the transform ``(q, t)`` (None if none)."""
    alignment = CompareAlignment(applied=bool(align))
    qt = None
    if align and len(t_orbit) >= 2:
        q, t, rms = align_rigid(t_orbit, b_orbit, grid)
        t_orbit = transform_orbit(t_orbit, q, t)
        qt = (q, t)
        alignment.rotation_deg = float(rotation_angle_deg(q))
        alignment.translation_mm = [float(x) for x in t]
        alignment.residual_rms_px = rms
    elif align:
        alignment.applied = False
        alignment.note = "one view only: no alignment"
    return t_orbit, alignment, qt


def _rigid_steps(orbit: Orbit, h_rad: float = 1e-6, h_mm: float = 1e-3):
    """The 12 orbits of a small rigid motion about ``orbit`` (rotation vector x, y, z then
    translation x, y, z, each +h then -h), as one orbit of 12 M views, and the steps (6,)."""
    h = np.array([h_rad] * 3 + [h_mm] * 3)
    out = []
    for sign in (1.0, -1.0):
        for j in range(6):
            x = np.zeros(6)
            x[j] = sign * h[j]
            out.append(transform_orbit(orbit, rotation_from_vector(x[:3]), x[3:]).params)
    return Orbit(np.concatenate(out), orbit.detector), h


def source_frame(orbit: Orbit, reference: Orbit, nominal: Orbit) -> tuple[Orbit, tuple | None]:
    """An orbit expressed in the frame in which its source positions, lateral and axial, best match
    a reference's (least squares over the views): the frame compare judges the machine's parts in
    (:func:`_align_parts`); against its own nominal orbit, a calibration's geometry with the
    phantom's placement taken out (the history's per-orbit summaries).

    Parameters
    ----------
    orbit : Orbit
        The calibrated orbit (the phantom's frame).
    reference : Orbit
        The orbit its sources are matched to, view for view (e.g. its nominal orbit).
    nominal : Orbit
        The nominal orbit, view for view (each view's frame: u lateral, v axial).

    Returns
    -------
    Orbit
        ``orbit`` in that frame (``orbit`` itself when the sources do not fix the frame: fewer
        than 3 views, an arc too short).
    tuple or None
        The frame change ``(Q, t)`` with ``x_new = Q x + t`` (None: not fixed).
    """
    aligned, gauge = _align_parts(orbit, orbit, (np.eye(3), np.zeros(3)), reference, nominal, linearise=False)
    return aligned, None if gauge is None else gauge["qt"]


def _align_parts(t_raw: Orbit, t_img: Orbit, qt_img, b_orbit: Orbit, t_nom: Orbit, *, linearise: bool = True):
    """The machine's parts compared in the source orbit's own frame: the rigid motion (from
    tonight's raw orbit) that makes tonight's source positions, lateral and axial, agree with the
    baseline's in the least-squares sense (Gauss-Newton from the image alignment ``qt_img``).

    A rigid motion of the phantom is not drift; which rigid motion is a choice of frame. The image
    alignment (:func:`_align`) takes the one that best explains the FOV points' reprojection: a
    constant axial shift of the panel is then mostly taken for the phantom's (it moves every
    projection alike), and split between source and panel. Fixing the frame on the source's orbit
    (its centre, axis and the gantry angle's zero, as Cho et al. define the geometry) keeps the
    panel's constant offsets on the panel. A constant lateral or axial offset of the source itself
    is, between two scans of a placed phantom, that frame: it reads as the panel's offset relative
    to the source (axial: the same size; lateral: ODD / SID of it and a rotation about the axis).

    Returns ``(tonight in that frame, gauge)``: gauge None without the image alignment (``align``
    False, one view) or when the source positions do not fix the frame (fewer than 3 views, an arc
    too short); else ``{"qt": (Q, t) from the raw orbit, "Jg": (M, Q, 6) the quantities' response
    to a further rigid motion, "L": (6, 2M) the frame's response to the sources' (u then v)
    differences, "summary": the summary's entry}`` (``Jg`` and ``L`` only with ``linearise``: what
    the errors need)."""
    if qt_img is None or len(t_raw) < 3:
        return t_img, None
    names = [q[0] for q in QUANTITIES]
    iu, iv = names.index("source_u"), names.index("source_v")
    m = len(t_raw)
    q_tot, t_tot = qt_img
    cur = t_img
    nom12 = Orbit(np.tile(t_nom.params, (12, 1)), t_nom.detector)
    b12 = Orbit(np.tile(b_orbit.params, (12, 1)), b_orbit.detector)

    def quantities(o, bo, nom):
        d = _drift(o, bo, nom)
        return np.stack([d[n] for n in names], 1)

    def frame_jacobian(o):  # the quantities' response to a further rigid motion (M, Q, 6), the sources' (2M, 6)
        steps, h = _rigid_steps(o)
        qq = quantities(steps, b12, nom12).reshape(12, m, -1)
        jg = np.moveaxis((qq[:6] - qq[6:]) / (2 * h[:, None, None]), 0, -1)
        return jg, np.concatenate([jg[:, iu, :], jg[:, iv, :]])

    for _ in range(4):
        _, a = frame_jacobian(cur)
        q0 = quantities(cur, b_orbit, t_nom)
        r = np.concatenate([q0[:, iu], q0[:, iv]])
        sv = np.linalg.svd(a * np.array([1e-3] * 3 + [1.0] * 3), compute_uv=False)  # 1 mrad ~ 1 mm
        if sv[-1] <= 1e-6 * sv[0]:
            return t_img, None  # the sources do not fix every direction of the frame
        x = -np.linalg.lstsq(a, r, rcond=None)[0]
        dq = rotation_from_vector(x[:3])
        q_tot, t_tot = dq @ q_tot, dq @ t_tot + x[3:]
        cur = transform_orbit(t_raw, q_tot, t_tot)
        if np.all(np.abs(x) < np.array([1e-9] * 3 + [1e-6] * 3)):
            break
    rot = float(rotation_angle_deg(q_tot))
    summary = {"by": "the source's positions, lateral and axial (the source orbit's frame)", "rotation_deg": rot,
               "translation_mm": [float(v) for v in t_tot]}
    if not linearise:
        return cur, {"qt": (q_tot, t_tot), "summary": summary}
    jg, a = frame_jacobian(cur)
    return cur, {"qt": (q_tot, t_tot), "Jg": jg, "L": np.linalg.pinv(a), "summary": summary}


def _drift(t_orbit: Orbit, b_orbit: Orbit, t_nom: Orbit) -> dict[str, np.ndarray]:
    """Tonight minus baseline per view for every name of :data:`QUANTITIES` (mm / deg): the
    positions and rotations in the view's own frame, the piercing points in detector mm and the
    RTK parameters."""
    drift: dict[str, np.ndarray] = {}
    ph = phys_difference(physical_local(t_orbit, t_nom), physical_local(b_orbit, t_nom))
    for i, name in enumerate(("source_u", "source_v", "source_w", "detector_u", "detector_v", "detector_w",
                              "eta", "theta", "phi", "gantry")):
        drift[name] = np.degrees(ph[:, i]) if i >= 6 else ph[:, i]
    pt, td = t_orbit.piercing_points(), t_orbit.detector  # piercing points (px) -> detector mm
    pb, bd = b_orbit.piercing_points(), b_orbit.detector
    drift["piercing_u"] = (td.origin_u + pt[:, 0] * td.pitch_u) - (bd.origin_u + pb[:, 0] * bd.pitch_u)
    drift["piercing_v"] = (td.origin_v + pt[:, 1] * td.pitch_v) - (bd.origin_v + pb[:, 1] * bd.pitch_v)
    dp = t_orbit.params - b_orbit.params
    for i, n in enumerate(PARAM_NAMES):
        drift[f"rtk_{n}"] = np.degrees(wrap_angle(dp[:, i])) if n in ANGLE_PARAMS else dp[:, i]
    return drift


def _periodic(g: np.ndarray) -> bool:
    """Whether the compared views' smoothing wraps around: more than 2 views covering the circle."""
    return _coverage(g)[0] if len(g) > 2 else False


def _step_deg(g: np.ndarray) -> float:
    """The compared views' median gantry step, deg (at least 2 views)."""
    return np.degrees(np.median(np.abs(np.diff(np.sort(g)))))


def _smoothed(g: np.ndarray, drift: dict, smooth_deg: float) -> dict[str, np.ndarray]:
    """Each drift's moving average over the compared views' gantry angles ``g`` (rad), periodic
    when they cover the circle."""
    names = [q[0] for q in QUANTITIES]
    stacked = np.stack([drift[n] for n in names], 1)
    sm = moving_average(g, stacked, smooth_deg, _periodic(g))
    return {n: sm[:, i] for i, n in enumerate(names)}


def _displacement_mm(t_orbit: Orbit, b_orbit: Orbit, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The FOV points' displacement tonight against the baseline on the baseline's panel, mm
    (M, P, 2), and the baseline's magnification to the isocentre (M,) (SID / SDD)."""
    d = t_orbit.project(grid) - b_orbit.project(grid)
    d_mm = np.stack([d[..., 0] * b_orbit.detector.pitch_u, d[..., 1] * b_orbit.detector.pitch_v], -1)
    return d_mm, b_orbit.param("sid") / b_orbit.param("sdd")


def _reprojection_shift(t_orbit: Orbit, b_orbit: Orbit, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reprojection shift of the held-out FOV points, mm at the isocentre: ``(shift (M,), s_pts (M, P))``,
    the per-view RMS over the points and each point's shift."""
    d_mm, mag = _displacement_mm(t_orbit, b_orbit, grid)
    s_pts = np.linalg.norm(d_mm, axis=-1) * mag[:, None]  # (M, P)
    shift = np.sqrt(np.mean(s_pts ** 2, axis=1))
    return shift, s_pts


def _drift_checks(shift: np.ndarray, drift: dict, smoothed: dict, gdeg: np.ndarray, err: dict, z: float,
                  z_drift: float, *, tol_mm: float, tol_deg: float, strict: bool,
                  drift_only: tuple = ()) -> list[Check]:
    """The reprojection-shift check, then one check per quantity on its smoothed drift, each judged
    with its standard error (``err``, :func:`_errors`) at ``z`` standard errors for a pass and
    ``z_drift`` for a drift (:func:`_judge`; a quantity's orbit mean is a second look for a drift):
    ``value`` the largest |drift| (as before), ``error`` its standard error, ``lower`` / ``upper``
    the largest confidence bounds, ``verdict`` pass / drift / inconclusive, ``decided_by`` per view
    or orbit mean, ``orbit_mean`` / ``orbit_mean_error`` the orbit mean of the smoothed drift,
    ``judged_for_drift`` on the quantities ``drift_only`` (not gating, but a drift of theirs is
    DRIFT), ``passed`` True only for a pass."""
    checks = []
    state, lo, hi, iv, _ = _judge(shift, err["shift"], tol_mm, z, z_drift)
    iw = int(np.argmax(shift))
    checks.append(Check("compare", "reprojection_shift", float(shift[iw]), "mm", tol_mm, state == "pass",
                        details=DriftDetails(at_gantry_deg=float(gdeg[iw]),
                                             statistic="max over views of the RMS over FOV points, at the isocentre",
                                             error=float(err["shift"][iw]), verdict=state, lower=lo, upper=hi,
                                             decided_at_gantry_deg=float(gdeg[iv]))))
    for name, units, gate in QUANTITIES:
        tol = tol_deg if units == "deg" else tol_mm
        a = np.abs(smoothed[name])
        sd = err["smoothed"][name]
        i = int(np.argmax(a))
        mean, mean_err = float(np.mean(smoothed[name])), err["mean"][name]
        state, lo, hi, iv, by = _judge(a, sd, tol, z, z_drift, (abs(mean), mean_err))
        checks.append(Check("compare", name, float(a[i]), units, tol, state == "pass", bool(gate or strict),
                            details=DriftDetails(at_gantry_deg=float(gdeg[i]),
                                                 raw_max=float(np.max(np.abs(drift[name]))),
                                                 mean=float(np.mean(drift[name])), error=float(sd[i]), verdict=state,
                                                 lower=lo, upper=hi, decided_at_gantry_deg=float(gdeg[iv]),
                                                 decided_by=by, orbit_mean=mean, orbit_mean_error=mean_err,
                                                 error_propagated=float(err["propagated"][name][i]),
                                                 error_empirical=float(err["empirical"][name][i]),
                                                 judged_for_drift=True if name in drift_only else None)))
    return checks


def _coverage_checks(who: str, nom: Orbit, good: np.ndarray, max_filled_fraction: float,
                     max_gap_deg: float) -> list[Check]:
    """The two gating coverage checks of one flexmap (``who``: tonight / baseline): the share of
    views filled from neighbours and the widest arc without a measured view."""
    from .calibrate import coverage, coverage_within

    cov = coverage(nom, good, max_filled_fraction=max_filled_fraction, max_gap_deg=max_gap_deg)
    filled_ok, gap_ok = coverage_within(cov)
    at = cov["largest_gap_between_deg"]
    first = float(np.degrees(nom.param("gantry")[cov["filled_views"][0]]) % 360) if cov["filled_views"] else float("nan")
    return [Check("compare", f"filled_views_{who}", 100 * cov["filled_fraction"], "%",
                  100 * max_filled_fraction, filled_ok,
                  details=CoverageDetails(first, cov["filled_views"],
                                          f"views filled from neighbours (not measured, not compared) in the "
                                          f"{who} flexmap")),
            Check("compare", f"largest_gap_{who}", cov["largest_gap_deg"], "deg", max_gap_deg,
                  gap_ok,
                  details=CoverageDetails(float(at[0]) if at else float("nan"),
                                          statistic=f"widest gantry arc without a measured view in the {who} "
                                                    "flexmap"))]


def _verdict(checks: list[Check]) -> tuple[list[str], str, list[str]]:
    """The gating checks found over their tolerance (drift) or failing coverage, the verdict (drift,
    incomplete when only coverage failed, inconclusive, pass) and the gating checks not judged."""
    judged = [c for c in checks if isinstance(c.details, DriftDetails)]
    drift = [c.name for c in judged
             if (c.decides_verdict or c.details.judged_for_drift) and c.details.verdict == "drift"]
    cover = [c.name for c in checks if c.decides_verdict and not isinstance(c.details, DriftDetails) and not c.passed]
    unsure = [c.name for c in judged if c.decides_verdict and c.details.verdict == "inconclusive"]
    failed = drift + cover
    verdict = "drift" if drift else "incomplete" if cover else "inconclusive" if unsure else "pass"
    return failed, verdict, unsure


def _inconclusive_reason(checks: list[Check], names: list[str]) -> str:
    """The line an inconclusive verdict prints: the noisiest undecided check against its tolerance,
    and what to do."""
    by = {c.name: c for c in checks}
    worst = max(names, key=lambda n: (by[n].details.upper - by[n].details.lower) / by[n].tolerance)
    c = by[worst]
    half = (c.details.upper - c.details.lower) / 2
    return (f"inconclusive: the calibrations' noise ({worst} +/- {half:.3g} {c.units} at the stated confidence) "
            f"is too large to judge a tolerance of {c.tolerance:g} {c.units}; scan with more dose (I0), "
            "calibrate both with --method smooth, or use more views")


def _shift_summary(shift: np.ndarray, s_pts: np.ndarray, gdeg: np.ndarray, grid: np.ndarray) -> dict:
    """The summary's ``reprojection_shift_mm`` entry."""
    iw = int(np.argmax(shift))
    return {"max": float(shift.max()), "rms": float(np.sqrt(np.mean(shift ** 2))),
            "worst_point_max": float(s_pts.max()), "at_gantry_deg": float(gdeg[iw]),
            "points": int(grid.shape[0])}


def compare_flexmaps(baseline, tonight, **kw) -> Comparison:
    """Read two ``cbctcal-flexmap`` files and compare them (see :func:`compare_orbits`).

    Parameters
    ----------
    baseline, tonight : str or Path
        The two flexmap files.
    **kw
        Keywords of :func:`compare_orbits` (``tol_mm``, ``tol_deg``, ``smooth_deg``, ...).

    Returns
    -------
    Comparison

    Raises
    ------
    FormatError
        A file that is not a readable flexmap (:func:`cbctcal.io.read_flexmap`).
    CompareError
        As :func:`compare_orbits`.
    """
    from .io import read_flexmap

    return compare_flexmap_files(read_flexmap(baseline), read_flexmap(tonight), baseline, tonight, **kw)


def compare_flexmap_files(b, t, baseline, tonight, **kw) -> Comparison:
    """Compare two flexmaps already read (:class:`cbctcal.io.FlexmapFile`), ``baseline`` and
    ``tonight`` being their paths (for the summary); see :func:`compare_flexmaps`.

    Parameters
    ----------
    b, t : FlexmapFile
        The baseline's and tonight's flexmaps, read.
    baseline, tonight : str or Path
        Their paths.
    **kw
        Keywords of :func:`compare_orbits`.

    Returns
    -------
    Comparison
        With the files' provenance in its summary (``baseline``, ``tonight``) and a ``note`` when
        their panels differ.

    Raises
    ------
    CompareError
        As :func:`compare_orbits`.
    """
    bd, td = b.orbit.detector, t.orbit.detector
    if not _same_panel(bd, td):
        note = (f"detectors differ ({bd.n_u} x {bd.n_v} at {bd.pitch_u:g} mm vs {td.n_u} x {td.n_v} at {td.pitch_u:g} mm): "
                "compared in mm, tonight's geometry expressed on the baseline's panel")
    else:
        note = None
    kw.setdefault("base_cov", covariances(b.std, b.corr))
    kw.setdefault("tonight_cov", covariances(t.std, t.corr))
    kw.setdefault("base_correlated", _views_correlated(b))
    kw.setdefault("tonight_correlated", _views_correlated(t))
    kw.setdefault("base_shared", b.shared_error)
    kw.setdefault("tonight_shared", t.shared_error)
    if b.method != t.method and kw.get("along_beam", True):
        kw["along_beam"] = False
        extra = (f"calibrated by different methods ({b.method}, {t.method}): the positions along the beam "
                 "(whose biases differ by method) are reported, not judged")
        note = f"{note}; {extra}" if note else extra
    c = compare_orbits(b.orbit, b.nominal, t.orbit, t.nominal, base_good=measured_views(b),
                       tonight_good=measured_views(t), **kw)
    c.summary.baseline, c.summary.tonight = ({"file": str(path), "created": fm.provenance.get("created"),
                                              "method": fm.method, "views": len(fm.orbit),
                                              "command": fm.provenance.get("command"),
                                              "cbctcal_version": fm.provenance.get("cbctcal_version")}
                                             for fm, path in ((b, baseline), (t, tonight)))
    if note:
        c.summary.note = note
    return c


def _same_calibration(base: Orbit, base_nominal: Orbit, tonight: Orbit, tonight_nominal: Orbit) -> bool:
    """Whether the two orbits are one calibration twice (the same parameters and nominal, view for
    view, on one panel's mm): then the difference carries no noise at all."""
    return (len(base) == len(tonight) and np.array_equal(base.params, tonight.params)
            and np.array_equal(base_nominal.params, tonight_nominal.params))


def _views_correlated(fm) -> bool:
    """Whether a flexmap's views share their errors: ``smooth`` (a Fourier fit over all views) or a
    phantom refined jointly with the views; per-view fits (refine, dlt, cho, single-bb) are independent
    (the method's record, :data:`cbctcal.calib.methods.METHODS_BY_NAME`, says whether it smooths)."""
    from .calib.methods import METHODS_BY_NAME

    rec = METHODS_BY_NAME.get(fm.method)
    return (rec is not None and rec.smoothing) or getattr(fm, "measured_phantom", None) is not None


def _same_panel(a, b) -> bool:
    """Whether two detectors have the same pixel grid (size, pitch and origin)."""
    return ((a.n_u, a.n_v) == (b.n_u, b.n_v) and np.allclose([a.pitch_u, a.pitch_v], [b.pitch_u, b.pitch_v], rtol=1e-9)
            and np.allclose([a.origin_u, a.origin_v], [b.origin_u, b.origin_v], rtol=0, atol=1e-6))


def write_drift_table(path, c: Comparison, *, force: bool = False) -> None:
    """Per-view drift as CSV: view, gantry, reprojection shift, then raw and smoothed drift per quantity
    and the smoothed drift's standard errors.

    Parameters
    ----------
    path : str or Path
        The CSV file, written atomically.
    c : Comparison
        The comparison.
    force : bool
        Whether an existing file may be replaced.

    Raises
    ------
    FormatError
        The file exists without ``force``, or cannot be written (:func:`cbctcal.io.atomic_outputs`).
    """
    import csv

    from .io import atomic_outputs

    names = [q[0] for q in QUANTITIES]
    units = {q[0]: q[1] for q in QUANTITIES}
    with atomic_outputs([path], force) as (tmp,):
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["view", "nominal_gantry_deg", "reprojection_shift_mm"]
                       + [f"{n}_{units[n]}" for n in names] + [f"{n}_smoothed_{units[n]}" for n in names]
                       + ([f"{n}_smoothed_error_{units[n]}" for n in names] if c.smoothed_err else []))
            for i in range(len(c.views)):
                w.writerow([int(c.views[i]), f"{c.gantry_deg[i]:.6f}", f"{c.shift_mm[i]:.6g}"]
                           + [f"{c.drift[n][i]:.6g}" for n in names] + [f"{c.smoothed[n][i]:.6g}" for n in names]
                           + ([f"{c.smoothed_err[n][i]:.6g}" for n in names] if c.smoothed_err else []))
