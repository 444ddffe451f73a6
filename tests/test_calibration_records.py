"""Issue 26 (typed results, part 2): the registry of calibration methods, the calibration's details,
orbit summary and accuracy as typed records (read back from a flexmap's JSON with ``from_dict``, written
byte for byte as before) and the checks' per-source JSON layouts."""

from __future__ import annotations

import json

import pytest

from cbctcal.calib.methods import METHOD_RECORDS, METHODS_BY_NAME, METHODS_HELP
from cbctcal.calibrate import METHODS
from cbctcal.checks import LAYOUTS, Check
from cbctcal.io.flexmap import (Accuracy, CalibrationDetails, Coverage, OrbitCheck, OrbitSummary, PhantomRefinement,
                                SubpixelBias)


def test_methods_come_from_the_registry_in_order():
    assert METHODS == ("refine", "cho", "dlt", "smooth", "single-bb") == tuple(m.name for m in METHOD_RECORDS)
    assert [m.name for m in METHOD_RECORDS if m.refine_phantom] == ["refine", "smooth"]
    assert [m.name for m in METHOD_RECORDS if m.two_ring] == ["cho"]
    assert METHODS_BY_NAME["smooth"].per_view == "refine" and METHODS_BY_NAME["smooth"].smoothing
    assert METHODS_BY_NAME["single-bb"].per_view is None
    assert [m.name for m in METHOD_RECORDS if m.closed_form] == ["cho", "dlt"]
    assert METHODS_HELP.startswith("refine: per-view Levenberg-Marquardt") and METHODS_HELP.endswith("for comparison.")


def test_refine_phantom_refused_for_a_method_without_it():
    import numpy as np

    from cbctcal.calibrate import calibrate
    from cbctcal.camera.rule import CalibrationError

    with pytest.raises(CalibrationError, match="works with --method refine or smooth, not dlt"):
        calibrate(np.zeros((1, 1, 2)), None, np.zeros((1, 2), int), np.zeros((1, 3)), None, method="dlt",
                  refine_phantom=True)


def test_details_read_back_in_the_files_order():
    d = {"refine_starts": {"cho": 3, "dlt": 0, "nominal": 0}, "subpixel_bias": {"applied": False},
         "order": 2, "cv_scores": {"1": 0.5}, "steps_at_views": [], "coverage": {"complete": True},
         "orbit_check": {"agrees": True}, "from_another_version": 1}
    det = CalibrationDetails.from_dict(d)
    assert det.refine_starts["cho"] == 3 and det.smooth["order"] == 2 and det.bb is None
    assert det.extra == {"from_another_version": 1}
    assert json.dumps(det.to_dict()) == json.dumps(d)
    assert isinstance(det.coverage, Coverage) and det.coverage.complete is True and det.coverage.views is None
    assert isinstance(det.orbit_check, OrbitCheck) and det.orbit_check.agrees is True
    assert isinstance(det.subpixel_bias, SubpixelBias) and det.subpixel_bias.applied is False
    assert CalibrationDetails.from_dict(None).to_dict() == {}
    assert list(CalibrationDetails(bb=4, coverage=Coverage()).to_dict()) == ["bb", "coverage"]


def test_parts_read_back_as_read():
    # another version's part: its keys in another order, a null this one leaves out, a key it does not know
    r = {"why": "", "decision": "kept the drawing", "bb_shift_rms_mm": None, "new_key": [1],
         "drawing_test": {"p_value": 0.5, "dof": 68, "chi2": 60.0}}
    pr = PhantomRefinement.from_dict(r)
    assert pr.decision == "kept the drawing" and pr.drawing_test.dof == 68 and pr.extra == {"new_key": [1]}
    assert json.dumps(pr.to_dict()) == json.dumps(r)
    c = {"agrees": False, "why": "off", "views": [1], "reference_view": None, "max_gantry_deg": None}
    oc = OrbitCheck.from_dict(c)
    assert oc.reference_view is None and json.dumps(oc.to_dict()) == json.dumps(c)
    assert OrbitCheck(agrees=True).to_dict() == {"agrees": True}  # made here: the keys it has


def test_summary_and_accuracy_read_back():
    s = {"rotation_axis_direction": [0, 0, 1], "rotation_axis_point_mm": [0, 0, 0], "isocentre_mm": [0, 0, 0],
         "central_ray_miss_rms_mm": 0.1, "mean_sid_mm": 1000.0, "mean_sdd_mm": 1500.0,
         "source_circle_radius_mm": 1000.0, "detector_circle_radius_mm": 500.0, "detector_axis_tilt_deg": 0.0,
         "source_deviation_rms_mm": {"radial": 0.0, "axial": 0.0},
         "detector_deviation_rms_mm": {"radial": 0.0, "axial": 0.0}, "piercing_point_mean_px": [1.0, 2.0]}
    o = OrbitSummary.from_dict(s)
    assert o.mean_sid_mm == 1000.0 and o.phantom_pose is None and json.dumps(o.to_dict()) == json.dumps(s)
    a = {"sid": {"rms": 1.0, "max": 2.0, "units": "mm"}, "reprojection_px": {"rms": 0.1, "max": 0.2, "units": "px"},
         "reprojection_mm_iso": {"rms": 0.05, "max": 0.1, "units": "mm"},
         "alignment": {"rotation_deg": 0.0, "translation_mm": [0, 0, 0]}}
    acc = Accuracy.from_dict(a)
    assert acc.error("sid").max == 2.0 and acc.error("reprojection_px").rms == 0.1
    assert acc.rms() == {"sid": 1.0, "reprojection_px": 0.1, "reprojection_mm_iso": 0.05}
    assert json.dumps(acc.to_dict()) == json.dumps(a)


def test_each_source_has_its_layout():
    assert set(LAYOUTS) == {"qa", "compare"}
    qa = Check("qa", "mtf", 0.5, "lp/mm", 0.4, True, bound="min", details={"spread": 0.1, "worst": 0.45, "n": 3})
    assert list(qa.to_dict()) == ["name", "value", "units", "description", "spread", "worst", "n", "tolerance",
                                  "passed", "note"]
    assert qa.to_dict()["tolerance"] == {"min": 0.4}
    assert Check.from_qa_dict(qa.to_dict()).to_dict() == qa.to_dict()
    cmp_ = Check("compare", "theta", 0.1, "deg", 0.1, True, details={"at_gantry_deg": 3.0})
    assert list(cmp_.to_dict()) == ["name", "value", "tolerance", "units", "passed", "gating", "at_gantry_deg"]
    other = Check("calibrate", "x", float("nan"), "px", note="why")
    assert other.to_dict() == {"source": "calibrate", "name": "x", "value": None, "units": "px", "tolerance": None,
                               "bound": "max", "passed": None, "decides_verdict": True, "note": "why"}
