"""cbctcal compare: verdicts on known drifts, interpolation when the angles differ, phantom placement
taken out by the rigid alignment, exit codes 0 / 1 / 2 and the JSON / CSV outputs."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal.cli import main
from cbctcal.checks import Check
from cbctcal.results import Result
from cbctcal.compare import (CompareAlignment, CompareError, CompareSummary, CoverageDetails, DriftDetails,
                             compare_flexmaps, compare_orbits, interpolate_over_gantry, moving_average)
from cbctcal.geometry import Detector, circular_orbit, transform_orbit
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.rotations import rotation_from_vector

from .interop_util import write_test_flexmap

DET = Detector(256, 256, 1.6, 1.6)
LINAC = FlexModel.preset("linac")


def machine(n=120, flex=LINAC, seed=1, **kw):
    nominal = circular_orbit(n, DET, **kw)
    return perturb_orbit(nominal, flex, seed), nominal


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cmp")
    out = {}
    base = machine(seed=1)
    write_test_flexmap(d / "baseline.h5", *base)
    out["baseline"] = d / "baseline.h5"
    # tonight, same machine: another night's jitter, 90 views at other angles
    same = machine(90, seed=2, start_deg=1.0)
    write_test_flexmap(d / "same.h5", *same)
    out["same"] = d / "same.h5"
    # tonight, the panel has slipped 1 mm laterally
    slipped = machine(90, LINAC.set("detector_u", offset=LINAC.channels["detector_u"].offset + 1.0,
                                    sin=LINAC.channels["detector_u"].sin), seed=2, start_deg=1.0)
    write_test_flexmap(d / "slipped.h5", *slipped)
    out["slipped"] = d / "slipped.h5"
    return out


def run(args):
    return CliRunner().invoke(main, ["compare", *map(str, args)])


def check(summary, name):
    return next(c for c in summary["checks"] if c["name"] == name)


def test_same_machine_passes_exit_0(files):
    r = run([files["baseline"], files["same"], "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.output)
    assert s["passed"] and s["verdict"] == "pass" and s["failed"] == []
    assert s["views_compared"] == 90 and s["views_not_covered"] == 0
    assert s["reprojection_shift_mm"]["max"] < 0.1
    assert s["baseline"]["views"] == 120 and s["tonight"]["views"] == 90


def test_known_detector_slip_is_drift_exit_1(files):
    r = run([files["baseline"], files["slipped"], "--json"])
    assert r.exit_code == 1, r.output
    s = json.loads(r.output)
    assert not s["passed"] and s["verdict"] == "drift"
    assert check(s, "detector_u")["value"] == pytest.approx(1.0, abs=0.08)
    assert not check(s, "detector_u")["passed"] and "detector_u" in s["failed"]
    # a 1 mm panel slip moves the image by 1 mm on the panel: 1000/1536 mm at the isocentre
    assert check(s, "reprojection_shift")["value"] == pytest.approx(1000 / 1536, rel=0.15)
    assert "reprojection_shift" in s["failed"]
    assert check(s, "detector_v")["passed"] and check(s, "eta")["passed"]
    # a looser tolerance passes it
    assert run([files["baseline"], files["slipped"], "--tol-mm", "1.2", "-q"]).exit_code == 0


def test_tilt_drift_fails_on_theta_only():
    base, nom = machine()
    tilted, nom2 = machine(flex=LINAC.set("theta", offset=LINAC.channels["theta"].offset + 0.3,
                                          cos=LINAC.channels["theta"].cos), seed=5)
    c = compare_orbits(base, nom, tilted, nom2)
    assert not c.passed
    th = check(c.summary.to_dict(), "theta")
    assert th["value"] == pytest.approx(0.3, abs=0.03) and not th["passed"]
    assert set(c.summary.failed) <= {"theta", "reprojection_shift"}
    assert check(c.summary.to_dict(), "eta")["passed"] and check(c.summary.to_dict(), "source_u")["passed"]
    # typed: the summary's checks are Check objects; the failed list is the deciding ones that failed
    s = c.summary
    assert isinstance(s, CompareSummary) and all(isinstance(x, Check) and x.source == "compare" for x in s.checks)
    assert s.failed == [x.name for x in s.checks if x.decides_verdict and isinstance(x.details, DriftDetails)
                        and x.details.verdict == "drift"]
    assert "theta" in s.failed and s.verdict == "drift"
    assert {x.name: x.decides_verdict for x in s.checks}["source_w"] is False  # along the beam: reported only
    d = s.to_dict()
    assert list(d)[:3] == ["passed", "verdict", "failed"] and list(d)[-1] == "checks" and "baseline" not in d
    c0 = d["checks"][0]
    assert list(c0) == ["name", "value", "tolerance", "units", "passed", "gating", "at_gantry_deg", "statistic",
                        "error", "verdict", "lower", "upper", "decided_at_gantry_deg"]
    assert c0["gating"] is True and c0["statistic"] == "max over views of the RMS over FOV points, at the isocentre"
    assert c0["verdict"] in ("pass", "drift", "inconclusive") and c0["lower"] <= c0["value"] <= c0["upper"]
    # the typed details are written in place, only the keys each kind of check has, in their order
    by = {x["name"]: x for x in d["checks"]}
    drift_keys = ["at_gantry_deg", "raw_max", "mean", "error", "verdict", "lower", "upper", "decided_at_gantry_deg",
                  "decided_by", "orbit_mean", "orbit_mean_error", "error_propagated", "error_empirical"]
    assert list(by["theta"])[6:] == drift_keys and list(by["source_w"])[6:] == drift_keys + ["judged_for_drift"]
    assert list(by["filled_views_tonight"])[6:] == ["at_gantry_deg", "views", "statistic"]
    assert list(by["largest_gap_baseline"])[6:] == ["at_gantry_deg", "statistic"]
    typed = {x.name: x.details for x in s.checks}
    assert isinstance(typed["theta"], DriftDetails) and typed["theta"].judged_for_drift is None
    assert typed["source_w"].judged_for_drift is True and isinstance(typed["largest_gap_tonight"], CoverageDetails)
    assert isinstance(s.alignment, CompareAlignment)
    assert list(d["alignment"]) == ["applied", "rotation_deg", "translation_mm", "residual_rms_px", "parts"]
    assert json.dumps(d)  # JSON-serialisable
    assert isinstance(s, Result) and not hasattr(s, "__getitem__")  # a result read by attribute, not a mapping


def test_phantom_placement_is_not_drift():
    base, nom = machine()
    q = rotation_from_vector(np.radians([0.5, -0.3, 0.8]))
    moved = transform_orbit(base, q, [3.0, -2.0, 1.5])  # the same orbit seen from a phantom placed elsewhere
    c = compare_orbits(base, nom, moved, nom)
    assert c.passed and c.summary.reprojection_shift_mm["max"] < 1e-3
    assert np.linalg.norm(c.summary.alignment.translation_mm) == pytest.approx(np.linalg.norm([3, -2, 1.5]),
                                                                                      rel=1e-3)
    c2 = compare_orbits(base, nom, moved, nom, align=False)
    assert not c2.passed and "reprojection_shift" in c2.summary.failed


def test_short_baseline_arc_leaves_views_uncovered():
    base, nom = machine(60, arc_deg=200.0)
    ton, nom2 = machine(90, seed=2)
    c = compare_orbits(base, nom, ton, nom2)
    n_in = int(np.sum(np.degrees(nom2.param("gantry")) <= 200.0 + 1e-9))
    assert c.summary.views_compared == n_in and c.summary.views_not_covered == 90 - n_in
    assert c.passed
    far, nom3 = machine(10, arc_deg=40.0, start_deg=250.0)
    with pytest.raises(CompareError, match="within the baseline's gantry arc"):
        compare_orbits(base, nom, far, nom3)


def test_flagged_views_are_left_out(tmp_path, files):
    t, nom = machine(90, seed=2, start_deg=1.0)
    flags = np.zeros(90, int)
    flags[:10] = 2  # filled from neighbours
    write_test_flexmap(tmp_path / "t.h5", t, nom, flags=flags)
    c = compare_flexmaps(files["baseline"], tmp_path / "t.h5")
    assert c.summary.views_compared == 80 and c.summary.views_flagged_tonight == 10
    assert 0 not in c.views


def test_interpolation_and_smoothing():
    g = np.radians(np.arange(0, 360, 10.0))
    vals = np.stack([np.sin(g), np.cos(2 * g)], 1)
    gd = np.radians([5.0, 355.0, 123.0])
    out, cov = interpolate_over_gantry(g, vals, gd)
    assert cov.all()
    np.testing.assert_allclose(out[:, 0], np.sin(gd), atol=0.01)  # periodic: 355 deg lies between 350 and 0
    np.testing.assert_allclose(out[:, 1], np.cos(2 * gd), atol=0.03)
    gs = np.radians(np.arange(100, 161, 10.0))  # a short arc
    out, cov = interpolate_over_gantry(gs, gs[:, None], np.radians([90.0, 100.0, 135.0, 160.0, 170.0]))
    assert list(cov) == [False, True, True, True, False]
    np.testing.assert_allclose(out[cov, 0], np.radians([100.0, 135.0, 160.0]))
    noise = np.random.default_rng(0).normal(0, 1, (360, 1))
    gg = np.radians(np.arange(360.0))
    assert moving_average(gg, noise, 15.0, True).std() < 0.4 * noise.std()
    np.testing.assert_allclose(moving_average(gg, noise, 0.0, True), noise)


def test_table_and_errors(tmp_path, files):
    table = tmp_path / "drift.csv"
    r = run([files["baseline"], files["slipped"], "--table", table, "-q"])
    assert r.exit_code == 1 and r.output == ""
    with open(table) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 90
    assert np.mean([float(r["detector_u_mm"]) for r in rows]) == pytest.approx(1.0, abs=0.08)
    assert "reprojection_shift_mm" in rows[0] and "theta_smoothed_deg" in rows[0]
    r = run([files["baseline"], files["same"], "--table", table])
    assert r.exit_code == 2 and "exists; use --force" in r.output
    r = run([files["baseline"], tmp_path / "missing.h5"])
    assert r.exit_code == 2 and "no such file" in r.output and len(r.output.strip().splitlines()) == 1
    junk = tmp_path / "junk.h5"
    junk.write_text("x")
    r = run([junk, files["same"]])
    assert r.exit_code == 2 and "not an HDF5 file" in r.output
    r = run([files["baseline"], files["same"], "--tol-mm", "0"])
    assert r.exit_code == 2
