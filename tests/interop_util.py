"""Helpers shared by the import / export / compare / report tests (no itk here)."""

from __future__ import annotations

import numpy as np

from cbctcal.calib.common import FLAG_NAMES
from cbctcal.geometry import Orbit
from cbctcal.io import FlexmapFile, write_flexmap
from cbctcal.io.flexmap import OrbitSummary
from cbctcal.phantom import load_phantom


def _default_std(n: int) -> np.ndarray:
    """Per-view standard errors of a well-determined calibration: 0.01 mm, 1e-5 rad (0.01 mm at 1 m)."""
    from cbctcal.geometry import ANGLE_PARAMS, PARAM_NAMES

    return np.tile([1e-5 if p in ANGLE_PARAMS else 0.01 for p in PARAM_NAMES], (n, 1))


def write_test_flexmap(path, orbit: Orbit, nominal: Orbit, *, method: str = "refine", rms_px=None,
                       flags=None, std=None) -> None:
    """A cbctcal-flexmap file holding ``orbit`` as the calibration of ``nominal`` (no images needed)."""
    n = len(orbit)
    rms = np.full(n, 0.05) if rms_px is None else np.asarray(rms_px, float)
    fm = FlexmapFile(
        orbit=orbit, nominal=nominal, method=method, std=_default_std(n) if std is None else std,
        corr=np.tile(np.eye(9), (n, 1, 1)), rms_px=rms, max_px=2 * rms, chi2=np.ones(n), n_bbs=np.full(n, 24),
        flags=np.zeros(n, int) if flags is None else np.asarray(flags, int), flag_names=FLAG_NAMES,
        summary=OrbitSummary(mean_sid_mm=float(orbit.param("sid").mean())), phantom=load_phantom("cho24"))
    write_flexmap(path, fm, command="test")
