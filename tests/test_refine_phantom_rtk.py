"""--refine-phantom auto on a scan it did not render (issue 16): a small itk-rtk scan of a perfect,
posed phantom, brought in through `cbctcal import` with only the drawing's name, then detect and
calibrate as a user would. The drawing test must keep the drawing (and the result be plain
refine's); forced refinement must take the prior's width from the data and keep the BBs; a displaced
phantom must be refined."""

from __future__ import annotations

import numpy as np
import pytest

from cbctcal.calibrate import calibrate
from cbctcal.detect import DetectSettings, detect_scan
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.phantom import Pose, load_phantom

from .rtk_render import read_truth, render_rtk_scan

pytestmark = pytest.mark.slow  # RTK-rendered scans (itk-rtk), end to end

DET = Detector(256, 256, 0.8, 0.8)  # the rings' shadows (+-94 px) on a small panel
POSE = Pose((1.5, -2.0, 3.0), (0.4, 0.0, -0.3))
N = 12


@pytest.fixture(scope="module")
def rtk_perfect(tmp_path_factory, rtk):
    ph = load_phantom("cho24")
    nom = circular_orbit(N, DET)
    true = perturb_orbit(nom, FlexModel.preset("linac"), 5)
    scan = render_rtk_scan(tmp_path_factory.mktemp("rtk16"), true, nom, ph.with_pose(POSE), rays=3, i0=1e5, seed=3)
    det, info = detect_scan(scan, settings=DetectSettings(max_offset=2.5, max_moved=2.5))
    return ph, det, info, read_truth(scan)


def test_auto_keeps_an_exact_drawing_on_an_rtk_rendered_scan(rtk_perfect):
    ph, det, info, truth = rtk_perfect
    assert det.view_ok.sum() == N and info.phantom.pose == Pose()  # imported without its pose
    kw = dict(view_ok=det.view_ok, phantom=ph, truth_orbit=truth.orbit)
    auto = calibrate(det.uv, det.sigma, det.labels, ph.world_bbs(), info.nominal, refine_phantom="auto", **kw)
    d = auto.details.phantom_refinement
    assert d.decision == "kept the drawing", d.why
    assert auto.phantom_measured is None
    plain = calibrate(det.uv, det.sigma, det.labels, ph.world_bbs(), info.nominal, **kw)
    assert np.allclose(auto.orbit.params, plain.orbit.params, atol=1e-9, rtol=0)
    assert plain.accuracy.reprojection_px.rms < 0.03  # the scan is calibrated, not just consistent
    # forced refinement: the data show no scatter, the prior narrows to the floor, the BBs stay put
    forced = calibrate(det.uv, det.sigma, det.labels, ph.world_bbs(), info.nominal, refine_phantom=True, **kw)
    df = forced.details.phantom_refinement
    assert df.decision == "refined" and df.prior_width_mm < df.fabrication_tolerance_mm
    assert df.bb_shift_rms_mm <= 0.005
    rep = lambda r: r.accuracy.reprojection_px.rms  # noqa: E731
    assert rep(forced) <= 1.3 * rep(plain), (rep(forced), rep(plain))  # measured 1.02x
    # without any prior the joint fit moves the BBs along the weak modes (measured 0.0055 mm, 2.2x refine)
    loose = calibrate(det.uv, det.sigma, det.labels, ph.world_bbs(), info.nominal, refine_phantom=True,
                      fabrication_tolerance=np.inf, **kw)
    assert rep(forced) < rep(loose) and df.bb_shift_rms_mm < loose.details.phantom_refinement.bb_shift_rms_mm
    # a phantom 0.2 mm off its drawing: the same centres against a drawing with BBs moved is refused
    rng = np.random.default_rng(7)
    off = ph.world_bbs() + rng.normal(0, 0.2 / np.sqrt(3), (ph.n_bbs, 3))
    moved = calibrate(det.uv, det.sigma, det.labels, off, info.nominal, refine_phantom="auto",
                      max_rms_px=np.inf, max_chi2_dof=np.inf, **kw)
    dm = moved.details.phantom_refinement
    assert dm.decision == "refined" and dm.drawing_test.p_value < 1e-6
