"""Calibrate's part of a report's verdict: the :class:`~cbctcal.checks.Check` objects a flexmap
earns (the measured orbit against the nominal one, coverage, the measured views' residuals), beside
calibrate's other code; :mod:`cbctcal.report` only writes them.
"""

from __future__ import annotations

import numpy as np

from .checks import Check


#: The report's residual check: the RMS over the measured views of their BB residual RMS, px.
DEFAULT_MAX_RESIDUAL_PX = 0.5


def calibration_checks(fm, *, max_residual_px: float = DEFAULT_MAX_RESIDUAL_PX) -> list[Check]:
    """The flexmap's part of the verdict: the measured orbit against the nominal one (calibrate's
    ``details.orbit_check``, where the flexmap has it), coverage (views filled from neighbours, the
    widest arc without a measured view; calibrate's limits, as stored in the flexmap, else its
    defaults) and the residuals of the measured views. A value that is not a number fails.

    Parameters
    ----------
    fm : FlexmapFile
        The flexmap, read.
    max_residual_px : float
        Limit of the measured views' residual RMS, px (:data:`DEFAULT_MAX_RESIDUAL_PX`).

    Returns
    -------
    list of Check
        Source "calibrate".
    """
    from .calib.common import BAD_FLAGS, FLAG_FILLED, FLAG_RESIDUAL
    from .calibrate import DEFAULT_MAX_FILLED_FRACTION, DEFAULT_MAX_GAP_DEG, coverage, coverage_within

    flags = np.asarray(fm.flags, int)
    lim = fm.details.coverage
    fraction = lim.max_filled_fraction if lim is not None else None
    gap = lim.max_gap_deg if lim is not None else None
    cov = coverage(fm.nominal, (flags & FLAG_FILLED) == 0,
                   max_filled_fraction=DEFAULT_MAX_FILLED_FRACTION if fraction is None else fraction,
                   max_gap_deg=DEFAULT_MAX_GAP_DEG if gap is None else gap)
    filled_ok, gap_ok = coverage_within(cov)
    good = (flags & BAD_FLAGS) == 0
    rms = np.asarray(fm.rms_px, float)[good]
    res = float(np.sqrt(np.mean(rms ** 2))) if rms.size else float("nan")
    nres = int(np.sum((flags & FLAG_RESIDUAL) != 0))
    checks = []
    oc = fm.details.orbit_check
    if oc is not None and oc.agrees is not None:  # calibrate's check of the measured orbit against the nominal
        checks.append(Check("calibrate", "measured orbit against the nominal one",
                            "agrees" if oc.agrees else str("disagrees" if oc.why is None else oc.why), "", None,
                            bool(oc.agrees)))
    return checks + [
        Check("calibrate", "views filled from neighbours (not measured)", 100 * cov["filled_fraction"], "%",
              100 * cov["max_filled_fraction"], filled_ok),
        Check("calibrate", "widest arc without a measured view", cov["largest_gap_deg"], "deg", cov["max_gap_deg"],
              gap_ok),
        Check("calibrate", "BB residual RMS of the measured views", res, "px", max_residual_px,
              bool(res <= max_residual_px)),
        Check("calibrate", "views flagged for residuals above calibrate's threshold", nres, "views", None, None,
              decides_verdict=False),
    ]
