"""Labels modulo the layout's own symmetries (issue 22): a marker on a half-turn axis of the rings
(on the phantom's mid-plane) decides a class of labellings, the summary says which ambiguity
remains, and a labelling the marker did not decide is a warning, not a silent fallback."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal.cli import main
from cbctcal.detect import PhantomModel, detect_scan, summarise
from cbctcal.detect.model import describe_symmetries
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel
from cbctcal.io import read_scan_info
from cbctcal.measured import BB_FOUND
from cbctcal.phantom import Pose, load_phantom, phantom_from_dict
from cbctcal.simulate import SimulationSettings, simulate_scan

SMALL = Detector(256, 256, 1.6, 1.6)


def midplane_phantom(azimuth: float = 75.0):
    """cho24 with its marker on the mid-plane (y = 0) at ``azimuth`` deg: a half-turn about the
    marker's radius maps the whole layout onto itself when ``azimuth`` is a multiple of 15 deg."""
    d = json.loads(load_phantom("cho24").to_json())
    d["name"] = "cho24-midplane"
    d["markers"] = [{"azimuth_deg": azimuth, "radius": 50.0, "y": 0.0, "diameter": 3.0}]
    return phantom_from_dict(d)


def wrong(det, truth) -> int:
    """Found BBs nearer another BB's true projection than their own, or > 1 px from it."""
    d = np.linalg.norm(det.uv[:, :, None] - truth[:, None], axis=-1)
    own = np.einsum("njj->nj", d)
    other = np.where(np.eye(truth.shape[1], dtype=bool)[None], np.inf, d).min(2)
    return int(np.sum((det.status == BB_FOUND) & ((own > 1.0) | (other < own))))


def test_the_midplane_marker_leaves_classes_of_two():
    m = PhantomModel.from_phantom(midplane_phantom())
    assert len(m.sym_align) == 24 and len(m.sym_full) == 2 and m.has_marker
    # 12 classes of two: the marker tells the 12 turns apart, not the end swap
    assert sorted(np.bincount(m.sym_class).tolist()) == [2] * 12
    assert "half-turn about the marker's radius (azimuth 75 deg)" in m.ambiguity
    # the bundled cho24 (marker off the mid-plane) decides every labelling
    m0 = PhantomModel.from_phantom(load_phantom("cho24"))
    assert len(set(m0.sym_class.tolist())) == 24 and m0.ambiguity == ""
    # without a marker: turns by 30 deg and end swaps
    m1 = PhantomModel.from_phantom(load_phantom("cho24-nomarker"))
    assert "turns by 30 deg" in m1.ambiguity and "two ends" in m1.ambiguity
    assert describe_symmetries(m1.sym_full[:1]) == ""
    # a marker on the mid-plane between two half-turn axes (azimuth 80) breaks every symmetry
    m2 = PhantomModel.from_phantom(midplane_phantom(80.0))
    assert len(m2.sym_full) == 1 and len(set(m2.sym_class.tolist())) == 24


def _scan(path, phantom, *, eta, turn, n=36, offset=(5.0, 0.0, 3.0)):
    ph = phantom.with_pose(Pose(offset, (0.0, turn, 0.0)))
    fm = FlexModel.preset("linac")
    fm = fm.set("eta", offset=fm.channels["eta"].offset + eta)
    simulate_scan(path, ph, circular_orbit(n, SMALL), fm, SimulationSettings(i0=1e5, seed=5))
    return path


@pytest.mark.parametrize("eta, turn", [(5.0, 17.0), (90.0, 90.0)])
def test_midplane_marker_labels_and_pose(tmp_path, eta, turn):
    """The case of issue 22: before, every BB was labelled one 30 deg step off and the turn
    reported 30 deg wrong with a tiny error bar; the marker now decides the labels."""
    ph = midplane_phantom()
    p = _scan(tmp_path / "mid.h5", ph, eta=eta, turn=turn)
    det, _ = detect_scan(p, phantom=ph)  # the layout only: no pose
    truth = read_scan_info(p).truth.bb_uv
    assert wrong(det, truth) == 0
    assert det.view_ok.sum() >= 35
    assert abs(det.pose["turn_deg"] - turn) < 0.1, det.pose["turn_deg"]
    assert np.all(np.abs(np.array(det.pose["offset_mm"]) - [5.0, 0.0, 3.0]) < 1.0)
    # most views are labelled by the marker itself; the others follow marker views nearby
    assert det.notes["labelling_per_view"]["marker"] >= 0.6 * 36
    s = summarise(det)
    assert "half-turn about the marker's radius" in s.labels.ambiguity
    assert "+y end along the rotation axis" in s.labels.reported_as
    assert s.warnings == [] and s.labels.undecided_views == []


def test_a_marker_never_seen_is_a_warning(tmp_path):
    """A scan of a phantom without its marker, detected as cho24 (marker expected): every view's
    labels come from the nominal gantry; the summary warns and the pose says the turn is open."""
    p = tmp_path / "nomarker.h5"
    simulate_scan(p, load_phantom("cho24-nomarker"), circular_orbit(24, SMALL), FlexModel.preset("linac"),
                  SimulationSettings(i0=1e5, seed=2))
    det, _ = detect_scan(p, phantom=load_phantom("cho24"))
    s = summarise(det)
    assert len(s.labels.undecided_views) == int(det.view_ok.sum()) > 20
    assert len(s.warnings) == 1 and "not decided by the marker (marker not found" in s.warnings[0]
    assert "views 0-23" in s.warnings[0]
    assert det.pose["turn_undecided_modulo_deg"] == pytest.approx(30.0)
    r = CliRunner().invoke(main, ["detect", str(p), "--phantom", "cho24", "-o", str(tmp_path / "b.h5")])
    assert r.exit_code == 0, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("cbctcal: warning:")]
    assert len(lines) == 1 and "not decided by the marker" in lines[0]
    assert "only modulo 30 deg" in r.stdout
    # --json carries the warning instead of printing it
    r = CliRunner().invoke(main, ["detect", str(p), "--phantom", "cho24", "-o", str(tmp_path / "b.h5"), "--force",
                                  "--json"])
    assert r.exit_code == 0 and "cbctcal: warning" not in r.stderr
    assert json.loads(r.stdout)["warnings"] == s.warnings


def test_views_follow_the_few_marker_views(tmp_path):
    """A C-arm short scan with the phantom 30 mm off at magnification 1.2: most views lose the rings
    off the panel, the marker is seen in two of the 16 usable views, and the scouts' labels came
    from the nominal geometry, which the offset phantom fools (an end swap). Before, tracking carried
    that labelling to 14 views (232 wrong labels, the views no circle: nothing checked them); now
    the views follow the marker views, nearest first, and the ones far from them are warned about."""
    from cbctcal.flex import perturb_orbit

    from .rtk_render import pose_about_axis

    mag, panel = 1.2, 448
    det = Detector(panel, panel, mag * 150.0 / panel, mag * 150.0 / panel)
    nominal = circular_orbit(60, det, sid=1536.0 / mag, sdd=1536.0, arc_deg=200.0, start_deg=133.0, direction=1)
    fm = FlexModel.preset("carm").scaled(3.0)
    fm = fm.set("eta", offset=fm.channels["eta"].offset + 180.0)
    placed = load_phantom("cho24").with_pose(pose_about_axis((30.0, 30.0, 0.0), 0.0, 10.0, 15.0))
    p = tmp_path / "carm.h5"
    simulate_scan(p, placed, nominal, fm, SimulationSettings(i0=1e5, blur_sigma_px=1.0, seed=1028))
    det_, _ = detect_scan(p, phantom=load_phantom("cho24"))
    truth = perturb_orbit(nominal, fm, 1028).project(placed.world_bbs())
    assert np.allclose(truth, read_scan_info(p).truth.bb_uv)
    assert det_.view_ok.sum() >= 14
    assert wrong(det_, truth) == 0
    assert det_.notes["labelling_per_view"]["marker"] <= 4  # the case: few marker views
    # the views far from the marker views are said to be undecided
    assert summarise(det_).warnings and "not decided by the marker" in summarise(det_).warnings[0]
