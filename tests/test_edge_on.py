"""Views with a ring seen edge-on (issue 22): the phantom tilted so that its tilt cancels the cone
angle at some gantry angles, where one ring's near and far BBs merge and only its two ends stay
apart. Such views are measured from the open ring and the other ring's separable BBs, with honest
standard errors; when a rule forbids it, the reason names the ring and the gantry angle."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal.camera.rule import EDGE_ON_FULL, EDGE_ON_MIN, view_rule
from cbctcal.calib.orbit import align_rigid, fov_grid, transform_orbit
from cbctcal.calibrate import calibrate
from cbctcal.cli import main
from cbctcal.detect import DetectSettings, detect_scan
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel
from cbctcal.io import read_scan_info, write_bbs
from cbctcal.measured import BB_FOUND, BB_MERGED
from cbctcal.phantom import Pose, load_phantom
from cbctcal.simulate import SimulationSettings, simulate_scan

SMALL = Detector(256, 256, 1.6, 1.6)


def test_the_edge_on_alternative_of_the_view_rule():
    ph = load_phantom("cho24")
    rule = view_rule(ph.bb_labels, ph.bb_positions)
    assert (EDGE_ON_FULL, EDGE_ON_MIN) == (rule.edge_full, rule.edge_min) == (10, 2)
    f = np.zeros(25, bool)
    f[:12] = True  # ring 0 whole
    f[[15, 21]] = True  # ring 1's two ends
    assert rule.usable(f, ph.bb_labels) and rule.edge_on(f, ph.bb_labels)
    f[21] = False
    assert not rule.usable(f, ph.bb_labels)
    assert "or 10 in one and 2 in the other" in rule.why_not(f, ph.bb_labels)
    f[21] = True
    f[:3] = False  # 9 + 2: short of the open ring's 10
    assert not rule.usable(f, ph.bb_labels)
    # an ordinary view is not an edge-on one
    assert not rule.edge_on(np.ones(25, bool), ph.bb_labels)
    # asking for BBs per ring drops the alternative
    strict = view_rule(ph.bb_labels, ph.bb_positions, min_per_ring=4)
    f[:3] = True
    assert strict.edge_full == 0 and not strict.usable(f, ph.bb_labels)
    assert "edge-on" in rule.describe() and "edge-on" not in strict.describe()


@pytest.fixture(scope="module")
def tilted(tmp_path_factory):
    """cho24 tilted 3 deg about x: its rings pass edge-on through the source at several gantry angles."""
    p = tmp_path_factory.mktemp("edge") / "tilt.h5"
    ph = load_phantom("cho24")
    simulate_scan(p, ph.with_pose(Pose((0.0, 0.0, 0.0), (3.0, 0.0, 0.0))), circular_orbit(60, SMALL),
                  FlexModel.preset("linac"), SimulationSettings(i0=1e5, seed=3))
    det, info = detect_scan(p, phantom=ph)
    return p, det, info


def test_edge_on_views_are_measured_with_honest_errors(tilted):
    p, det, info = tilted
    ph = load_phantom("cho24")
    rule = view_rule(ph.bb_labels, ph.bb_positions)
    edge = np.array([rule.edge_on(det.status[i] == BB_FOUND, det.labels) for i in range(60)])
    # the views exist: most of a ring merged, the view still usable from the other ring and the ends
    assert edge.sum() >= 4
    merged_ring = [max(np.sum(det.status[i, det.labels[:, 0] == r] == BB_MERGED) for r in (0, 1))
                   for i in np.flatnonzero(edge)]
    assert min(merged_ring) >= 6
    assert det.view_ok.all()
    truth = read_scan_info(p).truth
    res = calibrate(det.uv, det.sigma, det.labels, ph.world_bbs(), info.nominal, method="refine",
                    view_ok=det.view_ok, phantom=ph, truth_orbit=truth.orbit)
    assert res.accuracy.reprojection_px.rms < 0.05
    grid = fov_grid(info.nominal)
    q, t, _ = align_rigid(res.orbit, truth.orbit, grid, np.ones(60, bool))
    al = transform_orbit(res.orbit, q, t)
    per_view = np.sqrt(np.mean(np.sum((al.project(grid) - truth.orbit.project(grid)) ** 2, -1), 1))
    assert per_view[edge].max() < 0.05
    # fewer BBs, larger errors, and said so: the stated standard errors grow with them and the
    # errors they state stay honest (normalised errors of order 1, as in the other views)
    err = al.params - truth.orbit.params
    err[:, 2:5] = (err[:, 2:5] + np.pi) % (2 * np.pi) - np.pi
    z = err / res.fits.std
    assert np.nanmedian(res.fits.std[edge, :2] / np.nanmedian(res.fits.std[~edge, :2], 0)) > 1.2
    z_edge, z_rest = np.sqrt(np.nanmean(z[edge] ** 2)), np.sqrt(np.nanmean(z[~edge] ** 2))
    assert z_edge < 2.5 and z_edge < 2.0 * z_rest, (z_edge, z_rest)


def test_edge_on_views_refused_by_a_strict_rule_say_why(tilted, tmp_path):
    p, _, info = tilted
    det, info = detect_scan(p, phantom=load_phantom("cho24"), settings=DetectSettings(min_per_ring=4))
    bad = det.notes["views_not_ok"]
    assert len(bad) >= 4 and all("edge-on at gantry" in why for why in bad.values())
    bbs = tmp_path / "bbs.h5"
    write_bbs(bbs, det, info)
    r = CliRunner().invoke(main, ["calibrate", str(bbs), "-o", str(tmp_path / "f.h5")])
    assert r.exit_code == 1, r.output
    line = [ln for ln in r.stderr.splitlines() if "calibration incomplete" in ln]
    assert line and "not measured: too few BBs; ring" in line[0] and "edge-on at gantry" in line[0]
