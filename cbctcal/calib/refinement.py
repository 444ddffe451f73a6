"""The phantom's refinement after the per-view fits: the joint bundle adjustment of every view and the
BB positions (:func:`cbctcal.calib.bundle.bundle_adjust`), the phase-bias self-calibration on its
residuals (:mod:`cbctcal.calib.phase`, each correction followed by a new joint fit with the same
gauge), the drawing test's decision (``--refine-phantom auto``: keep the drawing when the data agree
with it) and the prior's width narrowed to the BBs' scatter about the drawing.

:func:`cbctcal.calibrate.calibrate` calls :func:`refine_phantom` for ``--refine-phantom``; the
reports it returns are the calibration's ``details.subpixel_bias`` and ``details.phantom_refinement``.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..measured import MeasuredPhantom
from ..phantom import DEFAULT_FABRICATION_TOLERANCE_MM
from .bundle import SYSTEMATIC_FLOOR_MM, BundleResult, Gauge, bundle_adjust
from .common import FLAG_FAILED, Observations, ViewFits
from .phase import per_view_phase_bias, self_calibrate

__all__ = ["DRAWING_TEST_ALPHA", "BundleRefit", "refine_phantom"]

#: Significance level of the drawing test below which ``refine_phantom="auto"`` refines.
DRAWING_TEST_ALPHA = 0.01


class BundleRefit:
    """The joint fit refitted after each phase-bias correction (:func:`cbctcal.calib.phase.self_calibrate`):
    a new bundle adjustment of the views ``ok``, started from the last one's views and BBs, with its
    gauge kept (the nominal phantom's).

    Parameters
    ----------
    first : BundleResult
        The joint fit to start from.
    ok : numpy.ndarray
        (N,) bool, the views of the joint fit.
    robust : bool
        Down-weight outlying BBs (robust loss).
    tolerance_mm : float or None
        The drawing's prior, mm per coordinate.
    """

    def __init__(self, first: BundleResult, ok: np.ndarray, robust: bool, tolerance_mm: float | None):
        self.last = first
        self.ok, self.views = ok, np.flatnonzero(ok)
        self.gauge: Gauge = first.gauge  # the nominal phantom's, kept through the refits
        self.robust, self.tolerance_mm = robust, tolerance_mm

    def current(self, obs: Observations) -> tuple:
        """The last joint fit's views, BBs and the observations it used (not the excluded ones).

        Parameters
        ----------
        obs : Observations
            The observations.

        Returns
        -------
        tuple
            ``(params, views, points, use)`` (:class:`cbctcal.calib.phase.Refit`).
        """
        b = self.last
        return b.params[self.views], self.views, b.points, (obs.mask & ~b.excluded)[self.views]

    def refit(self, obs: Observations) -> tuple:
        """A new joint fit to the corrected observations, from the measured BBs.

        Parameters
        ----------
        obs : Observations
            The corrected observations.

        Returns
        -------
        tuple
            The new fit, as :meth:`current`.
        """
        o = replace(obs, points=self.last.points)  # start from the measured BBs
        self.last = bundle_adjust(o, self.last.params, self.ok, gauge=self.gauge, robust=self.robust,
                                  tolerance_mm=self.tolerance_mm)
        return self.current(o)


def refine_phantom(obs: Observations, fits: ViewFits, known_distance, robust: bool, subpixel_bias: bool = True,
                   tolerance_mm: float | None = DEFAULT_FABRICATION_TOLERANCE_MM, *, auto: bool = False,
                   alpha: float = DRAWING_TEST_ALPHA) -> tuple[Observations, MeasuredPhantom | None, dict | None, dict]:
    """Joint bundle adjustment after the per-view fits, the drawing a prior of ``tolerance_mm`` (and
    the phase-bias self-calibration on the joint fit's residuals, each correction followed by a new
    joint fit with the same gauge); updates ``fits`` in place.

    ``auto``: when the drawing test's p-value (:func:`cbctcal.calib.bundle.drawing_test`) is at least
    ``alpha`` the joint fit is discarded and the drawing kept: ``fits`` and the observations are as
    plain refine leaves them and the measured phantom is None. The report's ``phantom_refinement``
    says which and why.

    Parameters
    ----------
    obs : Observations
        The observations of the per-view fits; not changed.
    fits : ViewFits
        The per-view fits; updated in place.
    known_distance : tuple or None
        ``(i, j, mm)``, the distance between BBs i and j that sets the scale, or None.
    robust : bool
        Down-weight outlying BBs (robust loss).
    subpixel_bias : bool
        Also measure and remove the centres' sub-pixel phase bias.
    tolerance_mm : float or None
        The drawing's prior, mm per coordinate.
    auto : bool
        Keep the drawing when the drawing test passes.
    alpha : float
        The drawing test's significance level.

    Returns
    -------
    obs : Observations
        The observations later steps see (a new :class:`Observations`: the measured phantom,
        corrected centres, excluded observations masked).
    measured : MeasuredPhantom or None
        The measured phantom (None: the drawing was kept).
    subpixel : dict or None
        The phase bias' report (:func:`cbctcal.calib.phase.self_calibrate`; None without
        ``subpixel_bias``): the calibration's ``details.subpixel_bias``.
    refinement : dict
        The decision, why, the drawing test and the measured BBs' report: ``details.phantom_refinement``.
    """
    from ..camera.refine import FLAG_OUTLIERS

    subpixel = None
    given = obs
    ok = obs.usable & np.all(np.isfinite(fits.params), 1) & ((fits.flags & FLAG_FAILED) == 0)
    p0 = np.where(ok[:, None], fits.params, obs.nominal.params)
    nominal_points = obs.points.copy()
    b = bundle_adjust(obs, p0, ok, known_distance=known_distance, robust=robust, tolerance_mm=tolerance_mm)
    if subpixel_bias:
        joint = BundleRefit(b, ok, robust, tolerance_mm)
        obs, subpixel = self_calibrate(obs, joint)
        b = joint.last
    test = b.info["drawing_test"]
    unseen = b.report["bbs_unseen"]
    warnings = []
    if unseen:
        warnings.append("BB" + ("s " if len(unseen) > 1 else " ") + ", ".join(
            f"{u['bb']} (ring {u['label'][0]}, index {u['label'][1]}; {u['views']} views)" for u in unseen)
            + f" not seen in {b.info['min_views_per_bb']} or more calibrated views: left at the drawing")
    verdict = (f"drawing test chi2 {test['chi2']:.1f} on {test['dof']} degrees of freedom, p = {test['p_value']:.3g}"
               f" ({'>=' if test['p_value'] >= alpha else '<'} {alpha:g})")
    keep = auto and test["p_value"] >= alpha
    tol = b.info["prior"]["fabrication_tolerance_mm"]
    # the prior's width follows the data: the BBs' scatter about the drawing that the test's modes
    # show (type-II maximum likelihood), never wider than the file's tolerance nor below the
    # systematic floor; a phantom made as drawn then keeps the drawing's shape where the data cannot
    # tell it (the weak modes), a phantom off it is fitted as before
    width = None if keep or tol is None else min(tol, max(test["scatter_mm"], SYSTEMATIC_FLOOR_MM))
    narrowed = width is not None and width < tol
    if narrowed:
        b = bundle_adjust(replace(obs, points=b.points), b.params, ok, gauge=b.gauge, robust=robust, tolerance_mm=width)
    rep = {"decision": "kept the drawing" if keep else "refined",
           "why": (f"the BBs are where the drawing puts them, within the data's uncertainty: {verdict}" if keep else
                   f"the data show BBs off the drawing: {verdict}" if auto else
                   f"--refine-phantom asked for it ({verdict})")
           + (f"; the BBs scatter about the drawing by {test['scatter_mm']:.2g} mm per coordinate (from the data), so "
              f"the prior's width is {width:.2g} mm, not the file's {tol:g} mm" if narrowed else ""),
           "mode": "auto" if auto else "always", "drawing_test": test,
           "fabrication_tolerance_mm": tol, "prior_width_mm": width, "scatter_mm": test["scatter_mm"],
           "gauge": b.gauge.describe(),
           "bbs_unseen": unseen, "warnings": warnings}
    if keep:  # the joint fit changed neither the per-view fits nor the observations given
        obs = given
        if subpixel_bias:
            obs, subpixel = per_view_phase_bias(obs, fits, robust)
        return obs, None, subpixel, rep
    fits.params = np.where(ok[:, None], b.params, fits.params)
    fits.set_covariance(b.view_cov, ok)
    # later steps (residuals, smooth) see the measured phantom and not the excluded observations
    obs = replace(obs, points=b.points, mask=obs.mask & ~b.excluded)
    fits.flags[b.excluded.any(1)] |= FLAG_OUTLIERS
    refinement = {**rep, **b.report, "optimiser": b.info,
                  "bb_std_median_mm": float(np.nanmedian(b.points_std)),
                  "bb_shift_rms_mm": float(np.sqrt(np.mean(np.sum((b.points - nominal_points) ** 2, 1))))}
    return obs, MeasuredPhantom(points=b.points, cov=b.points_cov, cov_full=b.points_cov_full, std=b.points_std,
                                nominal_points=nominal_points, gauge=b.gauge.describe(), report=b.report,
                                labels=obs.labels.copy(), residual_px=b.residual_px, excluded=b.excluded), \
        subpixel, refinement
