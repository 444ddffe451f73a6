"""The paper's experiment on a small fast scenario (60 views of 256 x 256 at 0.8 mm): the ordering
true <= full calibration < single-BB < nominal in wire FWHM, full within 3 % of true, via the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal.cli import main
from cbctcal.errors import CbctcalError
from cbctcal.experiment import CASES, Scenario, ExperimentError, triangulate
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel, perturb_orbit

SMALL = ["--views", "60", "--cols", "256", "--rows", "256"]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    wd = tmp_path_factory.mktemp("experiment")
    out = wd / "experiment.json"
    r = CliRunner().invoke(main, ["experiment", *SMALL, "--workdir", str(wd), "-o", str(out), "--json"])
    return r, wd, out


@pytest.mark.slow
def test_small_experiment_ordering_and_full_within_3_percent_of_true(small):
    r, wd, out = small
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d == json.loads(out.read_text())
    rows = {x["case"]: x for x in d["rows"]}
    assert list(rows) == list(CASES)
    f = {c: rows[c]["fwhm_mm"] for c in CASES}
    k = {c: rows[c]["contrast"] for c in CASES}
    for full in ("refine", "smooth"):
        assert f["true"] <= f[full] * 1.01  # equal up to the calibration's tiny error
        assert f[full] < f["single-bb"] < f["nominal"]
        assert abs(f[full] / f["true"] - 1) <= 0.03 and abs(k[full] / k["true"] - 1) <= 0.03
        assert k[full] > k["single-bb"] > k["nominal"]
        imp = d["improvement_over_single_bb"][full]
        assert imp["fwhm_improvement_pct"] > 0 and imp["contrast_increase_pct"] > 0
    assert all(d["checks"].values()) and d["passed"] is True
    assert d["paper"] == {"fwhm_improvement_pct": 27.5, "contrast_increase_pct": 52.8}
    # BB positions: the full calibration is as good as the truth, the nominal geometry much worse
    assert rows["refine"]["bb_max_mm"] < 0.05 and rows["nominal"]["bb_rms_mm"] > 3 * rows["refine"]["bb_rms_mm"]


@pytest.mark.slow
def test_kept_files_are_usable_by_qa(small):
    r, wd, out = small
    for name in ("scan.h5", "bbs.h5", "flexmap_refine.h5", "flexmap_smooth.h5", "flexmap_single-bb.h5"):
        assert (wd / name).is_file()
    rows = {x["case"]: x for x in json.loads(out.read_text())["rows"]}
    q = CliRunner().invoke(main, ["qa", str(wd / "wire_true.h5"), "--json", "--search-radius", "4"])
    assert q.exit_code == 0, q.output
    m = {x["name"]: x["value"] for x in json.loads(q.output)["measurements"]}
    assert abs(m["wire_fwhm_mm"] - rows["true"]["fwhm_mm"]) < 1e-9
    # the kept files are not overwritten without --force
    r2 = CliRunner().invoke(main, ["experiment", *SMALL, "--workdir", str(wd)])
    assert r2.exit_code == 2 and "already holds" in r2.output


def test_triangulated_bbs_land_on_the_phantom_with_the_true_geometry():
    from cbctcal.phantom import load_phantom

    ph = load_phantom("cho24")
    nom = circular_orbit(30, Detector(256, 256, 0.8, 0.8))
    true = perturb_orbit(nom, FlexModel.preset("carm"), 2)
    uv = true.project(ph.world_bbs())
    uv[3, 4] = np.nan
    p, spread = triangulate(true, uv)
    np.testing.assert_allclose(p, ph.world_bbs(), atol=1e-6)
    assert spread.max() < 1e-6
    p, spread = triangulate(nom, uv)  # the wrong geometry: displaced and smeared
    assert spread.min() > 0.5


def test_bad_settings_are_one_line_errors(tmp_path):
    with pytest.raises(CbctcalError, match="neither a preset"):
        FlexModel.from_spec("wobbly")
    with pytest.raises(ExperimentError, match="at least 8 views"):
        Scenario(views=4)
    r = CliRunner().invoke(main, ["experiment", "--flexmap", "wobbly"])
    assert r.exit_code == 2 and r.output.strip().startswith("cbctcal: error:") and len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(main, ["experiment", "--workdir", str(tmp_path / "nowhere"), *SMALL])
    assert r.exit_code == 2 and "does not exist" in r.output


def test_requirements_are_checks():
    """The experiment's requirements are Check objects; the JSON's checks are their verdicts by name."""
    from types import SimpleNamespace

    from cbctcal.checks import Check
    from cbctcal.experiment import ExperimentResult

    fwhm = {"nominal": 1.2, "single-bb": 1.0, "refine": 0.81, "smooth": 0.8, "true": 0.8}
    contrast = {"nominal": 1.0, "single-bb": 1.5, "refine": 2.0, "smooth": 2.08, "true": 2.0}  # smooth: 4 % over
    reports = {c: SimpleNamespace(value=lambda name, c=c: fwhm[c] if name == "wire_fwhm_mm" else contrast[c])
               for c in CASES}
    res = ExperimentResult(Scenario(), reports, {})
    checks = res.check_list()
    assert all(isinstance(c, Check) and c.source == "experiment" for c in checks)
    passed = {c.name: c.passed for c in checks}
    assert len(passed) == len(checks) == 6
    bad = [c for c in checks if not c.passed]
    assert [c.name for c in bad] == ["smooth_contrast_within_3pct_of_true"] and not res.passed
    assert bad[0].value == pytest.approx(4.0) and bad[0].tolerance == 3.0 and bad[0].units == "%"
    assert passed["refine_fwhm_within_3pct_of_true"] and passed["fwhm_order_true<=smooth<single-bb<nominal"]
