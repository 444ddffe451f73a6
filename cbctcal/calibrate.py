"""``cbctcal calibrate``: labelled BB positions -> the 9-DOF geometry of every view (the flexmap).

Library entry point :func:`calibrate`; the methods live in :mod:`cbctcal.calib` and are described,
with their derivations and sources, in ``docs/CALIBRATE.md``.

Units: parameters in RTK order (:data:`cbctcal.geometry.PARAM_NAMES`), mm and radians; residuals
in pixels. The calibrated orbit is expressed in the calibration frame: the fixed frame as implied
by the phantom's placement (its pose in the BB file). The orbit summary gives the rotation axis and
isocentre in that frame and the phantom's pose relative to them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .calib.common import (BAD_FLAGS, FLAG_FAILED, FLAG_FALLBACK, FLAG_FILLED, FLAG_MISSING_BBS, FLAG_RESIDUAL,
                           FLAG_STEP, FLAG_TOO_FEW, FLAG_DEVIATES, Observations, ViewFits, check_observations,
                           physical_solution,
                           fill_from_neighbours, flag_words, residual_stats, unwrap_gantry)
from .calib.methods import METHOD_RECORDS, METHODS_BY_NAME
from .views import view_ranges
from .camera.rule import CalibrationError
from .geometry import Orbit
from .rotations import rotation_angle_deg
from .io.flexmap import (Accuracy, CalibrationDetails, Coverage, OrbitCheck, OrbitSummary, PhantomBBs,
                         PhantomRefinement, SubpixelBias)
from .measured import MeasuredPhantom
from .results import Result, rfield
from .phantom import DEFAULT_FABRICATION_TOLERANCE_MM

#: The calibration methods (docs/CALIBRATE.md; their records: :data:`cbctcal.calib.methods.METHOD_RECORDS`);
#: the first, ``refine``, is the default.
METHODS = tuple(m.name for m in METHOD_RECORDS)
DEFAULT_METHOD = METHODS[0]
#: ``--refine-phantom``'s modes (:func:`phantom_refinement`): measure the phantom always, or only
#: when the data refute its drawing.
PHANTOM_REFINEMENTS = ("always", "auto")

#: Policy on views filled from neighbours (docs/CALIBRATE.md, "Filled views"): a calibration is
#: incomplete (``calibrate`` exits 1) when more than this fraction of its views ...
DEFAULT_MAX_FILLED_FRACTION = 0.05
#: ... or a gantry arc wider than this (deg) without a measured view, was filled.
DEFAULT_MAX_GAP_DEG = 10.0

#: Physical bounds of the measured orbit against the nominal one (:func:`orbit_agreement`): how far
#: the turn between two measured views may differ from the nominal turn, deg. A flexing C-arm tilts
#: its panel up to ~3 deg (Daly et al. 2008), so two views up to ~6 deg plus calibration noise.
ORBIT_GANTRY_TOL_DEG = 10.0
#: ... and the source's and the panel's distances from the nominal ones: this many mm or this
#: fraction of the nominal distance, whichever is larger (flex moves them by up to ~16 mm, Daly et
#: al. 2008; a 12-view calibration's along-beam noise is a few mm).
ORBIT_DISTANCE_TOL_MM = 50.0
ORBIT_DISTANCE_TOL_FRACTION = 0.05


@dataclass
class HeadlineSubpixel(Result):
    """What the headline shows of the sub-pixel phase bias (:class:`cbctcal.io.flexmap.SubpixelBias`):
    whether it was applied and, when so, the correction's RMS and the median sigma before and after, px."""

    applied: bool | None = rfield(None, omit="none")
    correction_rms_px: float | None = rfield(None, omit="none")
    sigma_median_before_px: float | None = rfield(None, omit="none")
    sigma_median_after_px: float | None = rfield(None, omit="none")

    @classmethod
    def of(cls, b: SubpixelBias | None) -> "HeadlineSubpixel | None":
        """The headline's part of ``b``.

        Parameters
        ----------
        b : SubpixelBias or None
            The details' ``subpixel_bias``.

        Returns
        -------
        HeadlineSubpixel or None
            None for no ``b``.
        """
        if b is None:
            return None
        return cls(b.applied, b.correction_rms_px, b.sigma_median_before_px, b.sigma_median_after_px)


@dataclass
class HeadlineDrawingTest(Result):
    """What the headline shows of the drawing test (:class:`cbctcal.io.flexmap.DrawingTest`)."""

    chi2: float | None = rfield(None, omit="none")
    dof: int | None = rfield(None, omit="none")
    p_value: float | None = rfield(None, omit="none")


@dataclass
class HeadlineRefinement(Result):
    """What the headline shows of ``--refine-phantom``'s report (:class:`cbctcal.io.flexmap.PhantomRefinement`):
    the decision and why, the prior, the gauge, the measured BBs' shift and standard error, the
    observations, BBs and views that do not fit, the BBs unseen, the warnings and the drawing test."""

    decision: str | None = rfield(None, omit="none")
    why: str | None = rfield(None, omit="none")
    fabrication_tolerance_mm: float | None = None
    prior_width_mm: float | None = None
    scatter_mm: float | None = rfield(None, omit="none")
    gauge: dict | None = rfield(None, omit="none")
    bb_shift_rms_mm: float | None = rfield(None, omit="none")
    bb_std_median_mm: float | None = rfield(None, omit="none")
    excluded_observations: int | None = rfield(None, omit="none")
    bbs_not_fitting: list | None = rfield(None, omit="none")
    views_not_fitting: list | None = rfield(None, omit="none")
    bbs_unseen: list | None = rfield(None, omit="none")
    warnings: list | None = rfield(None, omit="none")
    drawing_test: HeadlineDrawingTest | None = rfield(None, omit="none")

    @classmethod
    def of(cls, r: PhantomRefinement | None) -> "HeadlineRefinement | None":
        """The headline's part of ``r``.

        Parameters
        ----------
        r : PhantomRefinement or None
            The details' ``phantom_refinement``.

        Returns
        -------
        HeadlineRefinement or None
            None for no ``r``.
        """
        if r is None:
            return None
        t = r.drawing_test
        return cls(r.decision, r.why, r.fabrication_tolerance_mm, r.prior_width_mm, r.scatter_mm, r.gauge,
                   r.bb_shift_rms_mm, r.bb_std_median_mm, r.excluded_observations, r.bbs_not_fitting,
                   r.views_not_fitting, r.bbs_unseen, r.warnings,
                   None if t is None else HeadlineDrawingTest(t.chi2, t.dof, t.p_value))


@dataclass
class HeadlineOrbitCheck(Result):
    """What the headline shows of the orbit check (:class:`cbctcal.io.flexmap.OrbitCheck`): whether the
    measured orbit agrees with the nominal one, why not, the views that disagree and the largest
    differences (null where not checked)."""

    agrees: bool | None = rfield(None, omit="none")
    why: str | None = rfield(None, omit="none")
    views: list | None = rfield(None, omit="none")
    max_gantry_deg: float | None = None
    max_sdd_mm: float | None = None
    max_source_distance_mm: float | None = None
    max_panel_distance_mm: float | None = None

    @classmethod
    def of(cls, c: OrbitCheck | None) -> "HeadlineOrbitCheck | None":
        """The headline's part of ``c``.

        Parameters
        ----------
        c : OrbitCheck or None
            The details' ``orbit_check``.

        Returns
        -------
        HeadlineOrbitCheck or None
            None for no ``c``.
        """
        if c is None:
            return None
        return cls(c.agrees, c.why, c.views, c.max_gantry_deg, c.max_sdd_mm, c.max_source_distance_mm,
                   c.max_panel_distance_mm)


@dataclass
class Headline(Result):
    """What ``cbctcal calibrate`` reports of a calibration (:meth:`CalibrationResult.headline`;
    ``--json`` prints :meth:`to_dict`: the method details in place of ``method_details``, the
    optional parts only when present). Residuals over the good views, px; distances mm."""

    method: str
    views: int
    views_good: int
    views_flagged: int
    complete: bool
    views_filled: int
    filled_views: str
    largest_gap_deg: float
    residual_rms_px: float
    residual_max_px: float
    mean_sid_mm: float
    mean_sdd_mm: float
    isocentre_mm: list
    rotation_axis_direction: list
    #: method-specific details the method reported (``order``, ``steps_at_views``,
    #: ``deviating_views``, ``bb``, ``refine_starts``), by name
    method_details: dict = rfield(default_factory=dict, flatten=True)
    flag_counts: dict = field(default_factory=dict)
    subpixel_bias: HeadlineSubpixel | None = rfield(None, omit="none")
    phantom_refinement: HeadlineRefinement | None = rfield(None, omit="none")
    vs_truth: dict | None = rfield(None, omit="none")
    phantom_bbs_vs_truth_rms_mm: dict | None = rfield(None, omit="none")
    #: the measured orbit against the nominal one (:func:`orbit_agreement`), when
    #: :func:`calibrate_file` checked it: ``agrees``, ``why``, ``views`` and the largest differences
    orbit_check: HeadlineOrbitCheck | None = rfield(None, omit="none")


@dataclass
class CalibrationResult:
    """Output of :func:`calibrate`.

    orbit : the calibrated orbit (every view; flagged views filled from neighbours: an estimate,
        never a measurement; :meth:`coverage` says how much of the orbit that is).
    fits : per-view parameters, standard errors (mm, rad), correlations, residuals (px), flags.
    summary : orbit summary (:class:`cbctcal.io.flexmap.OrbitSummary`, from
        :func:`cbctcal.calib.orbit.orbit_summary`).
    per_view : per-view orbit-summary arrays (deviations from the fitted circles, piercing points).
    accuracy : errors against the truth when the input carried one (:class:`cbctcal.io.flexmap.Accuracy`; else None).
    details : what the method reported beside the orbit (:class:`cbctcal.io.flexmap.CalibrationDetails`).
    """

    method: str
    orbit: Orbit
    nominal: Orbit
    fits: ViewFits
    summary: OrbitSummary
    per_view: dict
    accuracy: Accuracy | None = None
    details: CalibrationDetails = field(default_factory=CalibrationDetails)
    phantom_measured: MeasuredPhantom | None = None

    def coverage(self, max_filled_fraction: float = DEFAULT_MAX_FILLED_FRACTION,
                 max_gap_deg: float = DEFAULT_MAX_GAP_DEG) -> Coverage:
        """Which views were filled from neighbours and whether that leaves the calibration complete
        (:func:`coverage`); ``details.coverage`` when :func:`calibrate_file` set it.

        Parameters
        ----------
        max_filled_fraction : float
            Fraction of the views that may be filled (:data:`DEFAULT_MAX_FILLED_FRACTION`).
        max_gap_deg : float
            Widest gantry arc without a measured view, deg (:data:`DEFAULT_MAX_GAP_DEG`).

        Returns
        -------
        Coverage
            :func:`coverage`'s result, typed.
        """
        c = self.details.coverage
        if c is not None and c.max_filled_fraction == max_filled_fraction and c.max_gap_deg == max_gap_deg:
            return c
        return Coverage.from_dict(coverage(self.nominal, (self.fits.flags & FLAG_FILLED) == 0,
                                           max_filled_fraction=max_filled_fraction, max_gap_deg=max_gap_deg))

    def _complete(self, cov: Coverage) -> bool:
        """Whether the calibration is complete, from the coverage ``cov`` already at hand: False when too
        many views, or too wide an arc, were filled from neighbours (:meth:`coverage`), or when the
        measured orbit disagrees with the nominal one (``details.orbit_check``, set by
        :func:`calibrate_file`)."""
        oc = self.details.orbit_check
        return bool(cov.complete) and (oc is None or bool(oc.agrees))

    def headline(self) -> Headline:
        """The summary ``cbctcal calibrate`` prints (:class:`Headline`).

        Returns
        -------
        Headline
        """
        f, d, s = self.fits, self.details, self.summary
        good = (f.flags & BAD_FLAGS) == 0
        cov = self.coverage()
        counts = {}
        for b in f.flags:
            for w in flag_words(int(b)):
                counts[w] = counts.get(w, 0) + 1
        vs = bbs = None
        if self.accuracy is not None:
            a = self.accuracy
            vs = a.rms()
            if a.phantom_bbs is not None:
                bbs = a.phantom_bbs.rms()
        method = {"order": d.smooth.get("order"), "steps_at_views": d.smooth.get("steps_at_views"),
                  "deviating_views": d.smooth.get("deviating_views"), "bb": d.bb, "refine_starts": d.refine_starts}
        return Headline(
            method=self.method, views=int(len(self.orbit)), views_good=int(good.sum()),
            views_flagged=int((~good).sum()), complete=self._complete(cov), views_filled=cov.views_filled,
            filled_views=view_ranges(cov.filled_views), largest_gap_deg=cov.largest_gap_deg,
            residual_rms_px=float(np.sqrt(np.nanmean(f.rms_px[good] ** 2))) if good.any() else float("nan"),
            residual_max_px=float(np.nanmax(f.max_px[good])) if good.any() else float("nan"),
            mean_sid_mm=s.mean_sid_mm, mean_sdd_mm=s.mean_sdd_mm, isocentre_mm=s.isocentre_mm,
            rotation_axis_direction=s.rotation_axis_direction,
            method_details={k: v for k, v in method.items() if v is not None},
            flag_counts=counts, subpixel_bias=HeadlineSubpixel.of(d.subpixel_bias),
            phantom_refinement=HeadlineRefinement.of(d.phantom_refinement), vs_truth=vs,
            phantom_bbs_vs_truth_rms_mm=bbs, orbit_check=HeadlineOrbitCheck.of(d.orbit_check))


def per_view_start(obs: Observations) -> str:
    """The closed-form start of each view's refine: ``"cho"`` (Cho's closed form) for a two-ring
    phantom (:func:`cbctcal.camera.rings.two_ring_layout`), else ``"dlt"`` (normalised DLT, projected
    onto the 9 parameters by :func:`cbctcal.camera.decompose.params_from_general_matrix_mm`).

    Parameters
    ----------
    obs : Observations
        The calibration's observations (its BB positions and labels decide).

    Returns
    -------
    str
        ``"cho"`` or ``"dlt"``.
    """
    from .camera.rings import two_ring_layout

    return "cho" if two_ring_layout(obs.points, obs.labels) else "dlt"


def _per_view(obs: Observations, method: str, progress=None, robust: bool = True,
              accept_chi2_dof: float = 10.0) -> ViewFits:
    """Each usable view fitted on its own by the per-view fit ``method`` (a record's ``per_view``:
    ``"cho"``, ``"dlt"``, ``"refine"``)."""
    from .calib.methods import METHODS_BY_NAME, closed_form_fit
    from .camera.refine import refine_view

    rec = METHODS_BY_NAME[method]
    n = obs.n_views
    fits = ViewFits.empty(n)
    fits.flags[~obs.usable] |= FLAG_TOO_FEW
    fits.flags[obs.usable & ~np.all(obs.mask, 1)] |= FLAG_MISSING_BBS
    first = per_view_start(obs)
    if rec.two_ring and first != "cho":
        raise CalibrationError("--method cho (Cho's closed form) needs a two-ring phantom (rings 0 and 1 of >= 5 "
                               "BBs with same-azimuth pairs); this phantom is not one: use refine (DLT start) or dlt")
    if rec.closed_form:  # the closed form is the answer
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):  # degenerate views fail, flagged
            fits.params, fits.info["failures"] = closed_form_fit(rec.per_view, obs, progress)
    else:
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):  # degenerate views fail, flagged
            if first == "cho":
                pc, why_c = closed_form_fit("cho", obs)
            else:
                pc, why_c = np.full((n, 9), np.nan), {}
            cho_raw = pc
            pd, why_d = closed_form_fit("dlt", obs)
        nomp = obs.nominal.params
        pc = unwrap_gantry(np.where(np.isfinite(pc), pc, nomp), nomp)
        pd = unwrap_gantry(np.where(np.isfinite(pd), pd, nomp), nomp)
        cho_ok = np.all(np.isfinite(cho_raw), 1)
        starts_used = {"cho": 0, "dlt": 0, "nominal": 0}
        for i in np.flatnonzero(obs.usable):
            m = obs.mask[i]
            dof = max(2 * int(m.sum()) - 9, 1)
            # Cho's closed form first (the DLT for a layout without two rings); the DLT and the
            # nominal geometry only if it failed or did not reach a good minimum (a genuine
            # fallback, flagged).
            cands = ([("cho", pc[i])] if cho_ok[i] else []) + [("dlt", pd[i]), ("nominal", nomp[i])]
            best = None
            for name, p0 in cands:
                try:
                    p, cov, chi2, fl, ok = refine_view(p0, obs.uv[i, m], obs.sigma[i, m], obs.points[m],
                                                       obs.detector, robust=robust)
                except (ValueError, ArithmeticError, np.linalg.LinAlgError):  # a start the solver cannot use
                    continue
                ok = ok and physical_solution(p, cov, obs.points[m])
                if ok and (best is None or chi2 < best[2] * (1 - 1e-6) - 1e-6):
                    best = (p, cov, chi2, fl, name)
                if ok and chi2 < accept_chi2_dof * dof:
                    break
            if best is None:
                fits.flags[i] |= FLAG_FAILED
                if progress:
                    progress(1)
                continue
            p, cov, chi2, fl, name = best
            starts_used[name] += 1
            if name != first:
                fl |= FLAG_FALLBACK
            fits.params[i] = p
            fits.flags[i] |= fl
            sd = np.sqrt(np.abs(np.diag(cov)))
            fits.std[i] = sd
            fits.corr[i] = cov / np.outer(sd, sd)
            if progress:
                progress(1)
        fits.info["refine_starts"] = starts_used
        fits.info["cho_failures"] = why_c
        fits.info["designed_start"] = first
    failed = obs.usable & ~np.all(np.isfinite(fits.params), 1)
    fits.flags[failed] |= FLAG_FAILED
    return fits


def _finish(obs: Observations, fits: ViewFits, max_rms_px: float, max_chi2_dof: float) -> np.ndarray:
    """Residuals and flags for measured views; fill the rest from neighbours. Returns the params."""
    nom = obs.nominal.params
    measured = np.all(np.isfinite(fits.params), 1) & obs.usable
    p = np.where(measured[:, None], fits.params, nom)
    p = unwrap_gantry(p, nom)
    idx = np.flatnonzero(measured)
    if len(idx):
        try:
            rms, mx, chi2, nb = residual_stats(p, obs, idx)
        except Exception:  # a wild closed-form result can put points behind the source
            rms = mx = chi2 = np.full(len(idx), np.inf)
            nb = obs.mask[idx].sum(1)
        fits.rms_px[idx], fits.max_px[idx], fits.chi2[idx], fits.n_bbs[idx] = rms, mx, chi2, nb
        fits.dof[idx] = np.maximum(2 * nb - 9, 1)
        bad = (rms > max_rms_px) | (chi2 / fits.dof[idx] > max_chi2_dof) | ~np.isfinite(rms)
        fits.flags[idx[bad]] |= FLAG_RESIDUAL
    good = measured & ((fits.flags & BAD_FLAGS) == 0)
    if not np.any(good):
        raise CalibrationError("no view could be calibrated (every fit failed or had residuals above threshold)")
    fill = ~good
    fits.flags[fill] |= FLAG_FILLED
    p = fill_from_neighbours(p, good, nom)
    fits.params = p
    return good


def coverage(nominal: Orbit, measured, *, max_filled_fraction: float = DEFAULT_MAX_FILLED_FRACTION,
             max_gap_deg: float = DEFAULT_MAX_GAP_DEG) -> dict:
    """How much of an orbit was measured, and whether that is enough to call the calibration complete.

    ``measured`` (N,) bool: the views with a geometry of their own (the others were filled from
    their neighbours, ``FLAG_FILLED``). The largest gap is the gantry arc (deg) that no measured
    view covers: between two measured views, their angular distance less one gantry step (one
    missing view of a 10 deg-step scan is a 10 deg gap); at the ends of a short scan, the distance
    from the end to the nearest measured view. Incomplete when the filled fraction exceeds
    ``max_filled_fraction`` or the largest gap ``max_gap_deg``. JSON-serialisable.

    Parameters
    ----------
    nominal : Orbit
        The nominal orbit (its gantry angles).
    measured : array_like
        (N,) bool, the views measured.
    max_filled_fraction : float
        Fraction of the views that may be filled (:data:`DEFAULT_MAX_FILLED_FRACTION`).
    max_gap_deg : float
        Widest gantry arc without a measured view, deg (:data:`DEFAULT_MAX_GAP_DEG`).

    Returns
    -------
    dict
        ``complete``, ``why_incomplete``, ``views``, ``views_filled``, ``filled_views``,
        ``filled_fraction``, ``largest_gap_deg``, ``largest_gap_between_deg`` (deg in [0, 360), or
        None), ``max_filled_fraction`` and ``max_gap_deg``.

    Raises
    ------
    CalibrationError
        A fraction outside [0, 1] or a gap that is negative or not finite.
    """
    _check_policy(max_filled_fraction, max_gap_deg)
    ok = np.asarray(measured, bool)
    g = np.asarray(nominal.param("gantry"), float)
    n = len(g)
    periodic = n > 2 and (g.max() - g.min()) > 1.5 * np.pi
    a = np.mod(g, 2 * np.pi) if periodic else g
    srt = np.sort(a)
    step = float(np.median(np.diff(srt))) if n > 1 else 0.0
    filled = np.flatnonzero(~ok)
    gap, at = 0.0, None
    m = np.sort(a[ok])
    if filled.size and m.size == 0:
        gap, at = (2 * np.pi if periodic else float(srt[-1] - srt[0]) + step), (float(srt[0]), float(srt[-1]))
    elif filled.size:
        if periodic:
            ends = np.concatenate([m, m[:1] + 2 * np.pi])
            d = np.diff(ends) - step
            k = int(np.argmax(d))
            gap, at = float(d[k]), (float(ends[k]), float(ends[k + 1]))
        else:
            cands = [(float(m[0] - srt[0]), (float(srt[0]), float(m[0]))),
                     (float(srt[-1] - m[-1]), (float(m[-1]), float(srt[-1])))]
            if m.size > 1:
                d = np.diff(m) - step
                k = int(np.argmax(d))
                cands.append((float(d[k]), (float(m[k]), float(m[k + 1]))))
            gap, at = max(cands, key=lambda c: c[0])
    gap_deg = max(float(np.degrees(gap)), 0.0)
    frac = filled.size / n if n else 0.0
    cov = {"views": int(n), "views_filled": int(filled.size), "filled_views": [int(i) for i in filled],
           "filled_fraction": float(frac), "largest_gap_deg": gap_deg,
           "largest_gap_between_deg": None if at is None else [float(np.degrees(x)) % 360 for x in at],
           "max_filled_fraction": float(max_filled_fraction), "max_gap_deg": float(max_gap_deg)}
    filled_ok, gap_ok = coverage_within(cov)
    why = []
    if not filled_ok:
        why.append(f"{filled.size} of {n} views filled from neighbours ({100 * frac:.1f} % > "
                   f"{100 * max_filled_fraction:g} %)")
    if not gap_ok:
        why.append(f"{gap_deg:.1f} deg of gantry arc without a measured view (> {max_gap_deg:g} deg)")
    return {"complete": not why, "why_incomplete": "; ".join(why), **cov}


def coverage_within(cov: dict) -> tuple[bool, bool]:
    """Whether a :func:`coverage` result's filled share and widest gap are within its limits: the
    rule :func:`coverage` decides ``complete`` by (compare and report check the same two).

    Parameters
    ----------
    cov : dict
        A :func:`coverage` result (``filled_fraction``, ``largest_gap_deg`` and their limits
        ``max_filled_fraction``, ``max_gap_deg``).

    Returns
    -------
    tuple of bool
        (filled fraction within its limit, widest gap within its limit); the limits are inclusive, to
        1e-12 of a fraction and 1e-6 deg.
    """
    return (bool(cov["filled_fraction"] <= cov["max_filled_fraction"] + 1e-12),
            bool(cov["largest_gap_deg"] <= cov["max_gap_deg"] + 1e-6))


def _axis_distances(orbit: Orbit, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per view of ``idx``: the source's distance from the rotation axis (the axis of the circle fitted
    to the sources) and the panel plane's distance from that circle's centre, mm."""
    from .calib.orbit import fit_circle

    src = orbit.source_positions()[idx]
    n, c, _ = fit_circle(src)
    rel = src - c
    radial = np.linalg.norm(rel - np.outer(rel @ n, n), axis=1)
    w = orbit.rotations()[idx][:, 2]
    panel = np.abs(np.einsum("ij,ij->i", c - orbit.detector_origins()[idx], w))
    return radial, panel


def orbit_agreement(orbit: Orbit, nominal: Orbit, measured, std=None, *,
                    gantry_tol_deg: float = ORBIT_GANTRY_TOL_DEG, distance_tol_mm: float = ORBIT_DISTANCE_TOL_MM,
                    distance_tol_fraction: float = ORBIT_DISTANCE_TOL_FRACTION) -> dict:
    """Whether a calibrated orbit is, within physical bounds, the orbit the nominal one says was run.

    Only quantities that do not depend on the calibration frame (the phantom's placement) are compared,
    over the ``measured`` views with finite parameters:

    * the gantry's turns: for each view, the rotation from a reference view to it (``R_k R_ref^T``
      of the two views' rotations, the panel's orientation) against the nominal rotation between the
      same views; the angle of their difference must stay within ``gantry_tol_deg`` (the reference is
      the first of up to 16 views spread over the scan whose median difference is within a quarter of
      the tolerance of the smallest, so never a view that is itself off). A gantry that never moved,
      views out of order or turning the other way, or angles of another scan fail it;
    * the source-to-panel distance (SDD) of each view;
    * with the turns in agreement and an arc of 30 deg or more: each source's distance from the
      rotation axis (the axis of the circle through the sources) and each panel's distance from that
      circle's centre, against the nominal orbit's own.

    A distance differs when its median over the views is off by more than ``distance_tol_mm`` or
    ``distance_tol_fraction`` of the nominal distance, whichever is larger (a nominal SID or SDD that
    is not the machine's), or when one view is off by more than that and by more than 5 of its standard
    errors (``std``; along the beam a view's distances are known to a few mm only, Claus 2006). A
    view's turn may also differ by 5 standard errors of the two views' angles; where ``std`` is not
    known (the closed forms) only the median distances are checked, and the turns against 1.5 times
    ``gantry_tol_deg``. JSON-serialisable.

    Parameters
    ----------
    orbit : Orbit
        The calibrated orbit (any frame).
    nominal : Orbit
        The nominal orbit, view for view.
    measured : array_like
        (N,) bool, the views with a geometry of their own (not filled, not failed).
    std : array_like, optional
        (N, 9) the calibrated parameters' standard errors (mm, rad; NaN where not known).
    gantry_tol_deg : float
        :data:`ORBIT_GANTRY_TOL_DEG` by default.
    distance_tol_mm : float
        :data:`ORBIT_DISTANCE_TOL_MM` by default.
    distance_tol_fraction : float
        :data:`ORBIT_DISTANCE_TOL_FRACTION` by default.

    Returns
    -------
    dict
        ``agrees``, ``why`` (what disagrees, naming the views; empty when it agrees), ``views`` (those
        that disagree), ``checked_views``, ``reference_view``, ``max_gantry_deg``, ``max_sdd_mm``,
        ``max_source_distance_mm`` and ``max_panel_distance_mm`` (None where not checked), ``checked``
        (the names of the checks made) and the tolerances.
    """
    p = np.asarray(orbit.params, float)
    ok = np.asarray(measured, bool) & np.all(np.isfinite(p), axis=1)
    idx = np.flatnonzero(ok)
    sd = np.full(p.shape, np.nan) if std is None else np.array(std, float).reshape(p.shape)
    sd = sd[idx]
    out = {"agrees": True, "why": "", "views": [], "checked_views": int(idx.size), "reference_view": None,
           "max_gantry_deg": None, "max_sdd_mm": None, "max_source_distance_mm": None,
           "max_panel_distance_mm": None, "checked": [], "gantry_tol_deg": float(gantry_tol_deg),
           "distance_tol_mm": float(distance_tol_mm), "distance_tol_fraction": float(distance_tol_fraction)}
    if idx.size < 1:
        return out
    why, bad = [], np.zeros(len(p), bool)

    def distance(name, label, meas, nom, sig):
        diff = meas - nom
        adiff = np.abs(diff)
        tol = np.maximum(distance_tol_mm, distance_tol_fraction * np.abs(nom))
        out[name] = float(adiff.max())
        out["checked"].append(label)
        known = np.isfinite(sig)
        med = float(np.median(diff))
        med_tol = float(np.median(tol))
        if known.any():
            med_tol = max(med_tol, 5.0 * 1.25 * float(np.median(sig[known])) / np.sqrt(idx.size))
        if abs(med) > med_tol:
            off = adiff > tol
            how = f"{med:+.1f} mm in the median, more than {med_tol:.3g} mm"
        else:
            off = known & (adiff > np.maximum(tol, 5.0 * np.where(known, sig, 0.0)))
            how = f"up to {adiff[off].max() if off.any() else 0:.1f} mm, more than {distance_tol_mm:g} mm and 5 standard errors"
        if off.any():
            bad[idx[off]] = True
            why.append(f"views {view_ranges(idx[off])}: {label} {meas[off].min():.1f}-{meas[off].max():.1f} mm where "
                       f"the nominal orbit has {nom[off].min():.1f}-{nom[off].max():.1f} mm ({how})")

    turns_agree = True
    if idx.size >= 2:
        r_m, r_n = orbit.rotations()[idx], nominal.rotations()[idx]
        s_ang = np.degrees(np.sqrt(np.sum(sd[:, [2, 5, 6]] ** 2, axis=1)))  # NaN where not known
        cands = []
        for j in np.unique(np.linspace(0, idx.size - 1, min(16, idx.size)).round().astype(int)):
            a = r_m @ np.swapaxes(r_m[j], -1, -2)
            b = r_n @ np.swapaxes(r_n[j], -1, -2)
            d = rotation_angle_deg(a @ np.swapaxes(b, -1, -2))
            cands.append((d, a, b, j))
        low = min(float(np.median(c[0])) for c in cands)
        # the first candidate about as good as the best (not a view that is itself off)
        d, a, b, j = next(c for c in cands if np.median(c[0]) <= low + 0.25 * gantry_tol_deg)
        am, an = rotation_angle_deg(a), rotation_angle_deg(b)  # the turns from the chosen reference
        noise = 5.0 * np.sqrt(s_ang ** 2 + s_ang[j] ** 2)
        # without standard errors (the closed forms) the noise is not known: half as much again
        tol = np.where(np.isfinite(noise), np.maximum(gantry_tol_deg, noise), 1.5 * gantry_tol_deg)
        out["reference_view"] = int(idx[j])
        out["max_gantry_deg"] = float(d.max())
        out["checked"].append("gantry turns")
        off = d > tol
        if off.any():
            turns_agree = False
            bad[idx[off]] = True
            why.append(f"views {view_ranges(idx[off])} turned {am[off].min():.1f}-{am[off].max():.1f} deg from view "
                       f"{idx[j]} where the nominal gantry turns {an[off].min():.1f}-{an[off].max():.1f} deg (up to "
                       f"{d[off].max():.1f} deg apart, more than the {gantry_tol_deg:g} deg a flexing gantry allows)")
    pn = np.asarray(nominal.params, float)[idx]
    distance("max_sdd_mm", "source-to-panel distance", p[idx, 1], pn[:, 1], sd[:, 1])
    g = pn[:, 2]
    if turns_agree and idx.size >= 3 and np.degrees(g.max() - g.min()) >= 30.0:
        (src_m, pan_m), (src_n, pan_n) = _axis_distances(orbit, idx), _axis_distances(nominal, idx)
        if np.all(np.isfinite(src_m)) and np.all(np.isfinite(pan_m)):
            distance("max_source_distance_mm", "source-to-axis distance", src_m, src_n, sd[:, 0])
            distance("max_panel_distance_mm", "axis-to-panel distance", pan_m, pan_n,
                     np.sqrt(sd[:, 0] ** 2 + sd[:, 1] ** 2))
    if why:
        out.update(agrees=False, views=[int(i) for i in np.flatnonzero(bad)],
                   why="the measured orbit disagrees with the nominal orbit: " + "; ".join(why))
    return out


def _check_policy(max_filled_fraction: float, max_gap_deg: float) -> None:
    if not (0 <= max_filled_fraction <= 1):
        raise CalibrationError(f"the largest filled fraction must be between 0 and 1, got {max_filled_fraction}")
    if not (max_gap_deg >= 0 and np.isfinite(max_gap_deg)):
        raise CalibrationError(f"the largest gap must be a finite number of degrees >= 0, got {max_gap_deg}")


def phantom_refinement(refine_phantom: bool | str | None = False, known_distance=None,
                       fabrication_tolerance: float | None = None) -> dict:
    """The keywords of :func:`calibrate` that measure the phantom, checked before any work.

    The scale (``known_distance``) and the drawing's prior (``fabrication_tolerance``) belong to a
    refinement of the phantom (docs/CALIBRATE.md): either without ``refine_phantom`` is an error
    (:func:`calibrate` makes the same check; the CLI makes it before reading the BB file).

    Parameters
    ----------
    refine_phantom : False or None (no refinement), True or ``"always"``, or ``"auto"``.
    known_distance : ``(i, j, mm)``, the distance between BBs i and j, or None.
    fabrication_tolerance : the prior's standard deviation per BB coordinate, mm, or None.

    Returns
    -------
    dict
        ``refine_phantom``, ``known_distance`` and ``fabrication_tolerance`` for :func:`calibrate`;
        empty without a refinement.

    Raises
    ------
    CalibrationError
        ``known_distance`` or ``fabrication_tolerance`` without ``refine_phantom``.
    """
    if not refine_phantom:
        if fabrication_tolerance is not None:
            raise CalibrationError("--fabrication-tolerance is the prior of --refine-phantom; give both")
        if known_distance is not None:
            raise CalibrationError("--known-distance sets the scale of --refine-phantom; give both")
        return {}
    return {"refine_phantom": True if refine_phantom in (True, "always") else refine_phantom,
            "known_distance": known_distance,
            "fabrication_tolerance": float(fabrication_tolerance) if fabrication_tolerance is not None else None}


def calibrate(uv, sigma, labels, points, nominal: Orbit, *, method: str = DEFAULT_METHOD, view_ok=None,
              phantom=None, truth_orbit: Orbit | None = None, bb: int | None = None, robust: bool = True,
              max_rms_px: float = 1.0, max_chi2_dof: float = 25.0, min_per_ring: int | None = None,
              smooth_options: dict | None = None, progress=None, refine_phantom: bool | str = False,
              known_distance=None, subpixel_bias: bool = True,
              fabrication_tolerance: float | None = None) -> CalibrationResult:
    """Calibrate every view (with numpy's BLAS on one thread: :func:`cbctcal.threads.single_threaded_blas`).

    The methods are described, with their derivations and sources (Cho et al., Med. Phys. 32:968,
    2005, for the closed form), in docs/CALIBRATE.md.

    Parameters
    ----------
    uv : (N, M, 2) measured BB centres, px (NaN where missing).
    sigma : (N, M) one-sigma per coordinate, px, or None (0.1 px).
    labels : (M, 2) (ring, index) of each BB.
    points : (M, 3) BB centres in the calibration frame, mm.
    nominal : the nominal orbit (its detector gives the pixel pitch).
    method : one of :data:`METHODS`.
    view_ok : (N,) bool, views detect found usable, or None (all).
    phantom : the :class:`cbctcal.phantom.Phantom` of ``points`` (its pose for the orbit summary,
        its fabrication tolerance for ``refine_phantom``), or None.
    truth_orbit : if given, the result carries :func:`cbctcal.calib.orbit.accuracy` against it.
    bb : the BB index for ``single-bb`` (default: the one nearest the isocentre).
    robust : down-weight outlying BBs (robust loss) in the per-view and joint fits.
    max_rms_px, max_chi2_dof : a view whose residual RMS or reduced chi2 exceeds these is flagged.
    min_per_ring : BBs a view needs in each ring (two-ring phantoms; default from the layout,
        :func:`cbctcal.camera.rule.view_rule`).
    smooth_options : keywords of :func:`cbctcal.calib.smooth.smooth_orbit` (``smooth`` only).
    progress : ``progress(n)`` called as views are done, or None.
    refine_phantom : (refine, smooth) also estimate the BB positions jointly with every view
        (:func:`cbctcal.calib.bundle.bundle_adjust`), the gauge fixed by the nominal phantom's
        centroid, orientation and scale (the least-squares similarity of all BBs to the drawing),
        or the scale from ``known_distance``, and the drawing as a prior of the phantom's
        fabrication tolerance. The result's ``phantom_measured`` holds the BBs. ``"auto"``: first test the
        drawing against the data (:func:`cbctcal.calib.bundle.drawing_test`) and keep it (plain
        refine) when they are consistent; ``details.phantom_refinement`` says which and why.
    known_distance : ``(i, j, mm)``, the distance between BBs i and j that sets the scale of
        ``refine_phantom``, or None.
    subpixel_bias : (refine, smooth) measure the detected centres' sub-pixel phase bias from the
        fit's residuals, remove it and refit (:mod:`cbctcal.calib.phase`); ``details.subpixel_bias``
        reports it. Nothing changes where the data show no significant bias.
    fabrication_tolerance : the prior's standard deviation per BB coordinate, mm (default: the
        phantom file's ``fabrication_tolerance_mm``, else
        :data:`cbctcal.phantom.DEFAULT_FABRICATION_TOLERANCE_MM`; ``inf``: no prior).

    Returns
    -------
    CalibrationResult
        The calibrated orbit (every view; flagged views filled from neighbours), the per-view fits,
        the orbit summary, the accuracy against ``truth_orbit`` and the measured phantom.

    Raises
    ------
    CalibrationError
        A method the phantom or the data cannot serve (e.g. ``cho`` without a two-ring phantom), no
        view that could be calibrated, or phantom-refinement keywords without ``refine_phantom``.
    """
    from .threads import single_threaded_blas

    with single_threaded_blas():
        return _calibrate(uv, sigma, labels, points, nominal, method=method, view_ok=view_ok, phantom=phantom,
                          truth_orbit=truth_orbit, bb=bb, robust=robust, max_rms_px=max_rms_px,
                          max_chi2_dof=max_chi2_dof, min_per_ring=min_per_ring, smooth_options=smooth_options,
                          progress=progress, refine_phantom=refine_phantom, known_distance=known_distance,
                          subpixel_bias=subpixel_bias, fabrication_tolerance=fabrication_tolerance)


def _calibrate(uv, sigma, labels, points, nominal: Orbit, *, method: str, view_ok, phantom,
               truth_orbit: Orbit | None, bb: int | None, robust: bool, max_rms_px: float, max_chi2_dof: float,
               min_per_ring: int | None, smooth_options: dict | None, progress, refine_phantom: bool | str,
               known_distance, subpixel_bias: bool, fabrication_tolerance: float | None) -> CalibrationResult:
    """:func:`calibrate`'s work (on however many BLAS threads the caller left)."""
    from .calib.orbit import accuracy, orbit_summary

    rec = METHODS_BY_NAME.get(method)
    if rec is None:
        raise CalibrationError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    if refine_phantom not in (False, True, "auto"):
        raise CalibrationError(f"refine_phantom must be True, False or 'auto', got {refine_phantom!r}")
    if fabrication_tolerance is not None and not (fabrication_tolerance >= 0):
        raise CalibrationError(f"the fabrication tolerance must be >= 0 mm (or inf), got {fabrication_tolerance}")
    phantom_refinement(refine_phantom, known_distance, fabrication_tolerance)  # the scale and the prior need it
    if refine_phantom and not rec.refine_phantom:
        raise CalibrationError(f"--refine-phantom works with --method "
                               f"{' or '.join(m.name for m in METHOD_RECORDS if m.refine_phantom)}, not {method}")
    obs = check_observations(uv, sigma, labels, points, nominal, view_ok, min_per_ring=min_per_ring)
    details = CalibrationDetails()
    measured = None
    if rec.per_view is None:  # an orbit-level fit of its own (single-bb)
        obs, fits, good = _single_bb(obs, nominal, bb, details)
    else:
        # with --refine-phantom the drawing is expected to be off: take each view's first good
        # minimum whatever its chi2 (the residual thresholds apply after the joint fit)
        fits = _per_view(obs, rec.per_view, progress, robust=robust,
                         accept_chi2_dof=np.inf if refine_phantom else 10.0)
        details.refine_starts = fits.info.get("refine_starts")
        if refine_phantom:
            from .calib.refinement import refine_phantom as joint_fit

            tol = fabrication_tolerance if fabrication_tolerance is not None else (
                phantom.fabrication_tolerance_mm if phantom is not None else DEFAULT_FABRICATION_TOLERANCE_MM)
            obs, measured, sub, refinement = joint_fit(obs, fits, known_distance, robust, subpixel_bias, tol,
                                                       auto=refine_phantom == "auto")
            details.subpixel_bias = None if sub is None else SubpixelBias.from_dict(sub)
            details.phantom_refinement = PhantomRefinement.from_dict(refinement)
        elif subpixel_bias and rec.subpixel_bias:  # the closed forms take the centres as given
            from .calib.phase import per_view_phase_bias

            obs, sub = per_view_phase_bias(obs, fits, robust)
            details.subpixel_bias = SubpixelBias.from_dict(sub)
        good = _finish(obs, fits, max_rms_px, max_chi2_dof)
        if rec.smoothing:
            details.smooth = _smooth(obs, fits, good, nominal, smooth_options)
    orbit = Orbit(fits.params, nominal.detector)
    summary, per_view = orbit_summary(orbit, nominal, phantom, good)
    acc = None
    if truth_orbit is not None:
        acc = Accuracy.from_dict(accuracy(orbit, truth_orbit, nominal, views=good,
                                          pose=phantom.pose if phantom is not None else None))
    res = CalibrationResult(method, orbit, nominal, fits, OrbitSummary.from_dict(summary), per_view, acc, details)
    if refine_phantom:
        res.phantom_measured = measured
    return res


def _single_bb(obs: Observations, nominal: Orbit, bb: int | None, details: CalibrationDetails):
    """single-bb's orbit-level fit (:mod:`cbctcal.calib.singlebb`): the detector shifts from one BB's
    shadow; its residuals are those of all BBs under its geometry (it fits only one). Returns the
    observations (the views it fitted usable), the fits and the good views; ``details.bb``: the BB."""
    from .calib.singlebb import pick_bb, single_bb

    b = pick_bb(obs.points, obs.labels, obs.mask, bb)
    p, ok = single_bb(obs.uv, obs.mask, obs.points, nominal, b)
    fits = ViewFits.empty(len(nominal))
    fits.params = np.where(ok[:, None], p, np.nan)
    fits.flags[~ok] |= FLAG_TOO_FEW
    obs = replace(obs, usable=ok)
    details.bb = b
    good = _finish(obs, fits, np.inf, np.inf)
    return obs, fits, good


def _smooth(obs: Observations, fits: ViewFits, good: np.ndarray, nominal: Orbit, smooth_options: dict | None) -> dict:
    """smooth's orbit-level step after the per-view fits (:func:`cbctcal.calib.smooth.smooth_orbit`):
    the whole orbit as Fourier series in gantry angle, a deviating view keeping its own fit; updates
    ``fits`` in place and returns the model's details (order, steps, deviating views)."""
    from .calib.refine import information
    from .calib.smooth import smooth_orbit

    info = information(fits.params, obs)
    ps, cov, det_, deviating, steps, shared = smooth_orbit(fits.params, info, good, nominal.params,
                                                           **(smooth_options or {}))
    keep_own = good & deviating
    p = np.where(keep_own[:, None], fits.params, ps)
    fits.flags[keep_own] |= FLAG_DEVIATES
    for s in steps:
        fits.flags[s] |= FLAG_STEP
    # filled views now come from the smooth model (still flagged as filled)
    fits.set_covariance(cov, ~keep_own)
    fits.shared = np.where(keep_own[:, None, None], 0.0, shared)  # a deviating view keeps its own
    fits.params = p
    idx = np.flatnonzero(obs.usable)
    rms, mx, chi2, nb = residual_stats(p, obs, idx)
    fits.rms_px[idx], fits.max_px[idx], fits.chi2[idx] = rms, mx, chi2
    return det_


def check_detections(bbfile, phantom=None) -> Observations:
    """The checks :func:`calibrate_detections` makes of a BB file before any fit (the arrays, the
    uncertainties, the views that can be calibrated: :func:`cbctcal.calib.common.check_observations`),
    for a caller that reads the file without calibrating (``cbctcal report --bbs``).

    Parameters
    ----------
    bbfile : BBFile
        The detections, their nominal orbit and phantom (:func:`cbctcal.io.read_bbs`).
    phantom : Phantom or None
        The phantom to calibrate with instead of the BB file's.

    Returns
    -------
    Observations
        The checked observations.

    Raises
    ------
    CalibrationError
        What ``cbctcal calibrate`` refuses the file for (e.g. every position NaN, a sigma of -1).
    """
    d = bbfile.detections
    ph = bbfile.phantom if phantom is None else phantom
    return check_observations(d.uv, d.sigma, d.labels, ph.world_bbs(), bbfile.nominal, d.view_ok)


def calibrate_detections(bbfile, method: str = DEFAULT_METHOD, phantom=None, **kw) -> CalibrationResult:
    """:func:`calibrate` on a :class:`cbctcal.io.BBFile` (uses its truth, if any, for accuracy).

    ``phantom`` (a :class:`cbctcal.phantom.Phantom`) replaces the BB file's phantom, e.g. a
    drawing to be refined with ``refine_phantom=True`` or a phantom measured earlier by
    ``cbctcal phantom measure``; it must have the same BBs and labels.

    Parameters
    ----------
    bbfile : BBFile
        The detections, their nominal orbit and phantom (:func:`cbctcal.io.read_bbs`).
    method : str
        One of :data:`METHODS` (default :data:`DEFAULT_METHOD`).
    phantom : Phantom or None
        The phantom to calibrate with instead of the BB file's.
    **kw
        Keywords of :func:`calibrate`.

    Returns
    -------
    CalibrationResult
        With ``accuracy.phantom_bbs`` (:func:`phantom_accuracy`) when the phantom was measured
        and the BB file's truth is the scanned phantom.

    Raises
    ------
    CalibrationError
        ``phantom`` does not have the detections' BBs and labels, or as :func:`calibrate`.
    """
    d = bbfile.detections
    truth = bbfile.truth.orbit if bbfile.truth is not None else None
    ph = bbfile.phantom if phantom is None else phantom
    if phantom is not None:
        lab = np.asarray(d.labels)
        if phantom.n_bbs != lab.shape[0] or not np.array_equal(phantom.bb_labels, lab):
            raise CalibrationError(f"phantom {phantom.name!r} has {phantom.n_bbs} BBs with other labels than the "
                                   f"{lab.shape[0]} BBs of the detections; it must be the scanned phantom")
    res = calibrate(d.uv, d.sigma, d.labels, ph.world_bbs(), bbfile.nominal, method=method,
                    view_ok=d.view_ok, phantom=ph, truth_orbit=truth, **kw)
    if res.accuracy is not None and res.accuracy.recovered_pose is not None:  # the pose it should be
        res.accuracy.recovered_pose.simulated_offset_mm = [float(x) for x in bbfile.phantom.pose.offset]
    if (res.accuracy is not None and res.phantom_measured is not None and bbfile.phantom is not None
            and _is_true_phantom(bbfile)):
        al = res.accuracy.alignment
        res.accuracy.phantom_bbs = PhantomBBs.from_dict(phantom_accuracy(
            res.phantom_measured.points, bbfile.phantom.world_bbs(), al.get("matrix"), al["translation_mm"]))
    return res


def _is_true_phantom(bbfile) -> bool:
    """Whether the BB file's phantom is the one scanned: it projects onto /truth/bb_uv with the true
    orbit (not so when `detect --phantom` gave a drawing of a phantom that differs from it)."""
    t = bbfile.truth
    if t is None or t.bb_uv is None or t.bb_uv.shape[1] != bbfile.phantom.n_bbs:
        return False
    return bool(np.nanmax(np.abs(t.orbit.project(bbfile.phantom.world_bbs()) - t.bb_uv)) < 1e-6)


def _procrustes(a: np.ndarray, b: np.ndarray, scale: bool = False) -> np.ndarray:
    """``a`` moved onto ``b`` by the best rigid (or similarity) motion (:func:`cbctcal.rotations.similarity_fit`)."""
    from .rotations import similarity_fit

    k, q, t = similarity_fit(a, b, scale=scale)
    return k * a @ q.T + t


def phantom_accuracy(measured: np.ndarray, true: np.ndarray, q=None, t=None) -> dict:
    """Errors of measured BB positions against the true ones, mm (RMS of the 3-D error, and max).

    ``orbit_frame``: with the rigid motion (q, t) that aligned the calibrated orbit to the true one
    (the phantom and the orbit move together); ``rigid`` / ``similarity``: the BBs alone, best
    rigid / similarity fit (shape error without / also without the scale).

    Parameters
    ----------
    measured : numpy.ndarray
        (M, 3) measured BB positions, mm.
    true : numpy.ndarray
        (M, 3) the true positions, mm.
    q : array_like or None
        (3, 3) the orbit alignment's rotation (None: no ``orbit_frame`` entry).
    t : array_like or None
        (3,) its translation, mm.

    Returns
    -------
    dict
        ``orbit_frame`` (with ``q`` and ``t``), ``rigid`` and ``similarity``, each ``{"rms", "max",
        "units": "mm"}``.
    """
    out = {}
    cases = [("rigid", _procrustes(measured, true)), ("similarity", _procrustes(measured, true, True))]
    if q is not None and t is not None:
        cases.insert(0, ("orbit_frame", measured @ np.asarray(q).T + np.asarray(t)))
    for name, a in cases:
        e = np.linalg.norm(a - true, axis=1)
        out[name] = {"rms": float(np.sqrt(np.mean(e ** 2))), "max": float(e.max()), "units": "mm"}
    return out


def _filled_why(reasons: dict, filled) -> str:
    """Why detect could not measure the ``filled`` views, from its ``views_not_ok`` reasons grouped
    by their head (the text before " (") and the ring it found edge-on, the three largest groups
    first: e.g. "too few BBs; ring 1 edge-on at gantry 88.5-91.5 deg (views 14-16)"."""
    import re

    groups: dict[tuple, list[tuple[int, float | None]]] = {}
    for v in filled:
        r = reasons.get(str(int(v)))
        if not r:
            continue
        m = re.search(r"; (ring [\d, ]+) edge-on at gantry ([-\d.]+) deg", r)
        head = r.split(" (")[0].split(";")[0]
        groups.setdefault((head, m.group(1) if m else ""), []).append((int(v), float(m.group(2)) if m else None))
    parts = []
    for (head, ring), items in sorted(groups.items(), key=lambda kv: -len(kv[1]))[:3]:
        text = head
        if ring:
            g = [x for _, x in items]
            text += f"; {ring} edge-on at gantry " + (f"{min(g):.1f}-{max(g):.1f}" if max(g) > min(g) else f"{g[0]:.1f}") + " deg"
        parts.append(f"{text} (views {view_ranges([v for v, _ in items])})")
    return "; ".join(parts)


@dataclass
class CalibrateFileResult(Result):
    """What :func:`calibrate_file` wrote: the BB file read, the flexmap written and the calibration's
    :class:`Headline` (written in place: ``cbctcal calibrate --json``), with the
    :class:`CalibrationResult` kept for the caller (not written).

    Attributes
    ----------
    input, output : str
        The BB file and the flexmap file.
    headline : Headline
        The summary.
    calibration : CalibrationResult
        The calibration itself.
    """

    input: str
    output: str
    headline: Headline = rfield(flatten=True)
    calibration: CalibrationResult = rfield(None, internal=True)


def calibrate_file(bbs_path, output, *, method: str = DEFAULT_METHOD, force: bool = False, progress=None,
                   bbfile=None, max_filled_fraction: float = DEFAULT_MAX_FILLED_FRACTION,
                   max_gap_deg: float = DEFAULT_MAX_GAP_DEG, command: str | None = None,
                   **kw) -> "CalibrateFileResult":
    """Read a ``cbctcal-bbs`` file, calibrate, write a ``cbctcal-flexmap`` file; returns what was written.

    ``bbfile``: the file's content when the caller has already read it (:func:`cbctcal.io.read_bbs`).
    ``max_filled_fraction``, ``max_gap_deg``: the policy on filled views (:func:`coverage`); the
    verdict is stored in the flexmap (``details.coverage``) and in the headline (``complete``). An
    incomplete calibration is still written: it is the answer, marked incomplete. The measured orbit
    is checked against the nominal one (:func:`orbit_agreement`, ``details.orbit_check`` and the
    headline's ``orbit_check``; a disagreement makes the headline not ``complete``). ``command``: the
    provenance the flexmap records (:func:`cbctcal.io.atomic_h5`).

    Parameters
    ----------
    bbs_path : str or Path
        The ``cbctcal-bbs`` file.
    output : str or Path
        The ``cbctcal-flexmap`` file to write.
    method : str
        One of :data:`METHODS` (default :data:`DEFAULT_METHOD`).
    force : bool
        Whether an existing output may be replaced.
    progress : callable or None
        ``progress(n)`` as views are done.
    bbfile : BBFile or None
        The BB file already read, or None.
    max_filled_fraction : float
        :data:`DEFAULT_MAX_FILLED_FRACTION` by default.
    max_gap_deg : float
        deg, :data:`DEFAULT_MAX_GAP_DEG` by default.
    command : str or None
        The provenance to record.
    **kw
        Keywords of :func:`calibrate_detections` and :func:`calibrate`.

    Returns
    -------
    CalibrateFileResult
        ``input``, ``output`` and the :class:`Headline` (what ``cbctcal calibrate --json`` prints), with
        the :class:`CalibrationResult` itself as ``calibration``.

    Raises
    ------
    CalibrationError
        A bad policy, or as :func:`calibrate_detections`.
    FormatError
        An unreadable BB file, or an output that exists without ``force`` or cannot be written.
    """
    from .calib.common import FLAG_NAMES
    from .io import FlexmapFile, read_bbs, write_flexmap

    _check_policy(max_filled_fraction, max_gap_deg)  # bad limits are refused before the work
    bf = read_bbs(bbs_path) if bbfile is None else bbfile
    res = calibrate_detections(bf, method, progress=progress, **kw)
    res.details.coverage = cov = res.coverage(max_filled_fraction=max_filled_fraction, max_gap_deg=max_gap_deg)
    if not cov.complete:
        why = _filled_why(bf.detections.notes.get("views_not_ok", {}), cov.filled_views)
        if why:
            cov.why_incomplete += f"; not measured: {why}"
    res.details.orbit_check = OrbitCheck.from_dict(orbit_agreement(res.orbit, res.nominal,
                                                                   (res.fits.flags & BAD_FLAGS) == 0, res.fits.std))
    units = {k: ("px" if k.startswith("piercing") else "mm") for k in res.per_view}
    fm = FlexmapFile(orbit=res.orbit, nominal=res.nominal, method=method, std=res.fits.std, corr=res.fits.corr,
                     rms_px=res.fits.rms_px, max_px=res.fits.max_px, chi2=res.fits.chi2, n_bbs=res.fits.n_bbs,
                     flags=res.fits.flags, flag_names=FLAG_NAMES, summary=res.summary,
                     per_view=res.per_view, per_view_units=units, accuracy=res.accuracy, details=res.details,
                     phantom=kw.get("phantom") or bf.phantom, truth=bf.truth, bbs_file=str(bbs_path),
                     measured_phantom=res.phantom_measured, shared_error=res.fits.shared)
    write_flexmap(output, fm, force=force, command=command)
    return CalibrateFileResult(input=str(bbs_path), output=str(output), headline=res.headline(), calibration=res)
