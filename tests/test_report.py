"""cbctcal report: one self-contained HTML page with its plots embedded, the PNG files, the pass/fail
table and the provenance of every input."""

from __future__ import annotations

import base64
import hashlib
import json
import re

import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal.cli import main
from cbctcal.geometry import Detector, FlexModel, circular_orbit, perturb_orbit
from cbctcal.io import VolumeFile, write_volume
from cbctcal.phantom import load_phantom

from .interop_util import write_test_flexmap

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("rep")
    det = Detector(128, 128, 1.6, 1.6)
    nominal = circular_orbit(36, det)
    flags = np.zeros(36, int)
    flags[[3, 4]] = 2  # filled from neighbours
    write_test_flexmap(d / "tonight.h5", perturb_orbit(nominal, FlexModel.preset("linac"), 2), nominal, flags=flags)
    write_test_flexmap(d / "baseline.h5", perturb_orbit(nominal, FlexModel.preset("linac"), 1), nominal)
    ph = load_phantom("cho24")
    sp = np.array([2.0, 2.0, 2.0])
    n = 64
    org = -sp * (n - 1) / 2
    data = np.zeros((n, n, n), np.float32)
    for c in ph.world_bbs():  # a BB-like blob at every BB
        i, j, k = np.rint((c - org) / sp).astype(int)
        if 0 <= i < n and 0 <= j < n and 0 <= k < n:
            data[k, j, i] = 0.4
    write_volume(d / "vol.h5", VolumeFile(data, sp, org, nominal, "test", {}, ph), command="test")
    qa = {"cbctcal_version": "0.1.0", "date": "2026-01-01T00:00:00+00:00", "input": "vol.h5", "passed": False,
          "measurements": [
              {"name": "wire_fwhm", "value": 0.81, "units": "mm", "description": "", "tolerance": {"max": 1.0},
               "passed": True},
              {"name": "wire_contrast", "value": 0.2, "units": "1", "description": "", "tolerance": {"min": 0.5},
               "passed": False},
              {"name": "bb_rms_error", "value": 0.05, "units": "mm", "description": "", "tolerance": None,
               "passed": None}],
          "wire": {"mtf": {"freq_lp_mm": [0.0, 0.2, 0.4, 0.6], "mtf": [1.0, 0.8, 0.4, None]}}}
    (d / "qa.json").write_text(json.dumps(qa))
    return d


def test_report_html_with_embedded_plots_and_pngs(inputs, tmp_path):
    out = tmp_path / "report.html"
    r = CliRunner().invoke(main, ["report", str(inputs / "tonight.h5"), "--baseline", str(inputs / "baseline.h5"),
                                  "--volume", str(inputs / "vol.h5"), "--qa", str(inputs / "qa.json"), "-o", str(out),
                                  "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.output)
    names = sorted(p.split("/")[-1] for p in s["figures"])
    assert names == ["drift.png", "flexmap.png", "mtf.png", "residuals.png", "slices.png"]
    text = out.read_text()
    embedded = re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", text)
    assert len(embedded) == 5
    for b64, p in zip(embedded, s["figures"]):
        png = base64.b64decode(b64)
        assert png.startswith(PNG_MAGIC) and len(png) > 5000
    import matplotlib.image as mpimg

    for p in s["figures"]:
        img = mpimg.imread(p)
        assert img.ndim == 3 and img.shape[0] > 200 and img.std() > 0.01  # a picture, not a blank
    # nothing fetched from elsewhere: self-contained
    assert "http://" not in text and "https://" not in text and "<script" not in text
    # the pass/fail table: the failed qa measurement fails the report
    assert not s["passed"] and "qa:wire_contrast" in s["failed"]
    assert re.search(r"wire_contrast</td><td>0\.2 1</td><td>min: 0\.5</td><td class='fail'>FAIL", text)
    assert "reprojection_shift" in text and "not checked" in text
    # provenance: every input with its SHA-256
    for f in ("tonight.h5", "baseline.h5", "vol.h5", "qa.json"):
        digest = hashlib.sha256((inputs / f).read_bytes()).hexdigest()
        assert digest in text, f
    assert "cbctcal-flexmap" in text and "cbctcal-volume" in text


def test_report_flexmap_only_and_no_clobbering(inputs, tmp_path):
    out = tmp_path / "r.html"
    r = CliRunner().invoke(main, ["report", str(inputs / "tonight.h5"), "-o", str(out), "-q",
                                  "--png-dir", str(tmp_path / "png")])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "png").iterdir()) == ["flexmap.png", "residuals.png"]
    assert "PASS" in out.read_text()
    r = CliRunner().invoke(main, ["report", str(inputs / "tonight.h5"), "-o", str(out)])
    assert r.exit_code == 2 and "exists; use --force" in r.output


def test_report_bad_inputs(inputs, tmp_path):
    bad = tmp_path / "qa.json"
    bad.write_text("{not json")
    for args, msg in (([str(tmp_path / "none.h5")], "no such file"),
                      ([str(inputs / "tonight.h5"), "--qa", str(bad)], "not a cbctcal qa JSON file"),
                      ([str(inputs / "tonight.h5"), "--volume", str(inputs / "tonight.h5")], "cbctcal-flexmap file")):
        r = CliRunner().invoke(main, ["report", *args, "-o", str(tmp_path / "x.html")])
        assert r.exit_code == 2 and msg in r.output, (args, r.output)
        assert len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "x.html").exists()
