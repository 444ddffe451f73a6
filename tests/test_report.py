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
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.figures import png_bytes
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.io import VolumeFile, write_volume
from cbctcal.phantom import load_phantom

from .interop_util import write_test_flexmap
from .test_qa import line_volume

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
    # the qa file is real `cbctcal qa` output: the BBs of vol.h5 and a wire region (FWHM 0.75 mm, in air);
    # the FWHM and BB tolerances pass, the contrast's fails, the BB RMS is reported unchecked
    wd, wg = line_volume(0.75, 0.15, background=0.0, noise=5e-4, n_y=5)
    write_volume(d / "wire.h5", VolumeFile(wd, np.array(wg.spacing), np.array(wg.origin), nominal, "test", {}, ph),
                 command="test")
    r = CliRunner().invoke(main, ["qa", str(d / "wire.h5"), str(d / "vol.h5"), "--fwhm-max", "1.0",
                                  "--contrast-min", "1000", "--bb-error-max", "3.0", "-o", str(d / "qa.json"), "-q"])
    assert r.exit_code == 1, r.output  # failed: the contrast
    return d


@pytest.mark.slow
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
    # the pass/fail table: qa's verdicts, read from its own JSON: the failed measurement fails the report
    qa = json.loads((inputs / "qa.json").read_text())
    assert qa["schema"] == "cbctcal-qa" and qa["failed"] == ["wire_contrast"]
    assert not s["passed"] and [f for f in s["failed"] if f.startswith("qa:")] == ["qa:wire_contrast"]
    assert re.search(r"qa</td><td>wire_contrast</td><td>[0-9.]+ 1</td><td>&gt;= 1000</td><td class='fail'>FAIL", text)
    assert re.search(r"qa</td><td>wire_fwhm_mm</td><td>0\.7[0-9]* mm</td><td>&lt;= 1 mm</td><td class='pass'>PASS", text)
    assert re.search(r"qa</td><td>bb_error_max_mm</td><td>[0-9.]+ mm</td><td>&lt;= 3 mm</td><td class='pass'>PASS", text)
    assert re.search(r"qa</td><td>bb_error_rms_mm</td><td>[0-9.]+ mm</td><td></td><td class='info'>not checked", text)
    assert "reprojection_shift" in text and "not checked" in text
    # provenance: every input with its SHA-256
    for f in ("tonight.h5", "baseline.h5", "vol.h5", "qa.json"):
        digest = hashlib.sha256((inputs / f).read_bytes()).hexdigest()
        assert digest in text, f
    assert "cbctcal-flexmap" in text and "cbctcal-volume" in text


@pytest.mark.slow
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
    real = json.loads((inputs / "qa.json").read_text())
    other, newer = tmp_path / "other.json", tmp_path / "newer.json"
    other.write_text(json.dumps({**real, "schema": "cbctcal-flexmap"}))
    newer.write_text(json.dumps({**real, "schema_version": 2}))
    for args, msg in (([str(tmp_path / "none.h5")], "no such file"),
                      ([str(inputs / "tonight.h5"), "--qa", str(bad)], "not a cbctcal qa JSON file"),
                      ([str(inputs / "tonight.h5"), "--qa", str(other)], "its schema is 'cbctcal-flexmap', not 'cbctcal-qa'"),
                      ([str(inputs / "tonight.h5"), "--qa", str(newer)], "schema_version 2; this cbctcal reads up to 1"),
                      ([str(inputs / "tonight.h5"), "--volume", str(inputs / "tonight.h5")], "cbctcal-flexmap file")):
        r = CliRunner().invoke(main, ["report", *args, "-o", str(tmp_path / "x.html")])
        assert r.exit_code == 2 and msg in r.output, (args, r.output)
        assert len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "x.html").exists()


# --------------------------------------------------------------------------------------------
# report --bbs: what detection found
# --------------------------------------------------------------------------------------------

DET_GEOM = ["--views", "12", "--cols", "160", "--rows", "128", "--pitch", "1.6", "--lateral-offset", "52"]
BLANK = 5  # the view blanked (bare beam) in the scan: detect flags it


@pytest.fixture(scope="module")
def det_inputs(tmp_path_factory):
    """A real small scan (half-fan panel: BBs found, merged, rejected and off the panel), one view
    blanked, detected and calibrated."""
    import h5py

    d = tmp_path_factory.mktemp("det")
    run = CliRunner()
    r = run.invoke(main, ["simulate", *DET_GEOM, "--seed", "1", "-o", str(d / "scan.h5"), "-q"])
    assert r.exit_code == 0, r.output
    with h5py.File(d / "scan.h5", "r+") as f:
        ds = f["projections"]
        ds[BLANK] = np.full(ds.shape[1:], ds.attrs["i0"], np.float32)
    r = run.invoke(main, ["detect", str(d / "scan.h5"), "-o", str(d / "bbs.h5"), "-q"])
    assert r.exit_code == 0, r.output
    r = run.invoke(main, ["calibrate", str(d / "bbs.h5"), "-o", str(d / "fm.h5"), "-q"])
    assert r.exit_code == 1 and "1 of 12 views filled" in r.output  # the blank view: written, marked incomplete
    return d


def _drawn_views(html_text):
    """{view: (role, caption)} of the detection figures in a report."""
    out = {}
    for m in re.finditer(r"<h3>Detection: view (\d+) \(gantry [0-9.]+ deg\): ([a-z ]+?)(?: - [^<]*)?</h3>.*?"
                         r"<figcaption>(.*?)</figcaption>", html_text, re.S):
        out[int(m.group(1))] = (m.group(2), m.group(3))
    return out


@pytest.mark.slow
def test_report_bbs_draws_best_worst_and_flagged_views(det_inputs, tmp_path):
    from cbctcal.io import read_bbs
    from cbctcal.measured import BB_FOUND

    out = tmp_path / "r.html"
    r = CliRunner().invoke(main, ["report", str(det_inputs / "fm.h5"), "--bbs", str(det_inputs / "bbs.h5"),
                                  "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.output)
    det = read_bbs(det_inputs / "bbs.h5").detections
    assert not det.view_ok[BLANK] and det.view_ok.sum() == 11  # the blank view, and only it, is flagged
    reason = det.notes["views_not_ok"][str(BLANK)]
    text = out.read_text()
    drawn = _drawn_views(text)
    roles = {role: v for v, (role, _) in drawn.items()}
    assert set(roles) == {"best", "worst usable", "flagged"} and len(drawn) == 3
    found = (det.status == BB_FOUND).sum(1)
    usable = np.flatnonzero(det.view_ok)
    assert found[roles["best"]] == found[usable].max() and det.view_ok[roles["best"]]
    assert found[roles["worst usable"]] == found[usable].min() and det.view_ok[roles["worst usable"]]
    assert found[usable].max() > found[usable].min()  # the choice is not a tie
    assert roles["flagged"] == BLANK and f": {reason}." in drawn[BLANK][1]
    assert "most BBs found" in drawn[roles["best"]][1] and "fewest BBs found" in drawn[roles["worst usable"]][1]
    # the PNGs: one per drawn view, named by it, in the order best, worst, flagged
    pngs = [p for p in s["figures"] if "detect_view" in p]
    assert [int(re.search(r"detect_view(\d+)\.png", p).group(1)) for p in pngs] == \
        [roles["best"], roles["worst usable"], BLANK]
    import matplotlib.image as mpimg

    for p in pngs:
        img = mpimg.imread(p)
        assert img.ndim == 3 and img.shape[0] > 250 and img.std() > 0.05
    # the summary table
    assert "<td>views usable</td><td>11 of 12</td>" in text
    assert re.search(rf"<td>not usable: {re.escape(reason)}</td><td>1 view \({BLANK}\)</td>", text)
    n_off = int((det.status == 3).sum())
    assert n_off > 0 and f"<td>BBs off the panel</td><td>{n_off} (" in text
    assert "detect</td><td>usable views</td><td>11 views" in text and "cbctcal-bbs" in text
    assert "flexmap.png" in " ".join(s["figures"])


@pytest.mark.slow
def test_report_bbs_only_and_where_the_scan_is(det_inputs, tmp_path):
    """No flexmap: a detection-only report; the scan is the one the BB file names, or --scan."""
    import shutil

    import h5py

    import sys

    out = tmp_path / "d.html"
    import matplotlib

    had_pyplot = "matplotlib.pyplot" in sys.modules
    backend = matplotlib.rcParams._get("backend")  # unresolved (matplotlib.get_backend() would import pyplot)
    r = CliRunner().invoke(main, ["report", "--bbs", str(det_inputs / "bbs.h5"), "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output
    assert had_pyplot or "matplotlib.pyplot" not in sys.modules  # Figure objects on Agg canvases, no pyplot
    assert matplotlib.rcParams._get("backend") == backend  # and the global backend is neither set nor resolved
    s = json.loads(r.output)
    assert all("detect_view" in p for p in s["figures"]) and len(s["figures"]) == 3
    assert "cbctcal report: bbs.h5" in out.read_text()
    lost = tmp_path / "lost.h5"
    shutil.copy(det_inputs / "bbs.h5", lost)
    with h5py.File(lost, "r+") as f:
        f.attrs["scan_file"] = str(tmp_path / "gone" / "scan.h5")
    r = CliRunner().invoke(main, ["report", "--bbs", str(lost), "-o", str(tmp_path / "x.html")])
    assert r.exit_code == 2 and "give the scan with --scan" in r.output and len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(main, ["report", "--bbs", str(lost), "--scan", str(det_inputs / "scan.h5"),
                                  "-o", str(tmp_path / "x.html"), "-q"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["report", "-o", str(tmp_path / "y.html")])
    assert r.exit_code == 2 and "give a flexmap, a BB file (--bbs) or both" in r.output


def test_report_bbs_refuses_another_scan(det_inputs, inputs, tmp_path):
    """A flexmap or a scan not from the BB file's scan: one error line, nothing written."""
    from cbctcal.io import read_bbs

    nom = read_bbs(det_inputs / "bbs.h5").nominal
    turned = circular_orbit(12, nom.detector, start_deg=90.0, lateral_offset=45.0)
    write_test_flexmap(tmp_path / "turned.h5", turned, turned)
    r = CliRunner().invoke(main, ["simulate", "--views", "6", "--cols", "96", "--rows", "80", "--pitch", "1.6",
                                  "-o", str(tmp_path / "other.h5"), "-q"])
    assert r.exit_code == 0, r.output
    bbs = str(det_inputs / "bbs.h5")
    for args, msg in (([str(inputs / "tonight.h5"), "--bbs", bbs], "36 views against 12"),
                      ([str(tmp_path / "turned.h5"), "--bbs", bbs], "view 0 gantry 90 deg against 0 deg"),
                      (["--bbs", bbs, "--scan", str(tmp_path / "other.h5")], "6 views against 12")):
        r = CliRunner().invoke(main, ["report", *args, "-o", str(tmp_path / "x.html")])
        assert r.exit_code == 2 and "not from one scan" in r.output and msg in r.output, (args, r.output)
        assert len(r.output.strip().splitlines()) == 1
        assert not (tmp_path / "x.html").exists() and not (tmp_path / "x_figures").exists()


def test_choose_views():
    from cbctcal.report import choose_views

    found = np.array([20, 22, 22, 15, 15, 0, 18, 3, 0, 0])
    rms = np.array([0.02, 0.05, 0.03, 0.04, 0.09, np.nan, 0.01, np.nan, np.nan, np.nan])
    ok = found >= 12
    chosen, left = choose_views(found, rms, ok)
    assert [(v, role) for v, role, _ in chosen] == [(2, "best"), (4, "worst usable"), (5, "flagged"), (7, "flagged"),
                                                    (8, "flagged"), (9, "flagged")] and left == []
    assert "of the 2 with 22, the smallest residual (0.03 px RMS)" in chosen[0][2]
    assert "of the 2 with 15, the largest residual (0.09 px RMS)" in chosen[1][2]
    chosen, left = choose_views(found, rms, ok, limit=4)  # room for 2 of the 4 flagged: the first and the last
    assert [v for v, _, _ in chosen] == [2, 4, 5, 9] and left == [7, 8]
    chosen, left = choose_views(np.zeros(3, int), np.full(3, np.nan), np.zeros(3, bool))
    assert [role for _, role, _ in chosen] == ["flagged"] * 3


def test_detection_view_drawing_marks_every_status_where_the_bbs_are(det_inputs):
    """The drawing function's artists sit at the measured (found) or truly projected (others) BB
    positions, the PNG has each status's colour there and not elsewhere, and a matrix in the BB file
    (``view_matrix``) is used where it is finite."""
    from matplotlib.colors import to_rgb

    from cbctcal import report as rep
    from cbctcal.io import read_bbs, read_scan_info
    from cbctcal.measured import BB_FOUND, BB_MERGED, BB_MISSING, BB_OUTSIDE, BB_REJECTED

    bf = read_bbs(det_inputs / "bbs.h5")
    det, nom, truth = bf.detections, bf.nominal, bf.truth
    scan = read_scan_info(det_inputs / "scan.h5")
    points = bf.phantom.world_bbs()
    both = det.view_ok & (det.status == BB_OUTSIDE).any(1) & (det.status == BB_MERGED).any(1)
    i = int(np.flatnonzero(both)[0])
    status, uv = det.status[i].copy(), det.uv[i].copy()
    found = np.flatnonzero(status == BB_FOUND)
    gone = int(found[0])  # pretend one found BB was missed
    status[gone], uv[gone] = BB_MISSING, np.nan
    if not (status == BB_REJECTED).any():  # and one rejected, when detect rejected none here
        status[found[1]], uv[found[1]] = BB_REJECTED, np.nan
    det.status[i], det.uv[i] = status, uv
    assert det.view_matrix is not None and np.all(np.isfinite(det.view_matrix[i]))  # detect stores its fit
    det.view_matrix = None  # this test pins the DLT fallback; the next one the stored matrices
    proj = rep.fit_view_projections(det, points, nom.detector, nom)[i]
    assert proj.source == "dlt" and proj.rms_px < 0.1
    fig, ax, art = rep.draw_detection_view(rep._read_projection(scan, i), uv, status, det.labels, nom.detector,
                                           points, proj, phantom=bf.phantom, title="test")
    true_uv = truth.bb_uv[i]
    for code in (BB_FOUND, BB_MERGED, BB_REJECTED, BB_MISSING, BB_OUTSIDE):
        (line,) = art[code]
        xy = np.c_[line.get_xdata(), line.get_ydata()]
        sel = status == code
        want = uv[sel] if code == BB_FOUND else true_uv[sel]
        if code == BB_OUTSIDE:  # drawn at the margin's edge when off the image
            n_u, n_v = nom.detector.n_u, nom.detector.n_v
            want = np.c_[np.clip(want[:, 0], -0.5 - 0.048 * n_u, n_u - 0.5 + 0.048 * n_u),
                         np.clip(want[:, 1], -0.5 - 0.048 * n_v, n_v - 0.5 + 0.048 * n_v)]
        np.testing.assert_allclose(xy, want, atol=0.15, err_msg=rep.STATUS_STYLE[code][0])
        assert to_rgb(line.get_markeredgecolor()) == to_rgb(rep.STATUS_STYLE[code][1])
    assert len(art["fit"]) == 3  # two ring ellipses and the projected BBs
    # sample the PNG: each status's colour near its BBs, not far from every BB
    import io

    import matplotlib.image as mpimg

    img = mpimg.imread(io.BytesIO(png_bytes(fig)))[..., :3]
    h = img.shape[0]

    def has_colour(u, v, colour, r=9):
        x, y = ax.transData.transform((u, v))
        row, col = int(round(h - y)), int(round(x))
        patch = img[max(0, row - r):row + r + 1, max(0, col - r):col + r + 1].reshape(-1, 3)
        return bool(np.any(np.all(np.abs(patch - np.array(to_rgb(colour))) < 0.12, axis=1)))

    for code in (BB_FOUND, BB_MERGED, BB_MISSING):
        colour = rep.STATUS_STYLE[code][1]
        j = int(np.flatnonzero(status == code)[0])
        where = uv[j] if code == BB_FOUND else true_uv[j]
        assert has_colour(*where, colour), rep.STATUS_STYLE[code][0]
    (u0, u1), (v1, v0) = ax.get_xlim(), ax.get_ylim()  # the drawing zooms on the phantom
    assert u0 < true_uv[:, 0].min() and u1 > true_uv[:, 0].max() and v0 < true_uv[:, 1].min() < v1
    grid = np.stack(np.meshgrid(np.arange(u0 + 10, u1 - 10, 4.0), np.arange(v0 + 10, v1 - 10, 4.0)), -1).reshape(-1, 2)
    clear = np.min(np.linalg.norm(grid[:, None] - true_uv[None], axis=2), axis=1)
    far = grid[np.argmax(clear)]  # between the rings, farthest from every BB
    assert clear.max() > 20
    assert not any(has_colour(*far, c) for _, c, _ in rep.STATUS_STYLE.values())
    # a matrix in the BB file is preferred; a NaN one (a failed view) falls back to the DLT
    det.view_matrix = truth.orbit.matrices()
    det.view_matrix[i + 1] = np.nan
    projs = rep.fit_view_projections(det, points, nom.detector, nom)
    assert projs[i].source == "detect" and projs[i + 1].source == "dlt" and projs[BLANK].source == "detect"
    np.testing.assert_allclose(rep.project_matrix(projs[i].matrix, points), true_uv, atol=1e-6)
