"""BB detection: accuracy against the simulator's truth, labels, overlaps, clutter, bad input."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal.cli import main
from cbctcal.detect import DetectSettings, PhantomModel, detect_projections, detect_scan
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel
from cbctcal.io import read_bbs, read_scan_info
from cbctcal.measured import BB_FOUND, BB_MERGED, BB_MISSING, BB_OUTSIDE
from cbctcal.phantom import Pose, load_phantom, phantom_from_dict
from cbctcal.simulate import SimulationSettings, line_integrals, simulate_scan

DEFAULT = Detector(512, 512, 0.8, 0.8)
SMALL = Detector(256, 256, 1.6, 1.6)


def _sim(path, phantom, n, det, flex="linac", **kw):
    nominal = circular_orbit(n, det)
    flex = FlexModel.preset(flex) if flex != "none" else FlexModel(name="none")
    simulate_scan(path, phantom, nominal, flex, SimulationSettings(**kw))
    return path


def wrong_labels(uv, status, truth) -> int:
    """Found BBs whose centre is > 1 px from their own truth or nearer another BB's truth."""
    found = status == BB_FOUND
    d = np.linalg.norm(uv[:, :, None] - truth[:, None], axis=-1)  # view, detected label, true BB
    own = np.einsum("njj->nj", d)
    other = np.where(np.eye(truth.shape[1], dtype=bool)[None], np.inf, d).min(2)
    return int(np.sum(found & ((own > 1.0) | (other < own))))


def errors(det, truth):
    f = det.status == BB_FOUND
    return (det.uv - truth)[f], det.sigma[f]


@pytest.fixture(scope="module")
def default_scan(tmp_path_factory):
    """The default geometry (512^2 at 0.8 mm), linac flexmap, I0 = 1e5, 24 views."""
    p = _sim(tmp_path_factory.mktemp("d") / "scan.h5", load_phantom("cho24"), 24, DEFAULT, i0=1e5, seed=1)
    det, info = detect_scan(p)
    return p, det, info


@pytest.mark.slow
def test_accuracy_default_dose(default_scan):
    _, det, info = default_scan
    e, s = errors(det, info.truth.bb_uv)
    assert len(e) > 0.8 * 24 * 21
    assert np.all(np.abs(e.mean(0)) <= 0.02), e.mean(0)
    assert np.all(np.sqrt((e ** 2).mean(0)) <= 0.03), np.sqrt((e ** 2).mean(0))
    # the uncertainty is honest: normalised errors have unit spread (within a factor ~1.6)
    z = (e / s[:, None]).std(0)
    assert np.all((z > 0.6) & (z < 1.6)), z
    assert wrong_labels(det.uv, det.status, info.truth.bb_uv) == 0
    assert det.labelling == "marker"
    assert det.view_ok.all()


@pytest.mark.slow
def test_a_blurred_panel_is_measured_with_a_soft_window(tmp_path):
    """A 1 px (sigma) blur spreads each shadow past the centroid window's edge. With a hard disc the
    noise-free centre error is ~0.023 px (it depends on where the edge cuts the pixel grid); the
    raised-cosine edge (the default) halves it."""
    p = _sim(tmp_path / "blur.h5", load_phantom("cho24"), 12, DEFAULT, i0=1e5, seed=7, noise=False, blur_sigma_px=1.0)
    rms = {}
    for taper in (0.0, 1.0):
        det, info = detect_scan(p, settings=DetectSettings(window_taper=taper))
        e, _ = errors(det, info.truth.bb_uv)
        assert len(e) > 0.8 * 12 * 21
        rms[taper] = float(np.sqrt(np.mean(e ** 2)))
    assert rms[0.0] > 0.018 and rms[1.0] < 0.6 * rms[0.0], rms
    assert DetectSettings().window_taper == 1.0
    with pytest.raises(Exception, match="taper"):
        DetectSettings(window_taper=-1)


@pytest.mark.slow
def test_merged_shadows_are_dropped_never_blended(default_scan):
    _, det, info = default_scan
    truth = info.truth.bb_uv
    model = PhantomModel.from_phantom(info.phantom)
    from cbctcal.detect.matrices import shadow_radii

    n_overlap = 0
    for i in range(len(truth)):
        r = shadow_radii(info.nominal[i], model.world, model.diameters)
        d = np.linalg.norm(truth[i][:, None] - truth[i][None], axis=-1) + np.eye(len(r)) * 1e9
        overlapping = (d < r[:, None] + r[None]).any(1)  # shadows that really overlap
        n_overlap += overlapping.sum()
        assert np.all(det.status[i][overlapping] == BB_MERGED)
        assert np.all(np.isnan(det.uv[i][overlapping]))
    assert n_overlap > 0  # the default geometry has overlaps near the ellipse ends
    e, _ = errors(det, truth)
    assert np.abs(e).max() < 0.1


@pytest.mark.slow
def test_bbs_file_round_trip_and_json(default_scan, tmp_path):
    p, _, _ = default_scan
    out = tmp_path / "bbs.h5"
    r = CliRunner().invoke(main, ["detect", str(p), "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output
    js = json.loads(r.stdout)
    assert js["labelling"] == "marker" and js["views_ok"] == 24
    assert js["found_per_view_min"] >= 12 and "status_counts" in js
    bf = read_bbs(out)
    assert bf.detections.uv.shape == (24, 25, 2)
    assert bf.truth is not None and bf.phantom.name == "cho24" and len(bf.nominal) == 24
    assert np.array_equal(bf.detections.labels, load_phantom("cho24").bb_labels)
    # the summary counts what the file holds: a found BB has a centre near its true projection,
    # every other one is NaN (with its status); the views the summary calls ok are the file's
    d, found = bf.detections, bf.detections.status == BB_FOUND
    assert js["status_counts"]["found"] == int(found.sum()) and sum(js["status_counts"].values()) == 24 * 25
    assert js["views_ok"] == int(d.view_ok.sum())
    assert np.all(np.isfinite(d.uv[found])) and np.all(np.isnan(d.uv[~found]))
    assert np.abs(d.uv[found] - bf.truth.bb_uv[found]).max() < 0.5  # px


@pytest.mark.slow
def test_low_dose_and_line_integral_input(tmp_path):
    p = _sim(tmp_path / "lo.h5", load_phantom("cho24"), 8, DEFAULT, i0=1e4, seed=2, kind="line_integral")
    det, info = detect_scan(p)
    e, s = errors(det, info.truth.bb_uv)
    assert np.all(np.sqrt((e ** 2).mean(0)) <= 0.1)
    assert np.all(np.abs(e.mean(0)) <= 0.03)
    assert wrong_labels(det.uv, det.status, info.truth.bb_uv) == 0


@pytest.mark.slow
def test_carm_and_offset_tilted_no_marker(tmp_path):
    """Small geometry, large flex, the phantom off-centre and tilted, labels from the nominal gantry."""
    ph = load_phantom("cho24-nomarker").with_pose(Pose((10.0, 0.0, 0.0), (2.0, 0.0, 0.0)))
    p = _sim(tmp_path / "c.h5", ph, 48, SMALL, flex="carm", i0=1e5, seed=3)
    det, info = detect_scan(p)
    assert det.labelling == "nominal-gantry"
    assert wrong_labels(det.uv, det.status, info.truth.bb_uv) == 0
    # at some angles the tilted ring is nearly edge-on: all its BBs merge and the view is flagged
    assert det.view_ok.mean() > 0.4
    assert len(det.notes["views_not_ok"]) == int((~det.view_ok).sum())
    e, _ = errors(det, info.truth.bb_uv)
    assert np.sqrt((e ** 2).mean()) < 0.06  # BBs are only ~2 px wide here


def test_marker_resolves_a_wrong_nominal_gantry():
    """The nominal orbit is 40 deg off: the marker still gives the right labels; without it
    (and within +/- 15 deg) the nominal gantry does."""
    ph = load_phantom("cho24")
    true = circular_orbit(6, SMALL, start_deg=40.0)
    li = line_integrals(true, ph)
    truth = true.project(ph.world_bbs())
    wrong_nominal = circular_orbit(6, SMALL, start_deg=0.0)
    det = detect_projections([(0, li)], wrong_nominal, ph, "line_integral", None)
    assert np.sum(det.status == BB_FOUND) > 6 * 14
    assert wrong_labels(det.uv, det.status, truth) == 0
    assert det.notes["labelling_per_view"]["marker"] >= 4

    nm = load_phantom("cho24-nomarker")
    li2 = line_integrals(circular_orbit(6, SMALL, start_deg=10.0), nm)
    truth2 = circular_orbit(6, SMALL, start_deg=10.0).project(nm.world_bbs())
    det2 = detect_projections([(0, li2)], wrong_nominal, nm, "line_integral", None)
    assert det2.labelling == "nominal-gantry"
    assert np.sum(det2.status == BB_FOUND) > 6 * 14
    assert wrong_labels(det2.uv, det2.status, truth2) == 0


def _cho24_dict():
    return json.loads(load_phantom("cho24").to_json())


@pytest.mark.slow
def test_clutter_is_never_labelled(tmp_path):
    d = _cho24_dict()
    d["wires"].append({"center": [-30.0, 0.0, 5.0], "axis": [0, 1, 0], "diameter": 0.5, "length": 140.0})
    # a metal clip across the field, near ring 1 (not along the axis)
    d["wires"].append({"center": [0.0, 42.0, 30.0], "axis": [1, 0.15, 0], "diameter": 1.0, "length": 40.0})
    ph = phantom_from_dict(d)
    p = _sim(tmp_path / "clutter.h5", ph, 24, DEFAULT, i0=1e5, seed=5)
    det, info = detect_scan(p)
    truth = info.truth.bb_uv
    assert wrong_labels(det.uv, det.status, truth) == 0
    e, _ = errors(det, truth)
    assert np.abs(e).max() < 0.15
    assert det.view_ok.mean() > 0.8


def test_missing_bb_is_reported_missing(tmp_path):
    full = load_phantom("cho24")
    keep = [i for i in range(full.n_bbs) if tuple(full.bb_labels[i]) != (0, 3)]
    bbs = [{"position": [float(x) for x in full.bb_positions[i]], "diameter": float(full.bb_diameters[i]),
            "ring": int(full.bb_labels[i, 0]), "index": int(full.bb_labels[i, 1])} for i in keep]
    d = _cho24_dict()
    d.update(kind="bb-list", bbs=bbs, markers=[])
    d.pop("rings")
    p = _sim(tmp_path / "miss.h5", phantom_from_dict(d), 12, SMALL, i0=1e5, seed=6)
    det, info = detect_scan(p, phantom=full)
    j = int(np.flatnonzero((full.bb_labels[:, 0] == 0) & (full.bb_labels[:, 1] == 3))[0])
    assert not np.any(det.status[:, j] == BB_FOUND)
    assert np.all(np.isnan(det.uv[:, j]))
    assert np.sum(det.status[:, j] == BB_MISSING) >= 2  # elsewhere it would have been merged anyway
    others = np.delete(np.arange(full.n_bbs), j)
    assert np.sum(det.status[:, others] == BB_FOUND) > 12 * 13


def test_outside_the_panel(tmp_path):
    ph = load_phantom("cho24").with_pose(Pose((0.0, 68.0, 0.0), (0.0, 0.0, 0.0)))
    det_small = Detector(256, 200, 1.6, 1.6)
    li = line_integrals(circular_orbit(4, det_small), ph)
    res = detect_projections([(0, li)], circular_orbit(4, det_small), ph, "line_integral", None)
    truth = circular_orbit(4, det_small).project(ph.world_bbs())
    off = (truth[..., 1] < 0) | (truth[..., 1] > 199)
    assert off.any() and np.all(res.status[off] == BB_OUTSIDE)
    assert not res.view_ok.any()  # one ring is off the panel: not enough for calibration
    assert all("too few" in v for v in res.notes["views_not_ok"].values())


# ------------------------------------------------------------------------------------------
# bad input: one line and exit 2, or the view flagged
# ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def small_scan(tmp_path_factory):
    return _sim(tmp_path_factory.mktemp("s") / "small.h5", load_phantom("cho24"), 6, SMALL, i0=1e5, seed=7)


def _cli_error(args):
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2, (r.exit_code, r.output)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cbctcal: error:"), r.stderr
    assert "Traceback" not in r.output
    return lines[0]


def test_nan_and_blank_views_are_flagged(small_scan, tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(small_scan.read_bytes())
    with h5py.File(bad, "a") as f:
        f["projections"][2, 10:20, 10:20] = np.nan
        f["projections"][4] = 0.0
    out = tmp_path / "b.h5"
    r = CliRunner().invoke(main, ["detect", str(bad), "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output
    js = json.loads(r.stdout)
    assert js["views_not_ok"] == 2
    assert "NaN" in js["views_not_ok_reasons"]["2"]
    assert "4" in js["views_not_ok_reasons"]
    bf = read_bbs(out)
    assert not bf.detections.view_ok[2] and not bf.detections.view_ok[4]
    assert bf.detections.view_ok[[0, 1, 3, 5]].all()


def test_bad_files_exit_2(small_scan, tmp_path):
    out = str(tmp_path / "o.h5")
    _cli_error(["detect", str(tmp_path / "nope.h5"), "-o", out])
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5 at all" * 100)
    _cli_error(["detect", str(junk), "-o", out])
    trunc = tmp_path / "trunc.h5"
    data = small_scan.read_bytes()
    trunc.write_bytes(data[: int(len(data) * 0.6)])
    _cli_error(["detect", str(trunc), "-o", out])
    # a cbctcal file of the wrong kind
    bbs = tmp_path / "bbs.h5"
    assert CliRunner().invoke(main, ["detect", str(small_scan), "-o", str(bbs)]).exit_code == 0
    assert "cbctcal-bbs" in _cli_error(["detect", str(bbs), "-o", out])


def test_no_bbs_or_wrong_phantom_exit_2(small_scan, tmp_path):
    out = str(tmp_path / "o.h5")
    d = _cho24_dict()
    d["rings"]["ring_diameter"] = 60.0
    d["markers"] = []
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps(d))
    msg = _cli_error(["detect", str(small_scan), "--phantom", str(wrong), "-o", out])
    assert "phantom" in msg
    # a scan of an empty tube (no BBs on the panel)
    e = _cho24_dict()
    e.update(kind="bb-list", bbs=[{"position": [0.0, 500.0, 0.0], "diameter": 2.0}], markers=[])
    e.pop("rings")
    empty = _sim(tmp_path / "empty.h5", phantom_from_dict(e), 3, SMALL, i0=1e5, seed=8)
    msg = _cli_error(["detect", str(empty), "--phantom", "cho24", "-o", out])
    assert "no BBs" in msg


def test_settings_and_incomplete_input_raise():
    from cbctcal.detect import DetectError

    with pytest.raises(DetectError):
        DetectSettings(window_margin=0.1)
    with pytest.raises(DetectError, match="only 0 of 1"):
        detect_projections([], circular_orbit(1, SMALL), load_phantom("cho24"), "line_integral", None)


# ------------------------------------------------------------------------------------------
# detection without the pose (issue 15): only the phantom file is told, as for a real scan
# ------------------------------------------------------------------------------------------

def _posed_scan(path, phantom_name, n, det, *, eta=0.0, pose=((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), flex="linac",
                arc=360.0, start=0.0, direction=1, i0=1e5, seed=11):
    """A scan whose phantom lies in ``pose`` and whose panel is rotated by ``eta`` deg in-plane."""
    ph = load_phantom(phantom_name).with_pose(Pose(*pose))
    nominal = circular_orbit(n, det, arc_deg=arc, start_deg=start, direction=direction)
    fm = FlexModel.preset(flex) if flex != "none" else FlexModel(name="none")
    simulate_scan(path, ph, nominal, fm.set("eta", offset=float(eta)), SimulationSettings(i0=i0, seed=seed))
    return path


def _enough(view_ok, usable) -> bool:
    """The issue's criterion: >= 98 % of the views usable from the truth are found usable."""
    return int(np.sum(view_ok & usable)) >= int(np.floor(0.98 * np.sum(usable)))


def _usable_from_truth(info, model):
    """Views where enough BBs are unmerged and wholly on the panel, counted from the truth."""
    from cbctcal.detect import usable_from_truth

    return usable_from_truth(info.truth.orbit, info.phantom.world_bbs(), model.diameters, model.rule, model.labels)[0]


@pytest.mark.slow
@pytest.mark.parametrize("eta", [90.0, 180.0])
def test_any_panel_rotation(tmp_path, eta):
    p = _posed_scan(tmp_path / "rot.h5", "cho24", 24, SMALL, eta=eta, pose=((5.0, 0.0, -5.0), (0.5, 20.0, 0.0)))
    det, info = detect_scan(p, phantom=load_phantom("cho24"))  # the pose is not told
    truth = read_scan_info(p).truth.bb_uv
    assert wrong_labels(det.uv, det.status, truth) == 0
    usable = _usable_from_truth(read_scan_info(p), PhantomModel.from_phantom(load_phantom("cho24")))
    assert _enough(det.view_ok, usable) and usable.sum() >= 18
    e = (det.uv - truth)[det.status == BB_FOUND]
    assert np.sqrt((e ** 2).mean()) < 0.05
    assert det.notes["start_per_view"]["pose-free"] <= 8 + 2  # the scouts, then tracking


@pytest.mark.slow
def test_tilted_and_turned_phantom_and_its_pose(tmp_path):
    """Tilted 8 deg about x and turned 13 deg about its axis, 12 mm off-centre: found, labelled and
    the pose measured to a small fraction of a degree (the scan's truth is not read by detect)."""
    pose = ((12.0, -6.0, 8.0), (8.0, 13.0, 0.0))
    p = _posed_scan(tmp_path / "tilt.h5", "cho24", 36, SMALL, pose=pose, eta=0.7)
    det, info = detect_scan(p, phantom=load_phantom("cho24"))
    truth = read_scan_info(p).truth.bb_uv
    assert wrong_labels(det.uv, det.status, truth) == 0
    usable = _usable_from_truth(read_scan_info(p), PhantomModel.from_phantom(load_phantom("cho24")))
    assert _enough(det.view_ok, usable)
    ps = det.pose
    assert abs(ps["tilt_x_deg"] - 8.0) < 0.1 and abs(ps["turn_deg"] - 13.0) < 0.2 and abs(ps["tilt_z_deg"]) < 0.1
    # the linac flexmap moves the orbit's centre by ~0.5 mm: the offset is the phantom's from it
    assert np.all(np.abs(np.array(ps["offset_mm"]) - pose[0]) < 1.5)
    assert all(0 < v < 1.0 for v in ps["offset_std_mm"])
    # stored in the BB file and printed by the CLI
    out = tmp_path / "bbs.h5"
    r = CliRunner().invoke(main, ["detect", str(p), "--phantom", "cho24", "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output
    js = json.loads(r.stdout)
    assert abs(js["phantom_pose"]["turn_deg"] - 13.0) < 0.2
    bf = read_bbs(out)
    assert abs(bf.detections.pose["tilt_x_deg"] - 8.0) < 0.1
    assert bf.detections.view_matrix.shape == (36, 3, 4)
    i = int(np.flatnonzero(det.view_ok)[0])
    f = det.status[i] == BB_FOUND
    X = np.c_[load_phantom("cho24").world_bbs(), np.ones(25)] @ bf.detections.view_matrix[i].T
    assert np.abs(X[f, :2] / X[f, 2:] - det.uv[i, f]).max() < 0.1  # the matrix reprojects the centres


@pytest.mark.parametrize("flip", ["cols", "rows"])
def test_mirrored_panel_is_refused_with_the_flip_hint(small_scan, tmp_path, flip):
    bad = tmp_path / "mirror.h5"
    bad.write_bytes(small_scan.read_bytes())
    with h5py.File(bad, "a") as f:
        a = f["projections"][()]
        f["projections"][...] = a[:, :, ::-1] if flip == "cols" else a[:, ::-1, :]
    msg = _cli_error(["detect", str(bad), "--phantom", "cho24", "-o", str(tmp_path / "o.h5")])
    assert "mirrored" in msg and "--flip-cols" in msg and "--flip-rows" in msg
    assert not (tmp_path / "o.h5").exists()


@pytest.mark.slow
def test_helix_phantom_detected_and_calibrated_end_to_end(tmp_path):
    """The bundled helix (8 BBs + marker, no rings): any pose, panel rotated, labels right, and
    calibrate (DLT start + refine) to the truth."""
    from cbctcal.calibrate import calibrate

    p = _posed_scan(tmp_path / "helix.h5", "example-bblist", 36, SMALL, eta=35.0, flex="carm",
                    pose=((8.0, 5.0, -6.0), (4.0, 40.0, -3.0)))
    det, info = detect_scan(p, phantom=load_phantom("example-bblist"))
    info = read_scan_info(p)
    assert wrong_labels(det.uv, det.status, info.truth.bb_uv) == 0
    assert det.view_ok.sum() >= 34
    r = calibrate(det.uv, det.sigma, det.labels, load_phantom("example-bblist").world_bbs(), info.nominal,
                  view_ok=det.view_ok, truth_orbit=info.truth.orbit, phantom=info.phantom)
    assert r.accuracy.reprojection_px.rms < 0.05


@pytest.mark.slow
def test_blank_first_views_lose_nothing(tmp_path):
    """Tracking starts from the best view and runs both ways: 20 blank views at the start cost only
    themselves."""
    p = _posed_scan(tmp_path / "blank.h5", "cho24", 60, SMALL, pose=((3.0, 0.0, 0.0), (1.0, 7.0, 0.0)))
    with h5py.File(p, "a") as f:
        f["projections"][:20] = float(f.attrs.get("i0", 1e5)) if "i0" in f.attrs else 1e5
    det, info = detect_scan(p, phantom=load_phantom("cho24"))
    info = read_scan_info(p)
    assert not det.view_ok[:20].any()
    assert all("blank" in det.notes["views_not_ok"][str(i)] for i in range(20))
    usable = _usable_from_truth(info, PhantomModel.from_phantom(load_phantom("cho24")))
    assert _enough(det.view_ok[20:], usable[20:]) and usable[20:].sum() >= 35
    assert wrong_labels(det.uv, det.status, info.truth.bb_uv) == 0
    from cbctcal.calibrate import calibrate

    r = calibrate(det.uv, det.sigma, det.labels, load_phantom("cho24").world_bbs(), info.nominal,
                  view_ok=det.view_ok, truth_orbit=info.truth.orbit, phantom=info.phantom)
    from cbctcal.calib.common import FLAG_FAILED, FLAG_FILLED, FLAG_RESIDUAL, FLAG_TOO_FEW

    measured = (r.fits.flags & (FLAG_TOO_FEW | FLAG_FILLED | FLAG_FAILED | FLAG_RESIDUAL)) == 0
    assert not measured[:20].any() and measured[20:].sum() >= 35
    assert r.accuracy.reprojection_px.rms < 0.05


@pytest.mark.slow
def test_carm_short_scan_ccw_with_an_offcentre_tilted_phantom(tmp_path):
    """A C-arm short scan: 200 deg from gantry 250, counter-clockwise, large flex, the phantom 8 mm
    off, tilted 1.5 / -1 deg and turned 11 deg, I0 3e4."""
    p = _posed_scan(tmp_path / "carm.h5", "cho24", 50, SMALL, flex="carm", arc=200.0, start=250.0, direction=-1,
                    eta=0.8, pose=((8.0, 0.0, 3.0), (1.5, 11.0, -1.0)), i0=3e4)
    det, info = detect_scan(p, phantom=load_phantom("cho24"))
    info = read_scan_info(p)
    assert wrong_labels(det.uv, det.status, info.truth.bb_uv) == 0
    usable = _usable_from_truth(info, PhantomModel.from_phantom(load_phantom("cho24")))
    assert _enough(det.view_ok, usable) and usable.sum() >= 40


@pytest.mark.slow
def test_a_view_labelled_against_its_neighbours_is_flagged():
    """Issue 17 item 5, detect's side: a view whose marker says one labelling while both neighbours
    (moved about the measured axis) say a symmetric other is flagged, never passed on."""
    ph = load_phantom("cho24")
    true = circular_orbit(24, SMALL)
    li = line_integrals(true, ph)
    turned = ph.with_pose(Pose((0.0, 0.0, 0.0), (0.0, 30.0, 0.0)))  # the rings map onto themselves, the marker moves
    li[12] = line_integrals(true[12:13], turned)[0]
    det = detect_projections([(0, li)], true, ph, "line_integral", None)
    assert not det.view_ok[12]
    assert 12 in det.notes["views_labels_disagree"] and "disagree" in det.notes["views_not_ok"]["12"]
    assert not np.any(det.status[12] == BB_FOUND)  # its labels are not passed on
    assert det.view_ok[[11, 13]].all() and det.view_ok.sum() >= 22
    assert wrong_labels(det.uv, det.status, true.project(ph.world_bbs())) == 0  # nor copied to its neighbours


def test_phantom_pose_of_the_notes_is_written_as_they_keep_it():
    """The detect summary's typed pose writes the notes' dict back key for key, in its order (the keys
    a pose has only sometimes, and any unknown key last); no pose stays None."""
    from cbctcal.detect.axis import PhantomPose

    notes = {"offset_mm": [0.1, -0.2, 0.3], "offset_std_mm": [0.01, 0.02, 0.03], "tilt_x_deg": 1.0,
             "tilt_z_deg": -0.5, "turn_deg": 13.0, "tilt_x_std_deg": 0.1, "tilt_z_std_deg": 0.1, "turn_std_deg": 0.2,
             "views": 36, "orbit_radius_mm": 1000.0, "axis_fit_rms_mm": 0.01, "convention": "fixed frame",
             "turn_undecided_modulo_deg": 90.0, "from_another_version": 1}
    p = PhantomPose.from_notes(notes)
    assert p.turn_deg == 13.0 and p.turn_undecided_modulo_deg == 90.0 and p.ambiguity is None
    assert json.dumps(p.to_dict()) == json.dumps(notes)
    assert PhantomPose.from_notes(None) is None
