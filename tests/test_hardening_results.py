"""Issue 17, part C: never a confident answer on garbage. One test per item (3, 4, 5, 6, 7, 9, 15),
each reproducing what went wrong first, then asserting the new behaviour against known truth.
Tiny scans only: BB centres projected from a known orbit (no images) or a 36-view 64 px scan."""

from __future__ import annotations

import csv
import json
import math
import re

import numpy as np
import pytest
import tifffile
from click.testing import CliRunner

from cbctcal.calib.common import FLAG_FILLED
from cbctcal.cli import main
from cbctcal.compare import compare_flexmaps
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.io import check_same_scan, read_flexmap, read_scan_info, write_bbs
from cbctcal.measured import BBDetections
from cbctcal.phantom import load_phantom
from cbctcal.qa import (FWHM_PER_SIGMA, Tolerances, evaluate, fit_gaussian_2d, measure_bbs, measure_wire,
                        world_wire)
from cbctcal.grid import Volume

from .interop_util import write_test_flexmap
from .test_qa import bb_volume, line_volume

PH = load_phantom("cho24")
N = 36
DET = Detector(64, 64, 4.0, 4.0)  # 256 mm panel, as the 320 px / 0.8 mm sample's


def run(args):
    return CliRunner().invoke(main, [str(a) for a in args])


def one_line(r, kind="error"):
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"cbctcal: {kind}:"), r.stderr
    return lines[0]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A simulated 36-view scan on a 64 px panel (line integrals, no noise) and its true orbit."""
    d = tmp_path_factory.mktemp("hard")
    r = run(["simulate", "--views", N, "--cols", 64, "--rows", 64, "--pitch", 4, "--flexmap", "carm", "--no-noise",
             "--kind", "line-integral", "--supersample", 2, "--seed", 3, "-o", d / "scan.h5", "-q"])
    assert r.exit_code == 0, r.output
    return d, read_scan_info(d / "scan.h5")


def bbs_file(path, info, drop=(), noise=0.02, seed=0):
    """A BB file for ``info``'s scan: every BB's true centre plus Gaussian noise (sigma ``noise`` px);
    the views in ``drop`` were not detected (view_ok false, as detect marks them)."""
    uv = info.truth.orbit.project(PH.world_bbs())
    uv = uv + np.random.default_rng(seed).normal(0, noise, uv.shape)
    ok = np.ones(len(uv), bool)
    ok[list(drop)] = False
    det = BBDetections(uv, np.full(uv.shape[:2], noise), np.zeros(uv.shape[:2], int), PH.bb_labels.copy(), ok,
                       "marker")
    write_bbs(path, det, info, command="test")


# -- 3: filled views ------------------------------------------------------------------------------

@pytest.mark.slow
def test_3_filled_views_make_an_incomplete_calibration(tiny, tmp_path):
    d, info = tiny
    bbs_file(tmp_path / "holes.h5", info, drop=range(10, 15))  # 5 of 36 views, 50 deg of arc
    bbs_file(tmp_path / "full.h5", info)
    # the item: the lost views are filled from their neighbours and look like any other view
    r = run(["calibrate", tmp_path / "holes.h5", "-o", tmp_path / "fm.h5", "--json"])
    fm = read_flexmap(tmp_path / "fm.h5")  # written: it is the answer, marked incomplete
    filled = np.flatnonzero(fm.flags & FLAG_FILLED)
    assert list(filled) == [10, 11, 12, 13, 14]
    pts = PH.world_bbs()
    err = np.abs(fm.orbit.project(pts) - info.truth.orbit.project(pts)).max((1, 2))  # px, BBs reprojected
    assert err[filled].mean() > 4 * err[np.setdiff1d(np.arange(N), filled)].mean()  # the fill is a guess
    # now: exit 1, one line, the summary names the views and the gap
    assert r.exit_code == 1
    line = one_line(r, "warning")
    assert "calibration incomplete" in line and "5 of 36 views" in line and "50.0 deg" in line
    head = json.loads(r.stdout)
    assert head["complete"] is False and head["filled_views"] == "10-14"
    assert head["largest_gap_deg"] == pytest.approx(50.0, abs=1e-6)
    assert fm.details.coverage.complete is False
    # settable: the same file passes looser limits; a complete calibration exits 0
    r = run(["calibrate", tmp_path / "holes.h5", "-o", tmp_path / "fm2.h5", "--max-filled-fraction", 0.2,
             "--max-gap", 60, "-q"])
    assert r.exit_code == 0 and r.stderr == ""
    r = run(["calibrate", tmp_path / "full.h5", "-o", tmp_path / "full_fm.h5", "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout)["views_filled"] == 0
    # export refuses the guesses; with --allow-filled the CSV and the matrices' text name them
    r = run(["export", tmp_path / "fm.h5", "--format", "rtk", "-o", tmp_path / "g.xml"])
    assert r.exit_code == 2 and "--allow-filled" in one_line(r) and not (tmp_path / "g.xml").exists()
    r = run(["export", tmp_path / "fm.h5", "--format", "csv", "-o", tmp_path / "g.csv", "--allow-filled"])
    assert r.exit_code == 0 and "5 views filled" in one_line(r, "warning")
    rows = list(csv.DictReader(open(tmp_path / "g.csv")))
    assert [int(x["view"]) for x in rows if x["filled"] == "1"] == [10, 11, 12, 13, 14]
    r = run(["export", tmp_path / "fm.h5", "--format", "matrices", "-o", tmp_path / "m", "--allow-filled", "-q"])
    txt = (tmp_path / "m.txt").read_text()
    assert txt.count("FILLED") == 5 and re.search(r"# view 12 gantry [-0-9.]+ deg FILLED", txt)
    # reconstruct warns
    r = run(["reconstruct", d / "scan.h5", "--geometry", tmp_path / "fm.h5", "--size", 16, 16, 16, "--voxel", 6,
             "-o", tmp_path / "v.h5", "-q"])
    assert r.exit_code == 0 and "views 10-14" in one_line(r, "warning")
    # compare: a filled view is not measured, never a pass
    c = compare_flexmaps(tmp_path / "full_fm.h5", tmp_path / "fm.h5")
    assert not set(c.views) & set(filled) and not c.passed
    assert set(c.summary.failed) == {"filled_views_tonight", "largest_gap_tonight"}
    assert c.summary.verdict == "incomplete"
    assert compare_flexmaps(tmp_path / "full_fm.h5", tmp_path / "full_fm.h5").passed
    # report: the verdict holds coverage and residuals (it said PASS on 'usable views >= 1')
    r = run(["report", tmp_path / "fm.h5", "-o", tmp_path / "r.html", "--json"])
    s = json.loads(r.stdout)
    assert s["passed"] is False and any("filled" in f for f in s["failed"]) and any("arc" in f for f in s["failed"])
    r = run(["report", tmp_path / "full_fm.h5", "-o", tmp_path / "r2.html", "--json"])
    assert json.loads(r.stdout)["passed"] is True
    html = (tmp_path / "r2.html").read_text()
    assert "BB residual RMS of the measured views" in html and "widest arc without a measured view" in html


# -- 4: flexmaps from two panels ------------------------------------------------------------------

def test_4_compare_flexmaps_of_two_panels_in_mm(tmp_path):
    coarse, fine = Detector(160, 160, 1.6, 1.6), Detector(320, 320, 0.8, 0.8)
    flex = FlexModel.preset("linac")
    slip = flex.set("detector_u", offset=flex.channels["detector_u"].offset + 1.0, sin=flex.channels["detector_u"].sin)
    orbits = {}
    for name, det in (("coarse", coarse), ("fine", fine)):
        nom = circular_orbit(N, det)
        for what, model in (("same", flex), ("slipped", slip)):
            o = perturb_orbit(nom, model, 1)
            orbits[name, what] = o
            write_test_flexmap(tmp_path / f"{name}_{what}.h5", o, nom)
    # the item: the same geometry's pixel coordinates on the two panels differ by hundreds of px
    pts = PH.world_bbs()
    assert np.abs(orbits["coarse", "same"].project(pts) - orbits["fine", "same"].project(pts)).max() > 50
    # now: the same orbit on the two panels passes with no shift at all ...
    c = compare_flexmaps(tmp_path / "coarse_same.h5", tmp_path / "fine_same.h5")
    assert c.passed and c.summary.reprojection_shift_mm["max"] < 1e-6, c.summary.failed
    assert "compared in mm" in c.summary.note
    # ... and a 1 mm panel slip reads the same whichever panel tonight's calibration used
    a = compare_flexmaps(tmp_path / "coarse_same.h5", tmp_path / "fine_slipped.h5").summary.to_dict()
    b = compare_flexmaps(tmp_path / "coarse_same.h5", tmp_path / "coarse_slipped.h5").summary.to_dict()
    assert a["verdict"] == b["verdict"] == "drift"
    for ca, cb in zip(a["checks"], b["checks"]):
        assert ca["name"] == cb["name"] and ca["value"] == pytest.approx(cb["value"], abs=1e-6), ca["name"]


# -- 5: a wrong nominal gantry angle --------------------------------------------------------------

def rtk_file(path, angles, tag="GantryAngle", matrix=None):
    body = "".join(f"<Projection><{tag}>{a}</{tag}>" + (f"<Matrix>{matrix}</Matrix>" if matrix else "")
                   + "</Projection>" for a in angles)
    path.write_text('<?xml version="1.0"?><RTKThreeDCircularGeometry version="3">'
                    "<SourceToIsocenterDistance>1000</SourceToIsocenterDistance>"
                    f"<SourceToDetectorDistance>1536</SourceToDetectorDistance>{body}</RTKThreeDCircularGeometry>")


def test_5_unknown_rtk_tags_and_angles_that_do_not_advance(tmp_path, rtk):
    frames = tmp_path / "p.tif"
    tifffile.imwrite(frames, np.ones((6, 16, 16), np.float32))
    m0 = circular_orbit(1, Detector(16, 16, 1.0, 1.0)).matrices_mm()[0]  # gantry 0's matrix (RTK checks it)
    rtk_file(tmp_path / "typo.xml", [0, 60, 120, 180, 240, 300], tag="GantyAngle", matrix=" ".join(f"{x:.17g}" for x in m0.ravel()))
    # the item: RTK itself ignores the misspelt tag silently and reads every angle as 0
    reader = rtk.ThreeDCircularProjectionGeometryXMLFileReader.New()
    reader.SetFilename(str(tmp_path / "typo.xml"))
    reader.GenerateOutputInformation()
    assert list(reader.GetOutputObject().GetGantryAngles()) == [0.0] * 6
    base = ["import", frames, "--phantom", "cho24", "--pitch", 1.0, "--kind", "line-integral"]
    r = run([*base, "--rtk-geometry", tmp_path / "typo.xml", "-o", tmp_path / "s.h5"])
    line = one_line(r)
    assert r.exit_code == 2 and "<GantyAngle>" in line and "did you mean <GantryAngle>" in line
    r = run([*base, "--sid", 1000, "--sdd", 1536, "--step", 0, "-o", tmp_path / "s.h5"])
    assert r.exit_code == 2 and "--step 0" in one_line(r)
    (tmp_path / "a.txt").write_text("45\n" * 6)
    r = run([*base, "--sid", 1000, "--sdd", 1536, "--angles", tmp_path / "a.txt", "-o", tmp_path / "s.h5"])
    assert r.exit_code == 2 and "must advance" in one_line(r)
    rtk_file(tmp_path / "same.xml", [30] * 6)
    r = run([*base, "--rtk-geometry", tmp_path / "same.xml", "-o", tmp_path / "s.h5"])
    assert r.exit_code == 2 and "must advance" in one_line(r)
    assert not (tmp_path / "s.h5").exists()
    rtk_file(tmp_path / "ok.xml", [0, 60, 120, 180, 240, 300])
    assert run([*base, "--rtk-geometry", tmp_path / "ok.xml", "-o", tmp_path / "s.h5", "-q"]).exit_code == 0


# -- 6: NaN never passes --------------------------------------------------------------------------

def test_6_nan_never_passes_a_check(tmp_path):
    from cbctcal.importers import ImportFormatError, orbit_from_rtk_xml

    det = Detector(16, 16, 1.0, 1.0)
    o = circular_orbit(2, det)
    m = o.matrices_mm()
    good = " ".join(f"{x:.17g}" for x in m[0].ravel())
    nan = " ".join(["nan"] + [f"{x:.17g}" for x in m[1].ravel()[1:]])
    assert not (np.nan > 1e-3)  # the item: the old matrix check was "difference > 1e-3", NaN slipped through
    text = ('<?xml version="1.0"?><RTKThreeDCircularGeometry version="3"><SourceToIsocenterDistance>1000'
            "</SourceToIsocenterDistance><SourceToDetectorDistance>1536</SourceToDetectorDistance>"
            f"<Projection><GantryAngle>0</GantryAngle><Matrix>{good}</Matrix></Projection>"
            f"<Projection><GantryAngle>180</GantryAngle><Matrix>{nan}</Matrix></Projection></RTKThreeDCircularGeometry>")
    (tmp_path / "g.xml").write_text(text)
    with pytest.raises(ImportFormatError, match="NaN"):
        orbit_from_rtk_xml(tmp_path / "g.xml", det)
    # a qa measurement that is not a number fails its tolerance, in qa and in the report's verdict
    data, grid = line_volume(0.8, 0.2, n_y=3)
    w = measure_wire(data, grid, world_wire(PH))
    w.fwhm[:] = np.nan
    assert evaluate(w, None, Tolerances(fwhm_max=1.0)).measurement("wire_fwhm_mm").passed is False
    nom = circular_orbit(N, DET)
    write_test_flexmap(tmp_path / "fm.h5", perturb_orbit(nom, FlexModel.preset("linac"), 1), nom)
    (tmp_path / "qa.json").write_text(json.dumps({"measurements": [
        {"name": "wire_fwhm_mm", "value": None, "units": "mm", "tolerance": {"max": 1.0}, "passed": True}]}))
    r = run(["report", tmp_path / "fm.h5", "--qa", tmp_path / "qa.json", "-o", tmp_path / "r.html", "--json"])
    s = json.loads(r.stdout)
    assert s["passed"] is False and s["failed"] == ["qa:wire_fwhm_mm"]


# -- 7: files from another scan -------------------------------------------------------------------

def test_7_a_flexmap_from_another_scan_is_refused(tiny, tmp_path):
    d, info = tiny
    nom = info.nominal
    others = {"starts at 90 deg": circular_orbit(N, DET, start_deg=90.0),
              "180 deg arc": circular_orbit(N, DET, arc_deg=180.0),
              "another panel": circular_orbit(N, Detector(128, 128, 2.0, 2.0)),
              "18 views": circular_orbit(18, DET)}
    same = tmp_path / "same.h5"
    write_test_flexmap(same, perturb_orbit(nom, FlexModel.preset("carm"), 1), nom)
    for what, other in others.items():
        p = tmp_path / f"{what}.h5"
        write_test_flexmap(p, perturb_orbit(other, FlexModel.preset("carm"), 1), other)
        with pytest.raises(Exception, match="not from one scan"):  # the helper both commands use
            check_same_scan(read_flexmap(p).nominal, nom, "the flexmap", "the scan")
        r = run(["reconstruct", d / "scan.h5", "--geometry", p, "--size", 8, 8, 8, "--voxel", 8,
                 "-o", tmp_path / "v.h5"])
        assert r.exit_code == 2 and "not from one scan" in one_line(r), what
        r = run(["report", p, "--scan", d / "scan.h5", "-o", tmp_path / "r.html"])
        assert r.exit_code == 2 and "not from one scan" in one_line(r), what
    assert not (tmp_path / "v.h5").exists()
    # the same protocol scanned again (another flexmap of the same nominal orbit) is fine, and so is a
    # volume reconstructed with it beside the flexmap and the scan in a report
    r = run(["reconstruct", d / "scan.h5", "--geometry", same, "--size", 8, 8, 8, "--voxel", 8,
             "-o", tmp_path / "v.h5", "-q"])
    assert r.exit_code == 0, r.output
    r = run(["report", same, "--scan", d / "scan.h5", "--volume", tmp_path / "v.h5", "-o", tmp_path / "r.html", "-q"])
    assert r.exit_code == 0, r.output
    # a volume of this scan beside a flexmap of a scan that started at 90 deg
    r = run(["report", tmp_path / "starts at 90 deg.h5", "--volume", tmp_path / "v.h5", "-o", tmp_path / "r3.html"])
    assert r.exit_code == 2 and "not from one scan" in one_line(r)


# -- 9: qa passes a broken machine ----------------------------------------------------------------

def two_lobes(sep, n_y=8, amplitudes=(0.05, 0.04), smeared=()):
    """The wire imaged as two Gaussian lobes (FWHM 0.7 mm) ``sep`` mm apart, as a wrong geometry
    images it; in the slices ``smeared`` it is a blob too wide to fit (FWHM 6 mm)."""
    c = np.asarray(world_wire(PH).center)
    voxel, half = 0.15, 7.0
    n = int(round(2 * half / voxel)) + 1
    grid = Volume.centred((n, n_y, n), (voxel, 2.0, voxel), (c[0], 0.0, c[2]))
    X, Z = np.meshgrid(grid.axis(0), grid.axis(2))
    s = 0.7 / FWHM_PER_SIGMA
    sl = 0.001 + sum(a * np.exp(-0.5 * (((X - c[0] - dx) / s) ** 2 + ((Z - c[2]) / s) ** 2))
                     for a, dx in zip(amplitudes, (-sep / 2, sep / 2)))
    data = np.repeat(sl[:, None, :], n_y, axis=1)
    s6 = 6.0 / FWHM_PER_SIGMA
    data[:, list(smeared), :] = (0.001 + 0.05 * np.exp(-0.5 * (((X - c[0]) / s6) ** 2 + ((Z - c[2]) / s6) ** 2)))[:, None, :]
    data = data + np.random.default_rng(0).normal(0, 5e-4, data.shape)
    return data.astype(np.float32), grid, X, Z, c


def test_9_qa_does_not_pass_a_broken_machine(tmp_path):
    wire = world_wire(PH)
    tol = Tolerances(fwhm_max=1.0, mtf50_min=0.1, bb_error_max=0.5)
    # (a) a sharp wire in 3 of 8 slices, smeared past fitting in the others: the item passed it on those 3
    data, grid, *_ = two_lobes(0.0, smeared=range(3, 8))
    w = measure_wire(data, grid, wire)
    assert w.n_slices == 8 and w.n_ok == 3 and np.all(w.fwhm[w.ok] < 0.75)
    rep = evaluate(w, None, tol)
    m = rep.measurement("wire_fwhm_mm")
    assert m.passed is False and not np.isfinite(m.value) and "3 of 8 slices" in m.note and not rep.passed
    assert evaluate(w, None, tol, min_slice_fraction=0.2).measurement("wire_fwhm_mm").passed is True  # settable
    # (b) two lobes 3 mm apart: the Gaussian fit alone locks onto one and reads sharp ...
    data, grid, X, Z, c = two_lobes(3.0)
    disc = np.hypot(X - c[0] + 1.5, Z - c[2]) <= 4
    f = fit_gaussian_2d(data[:, 0, :][disc], X[disc], Z[disc], x_start=c[0] - 1.5, z_start=c[2], max_shift=2,
                        max_sigma=2)
    assert f.ok and f.fwhm < 0.75
    # ... the measurement reads broad (distance + a lobe's width), and the MTF is not measured
    w = measure_wire(data, grid, wire)
    assert w.n_ok == 8 and np.all(w.fwhm[w.ok] > 3.0) and w.lobes.all()
    rep = evaluate(w, None, tol)
    assert rep.measurement("wire_fwhm_mm").passed is False
    assert rep.measurement("wire_mtf50_lp_mm").passed is False
    data, grid, *_ = two_lobes(0.0)  # one lobe stays one lobe
    w = measure_wire(data, grid, wire)
    assert not w.lobes.any() and np.all(np.abs(w.fwhm[w.ok] - 0.7) < 0.02)
    assert evaluate(w, None, Tolerances(fwhm_max=1.0, mtf50_min=0.1)).passed
    # (c) a ridge (streaks of a 90-view scan) divided by zero in the fit
    x, z = np.meshgrid(np.arange(-4, 4.01, 0.15), np.arange(-4, 4.01, 0.15))
    ridge = 0.001 + 0.05 * np.exp(-0.5 * ((-math.sin(1.0) * x + math.cos(1.0) * z) / 0.3) ** 2)
    r = np.hypot(x, z) <= 4
    f = fit_gaussian_2d(ridge[r], x[r], z[r], x_start=0.1, z_start=0.0)
    assert not f.ok and f.reason
    # (d) a phantom without its marker measured with a phantom file that has one
    nomarker = load_phantom("cho24-nomarker")
    data, grid = bb_volume(nomarker.world_bbs(), nomarker.bb_diameters)
    b = measure_bbs(data, grid, PH)
    marker = int(np.flatnonzero(PH.bb_labels[:, 0] == -1)[0])
    assert b.n_found == 24 and not b.found[marker] and np.isnan(b.error[marker]) and b.max < 0.05
    assert any("absent" in k for k in b.reasons)
    b = measure_bbs(data[:, :, : data.shape[2] // 5], Volume((data.shape[0], data.shape[1], data.shape[2] // 5),
                                                              grid.spacing, grid.origin), PH)
    rep = evaluate(None, b, tol)  # a few BBs only: not measured, fails
    assert 0 < b.n_found < 13 and rep.measurement("bb_error_max_mm").passed is False


# -- 15: saturated or empty data ------------------------------------------------------------------

def test_15_saturated_or_empty_data_warn_or_fail(tiny, tmp_path):
    d, info = tiny
    rng = np.random.default_rng(0)
    frames = rng.integers(20000, 30000, (6, 16, 16)).astype(np.uint16)
    frames[1, :8] = 65535  # half a frame saturated
    frames[3] = 0  # a dropped frame
    tifffile.imwrite(tmp_path / "p.tif", frames)
    flat = np.full((16, 16), 65535, np.uint16)
    tifffile.imwrite(tmp_path / "flat.tif", flat)
    base = ["import", tmp_path / "p.tif", "--phantom", "cho24", "--pitch", 1.0, "--sid", 1000, "--sdd", 1536]
    r = run([*base, "--i0", 40000, "-o", tmp_path / "s.h5", "--json"])
    assert r.exit_code == 0
    warn = json.loads(r.stdout)["warnings"]
    assert any("saturated" in w and "65535" in w for w in warn) and any("all zero" in w and "3 (p.tif)" in w for w in warn)
    r = run([*base, "--flat", tmp_path / "flat.tif", "-o", tmp_path / "s2.h5"])
    assert r.exit_code == 0 and "flat field is saturated" in r.stderr
    tifffile.imwrite(tmp_path / "z.tif", np.zeros((6, 16, 16), np.uint16))
    r = run(["import", tmp_path / "z.tif", *base[2:], "--i0", 100, "-o", tmp_path / "s3.h5"])
    assert r.exit_code == 2 and "all zero" in one_line(r) and not (tmp_path / "s3.h5").exists()
    # reconstruct: zero or negated intensities mean nothing; a volume no view sees neither
    import h5py

    for name, f in (("zero", lambda a: 0 * a), ("negated", lambda a: -np.exp(-a) * 1e5)):
        p = tmp_path / f"{name}.h5"
        with h5py.File(d / "scan.h5") as src, h5py.File(p, "w") as dst:
            for k, v in src.attrs.items():
                dst.attrs[k] = v
            for k in src:
                src.copy(k, dst)
            ds = dst["projections"]
            ds[...] = f(ds[...])
            ds.attrs["kind"] = "intensity"
            ds.attrs["i0"] = 1e5
        r = run(["reconstruct", p, "--size", 8, 8, 8, "--voxel", 8, "-o", tmp_path / "v.h5"])
        assert r.exit_code == 2 and "nothing to reconstruct" in one_line(r), (name, r.output)
    r = run(["reconstruct", d / "scan.h5", "--center", 1e9, 0, 0, "--size", 8, 8, 8, "--voxel", 8, "-o", tmp_path / "v.h5"])
    assert r.exit_code == 2 and "outside every view's field of view" in one_line(r)
    r = run(["reconstruct", d / "scan.h5", "--center", 150, 0, 0, "--size", 8, 8, 8, "--voxel", 4, "-o", tmp_path / "v.h5"])
    assert r.exit_code == 0 and "seen by at least half the views" in one_line(r, "warning")
    # simulate with no BB on the panel says so
    r = run(["simulate", "--views", 2, "--cols", 16, "--rows", 16, "--pitch", 0.8, "--supersample", 1,
             "--phantom-offset", 300, 0, 0, "-o", tmp_path / "off.h5", "-q"])
    assert r.exit_code == 0 and "no BB of the phantom projects onto the panel" in one_line(r, "warning")
    # qa: an all-zero volume holds no BB (never "25 of 25 found")
    from cbctcal.io import VolumeFile, write_volume

    sp = np.array([2.0, 2.0, 2.0])
    org = -sp * 63 / 2
    write_volume(tmp_path / "zero_vol.h5", VolumeFile(np.zeros((64, 64, 64), np.float32), sp, org, info.nominal,
                                                      "nominal", {}, PH), command="test")
    r = run(["qa", tmp_path / "zero_vol.h5", "--bb-error-max", 0.5])
    assert r.exit_code == 2 and "found neither" in one_line(r)
    b = measure_bbs(np.zeros((64, 64, 64), np.float32), Volume((64, 64, 64), tuple(sp), tuple(org)), PH)
    assert b.n_found == 0
