"""qa: the measures against synthetic images of known truth, the ideal-orbit FWHM against its
prediction, BB errors after a known rigid motion, verdicts, tolerance files and exit codes."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.special import erfc

from cbctcal import __version__
from cbctcal.cli import main
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.rotations import rotation_from_vector
from cbctcal.io import VolumeFile, write_volume
from cbctcal.phantom import DEFAULT_MU, load_phantom
from cbctcal.qa import (FWHM_PER_SIGMA, QAError, QASettings, Tolerances, evaluate, measure_bbs, measure_wire,
                        mtf_crossing, predict_wire_measurement, predicted_transfer, world_wire)
from cbctcal.rotations import rigid_fit
from cbctcal.grid import Volume
from cbctcal.reconstruct import fdk_arrays
from cbctcal.simulate import SimulationSettings, render_chunks

PH = load_phantom("cho24")
WIRE = world_wire(PH)


def line_volume(fwhm, voxel, *, amplitude=0.05, background=0.02, noise=0.0, minor=None, angle=0.0,
                offset=(0.037, -0.052), n_y=6, seed=0, half=7.0):
    """A volume with a straight line along y at the cho24 wire's position (shifted off the voxel
    grid by ``offset``): an elliptical Gaussian cross-section of FWHM ``fwhm`` (and ``minor``)."""
    c = np.asarray(WIRE.center)
    n = int(round(2 * half / voxel)) + 1
    grid = Volume.centred((n, n_y, n), (voxel, 2.0, voxel), (c[0], 0.0, c[2]))
    X, Z = np.meshgrid(grid.axis(0), grid.axis(2))
    dx, dz = X - c[0] - offset[0], Z - c[2] - offset[1]
    s1, s2 = fwhm / FWHM_PER_SIGMA, (minor or fwhm) / FWHM_PER_SIGMA
    ca, sa = math.cos(angle), math.sin(angle)
    q = ((ca * dx + sa * dz) / s1) ** 2 + ((-sa * dx + ca * dz) / s2) ** 2
    sl = background + amplitude * np.exp(-0.5 * q)
    rng = np.random.default_rng(seed)
    data = np.repeat(sl[:, None, :], n_y, axis=1) + rng.normal(0, noise, (n, n_y, n)) if noise else \
        np.repeat(sl[:, None, :], n_y, axis=1)
    return data.astype(np.float32), grid


# -- the wire ---------------------------------------------------------------------------------

@pytest.mark.parametrize("fwhm, voxel", [(0.8, 0.1), (0.6, 0.4), (1.5, 0.25)])
def test_synthetic_gaussian_line_fwhm_within_1_percent(fwhm, voxel):
    """Well and under-sampled (0.6 mm on 0.4 mm voxels: 1.5 voxels per FWHM), noisy, off-grid."""
    data, grid = line_volume(fwhm, voxel, noise=1e-3)
    w = measure_wire(data, grid, WIRE)
    assert w.n_ok == 6
    assert abs(w.stats("fwhm")["mean"] / fwhm - 1) < 0.01, w.fwhm
    np.testing.assert_allclose(w.x, WIRE.center[0] + 0.037, atol=0.01)
    np.testing.assert_allclose(w.z, WIRE.center[2] - 0.052, atol=0.01)


def test_elliptical_line_major_minor_and_area_fwhm():
    data, grid = line_volume(1.2, 0.1, minor=0.6, angle=0.6)
    w = measure_wire(data, grid, WIRE)
    assert abs(w.fwhm_major.mean() / 1.2 - 1) < 0.01 and abs(w.fwhm_minor.mean() / 0.6 - 1) < 0.01
    assert abs(w.fwhm.mean() / math.sqrt(1.2 * 0.6) - 1) < 0.01  # the FWHM of the same-area circle


def test_contrast_and_cnr_on_a_synthetic_image():
    amp, bg, sd = 0.05, 0.02, 2e-3
    data, grid = line_volume(0.8, 0.1, amplitude=amp, background=bg, noise=sd, n_y=12)
    w = measure_wire(data, grid, WIRE)
    assert w.contrast_reference_kind == "local background"
    assert abs(w.stats("contrast")["mean"] / (amp / bg) - 1) < 0.01
    assert abs(np.mean(w.peak) - (amp + bg)) < 1e-3 and abs(np.mean(w.background) - bg) < 1e-4
    assert abs(np.mean(w.noise) / sd - 1) < 0.05
    assert abs(w.stats("cnr")["mean"] / (amp / sd) - 1) < 0.06
    # the worst slice is no better than the mean, and the spread is that of 12 noisy slices
    assert w.stats("cnr")["worst"] <= w.stats("cnr")["mean"] and w.stats("contrast")["std"] > 0
    # in air the local background is ~0: the contrast is relative to water (documented), or to a given value
    air, grid = line_volume(0.8, 0.1, amplitude=amp, background=0.0, noise=sd)
    wa = measure_wire(air, grid, WIRE)
    assert wa.contrast_reference_kind.startswith("water")
    assert abs(wa.stats("contrast")["mean"] / (amp / DEFAULT_MU["water"]) - 1) < 0.02
    wg = measure_wire(air, grid, WIRE, settings=QASettings(contrast_reference=0.1))
    assert abs(wg.stats("contrast")["mean"] / (amp / 0.1) - 1) < 0.02


def test_mtf_of_a_gaussian_line():
    """MTF of a Gaussian of sigma s is exp(-2 pi^2 s^2 f^2) (after removing the wire's own disc)."""
    fwhm = 0.7
    data, grid = line_volume(fwhm, 0.05, background=0.0)
    w = measure_wire(data, grid, dataclasses.replace(WIRE, radius=1e-6))
    s = fwhm / FWHM_PER_SIGMA
    for level, got in ((0.5, w.mtf50), (0.1, w.mtf10)):
        want = math.sqrt(-math.log(level) / (2 * math.pi ** 2 * s ** 2))
        assert abs(got / want - 1) < 0.01, (level, got, want)


@pytest.mark.slow
def test_ideal_orbit_wire_fwhm_matches_prediction():
    """Noise-free scan on an ideal orbit: FWHM and MTF50 as the pixel aperture, the detector blur,
    the ramp filter, the interpolation and the voxel sampling predict (qa.predict_wire_psf)."""
    ph = dataclasses.replace(PH, tubes=[])
    det = Detector(128, 12, 0.8, 0.8)
    orbit = circular_orbit(360, det)
    for blur in (0.0, 0.7):
        st = SimulationSettings(noise=False, kind="line_integral", blur_sigma_px=blur)
        li = np.concatenate([b for _, b in render_chunks(orbit, ph, st, chunk=120)])
        for voxel in (0.1, 0.4):
            n = int(round(2 * 6.0 / voxel)) + 1
            g = Volume.centred((n, 2, n), (voxel, 1.0, voxel), (WIRE.center[0] + 0.03, 0.0, WIRE.center[2] - 0.02))
            rec = fdk_arrays(li.astype(np.float32), orbit, g)
            s = QASettings(search_radius=1.0)
            got = measure_wire(rec, g, WIRE, settings=s)
            want = predict_wire_measurement(orbit, WIRE, g, blur_px=blur, settings=s)
            assert got.n_ok == 2
            ratio = got.stats("fwhm")["mean"] / want.stats("fwhm")["mean"]
            assert abs(ratio - 1) < 0.02, (blur, voxel, ratio)
            if voxel == 0.1:
                assert abs(got.mtf50 / want.mtf50 - 1) < 0.03, (blur, got.mtf50, want.mtf50)
                # ... and the system's MTF itself (the transfer function, no image, no LSF)
                f = np.linspace(0, 3, 3001)
                h50 = mtf_crossing(f, predicted_transfer(orbit, WIRE.center, f, blur_px=blur), 0.5)
                assert abs(got.mtf50 / h50 - 1) < 0.03, (blur, got.mtf50, h50)


def test_wire_slices_near_bbs_and_ends_are_skipped_and_a_blank_volume_finds_nothing():
    data, grid = line_volume(0.8, 0.2, n_y=3)
    g2 = Volume(grid.shape, grid.spacing, (grid.origin[0], 74.0, grid.origin[2]))  # past the wire's end
    w = measure_wire(data, g2, WIRE)
    assert w.n_ok == 0 and any("length" in k for k in w.reasons)
    bb = np.array([[0.0, 2.5, 0.0]])  # a BB reaching into the slice at y = 2 (radius + 2 mm exclusion)
    w = measure_wire(data, grid, WIRE, bb_centres=bb, bb_radii=[0.4])
    assert w.n_ok == 2 and w.reasons == {"a BB in the slice": 1}
    blank = np.zeros_like(data)
    assert measure_wire(blank, grid, WIRE).n_ok == 0


# -- BBs ----------------------------------------------------------------------------------------

def bb_volume(points, diameters, voxel=0.5, blur=0.3, mu=0.3, seed=1, noise=2e-3):
    """Blurred balls (edge profile erfc) at ``points`` on a grid covering them."""
    lo, hi = points.min(0) - 10, points.max(0) + 10
    n = np.ceil((hi - lo) / voxel).astype(int) + 1
    grid = Volume((int(n[2]), int(n[1]), int(n[0])), (voxel,) * 3, tuple(lo))
    rng = np.random.default_rng(seed)
    data = rng.normal(0, noise, grid.shape).astype(np.float32)
    for p, d in zip(points, diameters):
        i0 = np.floor((p - 4 - lo) / voxel).astype(int)
        i1 = np.ceil((p + 4 - lo) / voxel).astype(int)
        kk, jj, ii = np.mgrid[i0[2]:i1[2], i0[1]:i1[1], i0[0]:i1[0]]
        r = np.sqrt((lo[0] + ii * voxel - p[0]) ** 2 + (lo[1] + jj * voxel - p[1]) ** 2 + (lo[2] + kk * voxel - p[2]) ** 2)
        data[i0[2]:i1[2], i0[1]:i1[1], i0[0]:i1[0]] += (mu * 0.5 * erfc((r - d / 2) / (math.sqrt(2) * blur))).astype(np.float32)
    return data, grid


def test_rigid_fit_is_exact():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(10, 3)) * 40
    r = rotation_from_vector(np.radians([2.0, -1.0, 3.0]))
    t = np.array([1.0, -2.0, 0.5])
    r2, t2 = rigid_fit(a, a @ r.T + t)
    np.testing.assert_allclose(r2, r, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-10)


def test_bb_error_after_a_known_rigid_motion():
    """The phantom moved rigidly (2 deg, 2 mm) is no error; one BB displaced by 0.4 mm is."""
    model = PH.world_bbs()
    rot = rotation_from_vector(np.radians([1.2, -0.8, 1.4]))
    t = np.array([1.5, -0.7, 0.9])
    moved = model @ rot.T + t
    data, grid = bb_volume(moved, PH.bb_diameters)
    r = measure_bbs(data, grid, PH)
    assert r.n_found == 25
    assert r.max < 0.03, r.error
    assert abs(r.rotation_deg - np.degrees(np.linalg.norm(np.radians([1.2, -0.8, 1.4])))) < 0.01
    np.testing.assert_allclose(r.translation_mm, t, atol=0.02)
    np.testing.assert_allclose(r.measured, moved, atol=0.03)
    np.testing.assert_allclose(r.apparent_diameter, PH.bb_diameters, rtol=0.05)
    bent = moved.copy()
    bent[5] += 0.4 * np.array([0.6, 0.0, 0.8])
    data, grid = bb_volume(bent, PH.bb_diameters)
    r = measure_bbs(data, grid, PH)
    assert np.argmax(r.error) == 5 and 0.3 < r.error[5] < 0.42
    assert np.delete(r.error, 5).max() < 0.06  # the rigid fit spreads a little of it over the others
    rep = evaluate(None, r, Tolerances(bb_error_max=0.5, bb_rms_max=0.05))
    verdict = {m.name: m.passed for m in rep.measurements}
    assert verdict["bb_error_max_mm"] is True and verdict["bb_error_rms_mm"] is False and not rep.passed


# -- verdicts, files, the command ------------------------------------------------------------------

def test_tolerances_from_files_and_bad_values(tmp_path):
    (tmp_path / "t.json").write_text(json.dumps({"fwhm_max": 0.8, "bb-error-max": 0.5}))
    (tmp_path / "t.toml").write_text("[tolerances]\nfwhm_max = 0.9\ncnr_min = 20\n")
    assert Tolerances.from_file(tmp_path / "t.json") == Tolerances(fwhm_max=0.8, bb_error_max=0.5)
    t = Tolerances.from_file(tmp_path / "t.toml").merged(fwhm_max=0.7, cnr_min=None)
    assert t.fwhm_max == 0.7 and t.cnr_min == 20
    (tmp_path / "bad.json").write_text(json.dumps({"fwhm": 0.8}))
    with pytest.raises(QAError, match="unknown tolerance 'fwhm'"):
        Tolerances.from_file(tmp_path / "bad.json")
    (tmp_path / "neg.json").write_text(json.dumps({"fwhm_max": -1}))
    with pytest.raises(QAError, match="non-negative"):
        Tolerances.from_file(tmp_path / "neg.json")
    (tmp_path / "broken.toml").write_text("fwhm_max = = 1")
    with pytest.raises(QAError, match="cannot read"):
        Tolerances.from_file(tmp_path / "broken.toml")


@pytest.fixture(scope="module")
def wire_file(tmp_path_factory):
    """A cbctcal-volume file holding only the wire (FWHM 0.75 mm, in air)."""
    data, grid = line_volume(0.75, 0.15, background=0.0, noise=5e-4, n_y=5)
    path = tmp_path_factory.mktemp("qa") / "wire.h5"
    write_volume(path, VolumeFile(data, np.array(grid.spacing), np.array(grid.origin),
                                  circular_orbit(4, Detector(16, 16, 1.0, 1.0)), "true", {}, PH), command="test")
    return path


def test_cli_exit_codes_json_and_report(wire_file, tmp_path):
    run = CliRunner().invoke
    r = run(main, ["qa", str(wire_file), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["cbctcal_version"] == __version__ and d["input"] == str(wire_file) and d["date"].startswith("20")
    m = {x["name"]: x for x in d["measurements"]}
    assert abs(m["wire_fwhm_mm"]["value"] / 0.75 - 1) < 0.01 and m["wire_fwhm_mm"]["passed"] is None
    assert "bb_error_max_mm" not in m  # no BB in this volume and no BB tolerance asked for
    assert d["passed"] is True and d["checked"] == 0
    assert run(main, ["qa", str(wire_file), "--fwhm-max", "0.8", "-q"]).exit_code == 0
    r = run(main, ["qa", str(wire_file), "--fwhm-max", "0.7", "--contrast-min", "1", "--json"])
    assert r.exit_code == 1
    m = {x["name"]: x for x in json.loads(r.output)["measurements"]}
    assert m["wire_fwhm_mm"]["passed"] is False and m["wire_fwhm_mm"]["tolerance"] == {"max": 0.7}
    assert m["wire_contrast"]["passed"] is True
    # a tolerance on something the volume does not hold fails: a nightly check must not pass by default
    r = run(main, ["qa", str(wire_file), "--bb-error-max", "0.5"])
    assert r.exit_code == 1 and "FAIL" in r.output and "not measured" in r.output
    tol = tmp_path / "nightly.toml"
    tol.write_text("fwhm_max = 0.7\n")
    assert run(main, ["qa", str(wire_file), "--tolerances", str(tol), "-q"]).exit_code == 1
    assert run(main, ["qa", str(wire_file), "--tolerances", str(tol), "--fwhm-max", "0.8", "-q"]).exit_code == 0
    out = tmp_path / "qa.json"
    assert run(main, ["qa", str(wire_file), "-o", str(out), "-q"]).exit_code == 0
    assert json.loads(out.read_text())["measurements"] and not list(tmp_path.glob(".*.tmp"))
    r = run(main, ["qa", str(wire_file), "-o", str(out)])  # exists, no --force
    assert r.exit_code == 2 and "exists" in r.output


def test_cli_wire_and_bbs_from_two_volumes(wire_file, tmp_path):
    """A fine region about the wire and a coarse volume holding the BBs: each measured where it is."""
    data, grid = bb_volume(PH.world_bbs(), PH.bb_diameters, voxel=0.6, blur=0.4)
    bbs = tmp_path / "bbs.h5"
    write_volume(bbs, VolumeFile(data, np.array(grid.spacing), np.array(grid.origin),
                                 circular_orbit(4, Detector(16, 16, 1.0, 1.0)), "true", {}, PH), command="test")
    r = CliRunner().invoke(main, ["qa", str(bbs), str(wire_file), "--fwhm-max", "0.8", "--bb-error-max", "0.05",
                                  "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    m = {x["name"]: x for x in d["measurements"]}
    assert m["wire_fwhm_mm"]["passed"] and abs(m["wire_fwhm_mm"]["value"] / 0.75 - 1) < 0.01  # the fine one
    assert m["bb_error_max_mm"]["passed"] and d["bbs"]["found"] == 25
    assert d["inputs"] == [str(bbs), str(wire_file)]


def test_cli_errors_are_one_line_exit_2(wire_file, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"fwhm_maximum": 1}')
    scan = tmp_path / "scan.h5"
    from cbctcal.flex import FlexModel
    from cbctcal.simulate import simulate_scan

    simulate_scan(scan, PH, circular_orbit(2, Detector(16, 16, 1.0, 1.0)), FlexModel(name="none"),
                  SimulationSettings(noise=False), command="t")
    blank = tmp_path / "blank.h5"
    write_volume(blank, VolumeFile(np.zeros((20, 4, 20), np.float32), np.ones(3), np.array([-100.0, 0, -100]),
                                   circular_orbit(4, Detector(16, 16, 1.0, 1.0)), "true", {}, PH), command="t")
    cases = [
        (["qa", str(tmp_path / "missing.h5")], "no such file"),
        (["qa", str(scan)], "cbctcal-scan file"),
        (["qa", str(wire_file), "--tolerances", str(bad)], "unknown tolerance"),
        (["qa", str(wire_file), "--contrast-reference", "sky"], "contrast-reference"),
        (["qa", str(wire_file), "--patch-radius", "2", "--noise-inner", "3"], "inner radius"),
        (["qa", str(blank)], "found neither the wire nor any BB"),
    ]
    for args, msg in cases:
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 2, (args, r.output)
        lines = r.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("cbctcal: error:") and msg in lines[0], (args, r.output)


@pytest.mark.parametrize("text, want", [("auto", "auto"), ("local", "local"), ("0.02", 0.02), (0.02, 0.02),
                                        (" 100 ", 100.0), ("sky", None), ("inf", None), ("nan", None), ("0", None),
                                        ("-1", None), ("100.5", None), (True, None)])
def test_contrast_reference_has_one_parser(text, want):
    """The library's parser decides; the CLI's --contrast-reference takes what it takes and refuses
    the rest with its message (one line, exit 2)."""
    from cbctcal.qa import parse_contrast_reference

    if want is None:
        with pytest.raises(QAError, match="contrast reference must be 'auto' or 'local' or a positive") as e:
            parse_contrast_reference(text)
        if isinstance(text, str):
            r = CliRunner().invoke(main, ["qa", "missing.h5", "--contrast-reference", text])
            assert r.exit_code == 2 and str(e.value).removeprefix("contrast reference ") in r.output, r.output
    else:
        assert parse_contrast_reference(text) == want


def test_mtf_not_measured_is_said_when_the_volume_is_narrower_than_the_lsf_patch():
    """A wire region no wider than the fit's disc (the LSF patch does not fit) gives a FWHM but no MTF, and says why."""
    data, grid = line_volume(0.7, 0.1, half=4.0)
    w = measure_wire(data, grid, WIRE)
    rep = evaluate(w, None)
    m = {x.name: x for x in rep.measurements}
    assert abs(m["wire_fwhm_mm"].value / 0.7 - 1) < 0.02
    assert not np.isfinite(m["wire_mtf50_lp_mm"].value)
    assert "not measured" in m["wire_mtf50_lp_mm"].note


def test_qa_json_round_trip_through_the_typed_reader(wire_file, tmp_path):
    """The JSON qa writes names its schema, and read_report gives back the very checks it holds."""
    from cbctcal.qa import QA_SCHEMA, QA_SCHEMA_VERSION, qa_volume, read_report, write_report

    rep = qa_volume(wire_file, Tolerances(fwhm_max=0.8, contrast_min=1000.0, bb_error_max=0.5))
    out = tmp_path / "qa.json"
    write_report(out, rep)
    d = json.loads(out.read_text())
    assert (d["schema"], d["schema_version"]) == (QA_SCHEMA, QA_SCHEMA_VERSION) == ("cbctcal-qa", 1)
    back = read_report(out)
    assert back.schema_version == 1 and back.input == str(wire_file) and back.passed is False
    assert [c.to_dict() for c in back.checks] == d["measurements"] == [m.to_dict() for m in rep.measurements]
    verdict = {c.name: c.passed for c in back.checks}
    assert verdict["wire_fwhm_mm"] is True and verdict["wire_contrast"] is False
    assert verdict["bb_error_max_mm"] is False and verdict["wire_cnr"] is None  # asked for, not there; not asked
    assert len(back.mtf) == len(back.mtf_freq_lp_mm) > 5
    d.pop("schema"), d.pop("schema_version")  # a file written before the keys: read as version 0
    out.write_text(json.dumps(d))
    assert read_report(out).schema_version == 0
    for bad, msg in (({**d, "schema": "cbctcal-volume"}, "its schema is 'cbctcal-volume'"),
                     ({**d, "schema": "cbctcal-qa", "schema_version": "1"}, "schema_version '1'"),
                     ({**d, "measurements": [{"name": "x", "tolerance": {"below": 1}}]}, "tolerance")):
        out.write_text(json.dumps(bad))
        with pytest.raises(QAError, match=msg):
            read_report(out)
