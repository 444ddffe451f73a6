"""Defective pixels at import: the map from the dark and flat fields (dead, bright, hot, noisy) and from
``--defect-map``, the stored projections interpolated there, ``/defects`` in the scan file, ``info``'s
counts, the refusals, and detection giving the defects zero weight (a dead column through a BB shadow)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import tifffile
from click.testing import CliRunner

from cbctcal.cli import main
from cbctcal.detect import detect_scan
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel
from cbctcal.importers import DefectFill, GeometrySpec, ImportFormatError, defect_map, import_scan
from cbctcal.io import iter_projections, read_scan_info
from cbctcal.measured import BB_FOUND, BB_REJECTED
from cbctcal.phantom import load_phantom
from cbctcal.simulate import SimulationSettings, simulate_scan

PH = load_phantom("cho24")
SHAPE = (120, 160)  # rows x cols
BASE = ["--phantom", "cho24", "--pitch", "2", "--sid", "1000", "--sdd", "1536"]


def projections(path):
    return np.concatenate([b for _, b in iter_projections(path)])


def panel(seed=0, n_flats=5):
    """A dark and flats with known defects: dead columns 30 and 90-91 (the second a weak gain), a dead
    row 77, three hot pixels and two noisy ones; gains scatter 10 % and fall 30 % across the panel."""
    rng = np.random.default_rng(seed)
    dark = 100 + rng.normal(0, 2, SHAPE)
    gain = 20000 * (1 + 0.1 * rng.standard_normal(SHAPE)) * np.linspace(0.7, 1.0, SHAPE[1])[None]
    truth = {c: np.zeros(SHAPE, bool) for c in ("dead", "hot", "noisy")}
    gain[:, 30] = 0
    gain[:, 90:92] *= 0.2
    gain[77, :] = -5
    truth["dead"][:, [30, 90, 91]] = True
    truth["dead"][77] = True
    for r, c in [(10, 10), (100, 150), (40, 60)]:
        dark[r, c] += 800
        truth["hot"][r, c] = True
    noisy = [(60, 45), (110, 20)]
    flats = []
    for _ in range(n_flats):
        f = dark + gain + rng.normal(0, np.sqrt(np.maximum(gain, 1)))
        for r, c in noisy:
            f[r, c] += rng.normal(0, 3000)
        flats.append(f)
    for r, c in noisy:
        truth["noisy"][r, c] = True
    return dark, np.stack(flats), gain, truth


def test_defect_map_finds_the_defects_and_few_others():
    dark, flats, _, truth = panel()
    mask, counts = defect_map(dark, flats.mean(0), flat_var=flats.var(0, ddof=1), n_flats=len(flats))
    every = truth["dead"] | truth["hot"] | truth["noisy"]
    assert np.all(mask[every]), "a defect was missed"
    assert int(np.sum(mask & ~every)) <= 3  # false positives on 19 200 pixels with 10 % gain scatter
    assert counts["total"] == int(mask.sum())
    assert counts["dead"] == int(truth["dead"].sum())
    assert counts["hot"] == 3 and counts["noisy"] >= 2 and counts["file"] == 0
    # without several flats no pixel is called noisy
    m1, c1 = defect_map(dark, flats.mean(0))
    assert c1["noisy"] == 0 and not np.any(m1[truth["noisy"]] & ~truth["dead"][truth["noisy"]])
    # a given map is OR-ed in
    extra = np.zeros(SHAPE, bool)
    extra[5, 5] = True
    m2, c2 = defect_map(dark, flats.mean(0), extra=extra)
    assert m2[5, 5] and c2["file"] == 1


def test_interpolation_on_a_smooth_image():
    v, u = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    img = 1000 + 300 * np.sin(u / 17.0) * np.cos(v / 23.0) + 0.5 * u
    _, _, _, truth = panel()
    m = truth["dead"] | truth["hot"] | truth["noisy"]
    m[0:3, 0:3] = True  # a corner cluster: edges use one side
    got = DefectFill(m).apply(np.where(m, 1e9, img))
    inner = m.copy()
    inner[0:3, 0:3] = False
    assert np.abs(got - img)[inner].max() < 0.01 * 300  # linear interpolation across 1-2 px gaps
    assert np.abs(got - img)[0:3, 0:3].max() < 0.15 * 300  # the corner: the nearest good values
    np.testing.assert_array_equal(got[~m], img[~m])


def _write_panel(tmp_path, n_flats=5, seed=0):
    dark, flats, gain, truth = panel(seed, n_flats)
    v, u = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    att = 0.3 + 0.2 * np.sin(u / 25.0) * np.cos(v / 19.0)  # a smooth line integral
    views = np.stack([att * (1 + 0.1 * k) for k in range(4)])
    raw = dark + gain * np.exp(-views)
    tifffile.imwrite(tmp_path / "proj.tif", raw.astype(np.float32), photometric="minisblack")
    tifffile.imwrite(tmp_path / "dark.tif", dark[None].astype(np.float32), photometric="minisblack")
    tifffile.imwrite(tmp_path / "flat.tif", flats.astype(np.float32), photometric="minisblack")
    return views, truth


def run(args):
    return CliRunner().invoke(main, args)


def one_line_error(r, msg):
    assert r.exit_code == 2, r.output
    assert msg in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1 and "Traceback" not in r.output


def test_import_interpolates_defects_stores_the_map_and_info_counts(tmp_path):
    views, truth = _write_panel(tmp_path)
    out = tmp_path / "scan.h5"
    r = run(["import", str(tmp_path / "proj.tif"), *BASE, "--dark", str(tmp_path / "dark.tif"), "--flat",
             str(tmp_path / "flat.tif"), "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.output)
    every = truth["dead"] | truth["hot"] | truth["noisy"]
    assert s["defect_pixels"] >= every.sum() and s["defects"]["dead"] == truth["dead"].sum()
    assert any("defective" in w for w in s["warnings"])
    info = read_scan_info(out)
    assert info.defects is not None and info.defects.shape == SHAPE and np.all(info.defects[every])
    assert info.defect_counts["total"] == s["defect_pixels"]
    with h5py.File(out) as f:
        ds = f["defects"]
        assert ds.dtype == np.uint8 and ds.attrs["units"] == "1"
        assert json.loads(ds.attrs["counts"])["hot"] == 3
        st = json.loads(f["import"].attrs["settings"])
    # flat <= dark: row 77 and about half of column 30 (its flat is the dark plus noise); kept, and among the dead
    assert SHAPE[1] <= st["corrections"]["bad_pixels"] <= s["defects"]["dead"]
    assert st["corrections"]["defects"]["total"] == s["defect_pixels"]
    got = -np.log(projections(out) / info.i0)
    # the stored projections at the defects: interpolated, near the true line integral (not I0: 0)
    ref = -np.log(np.exp(-views) * 1.0)  # relative to the local gain; I0 = the median gain
    d = got - ref
    offset = np.median(d[:, ~info.defects])  # log(I0 / gain) varies per pixel; its median over good pixels
    assert np.all(np.abs(got[:, truth["dead"]]) > 0.1)  # no longer I0 (a line integral of 0)
    assert np.abs(d[:, every] - offset).max() < 0.35  # the 10 % gain scatter of the neighbours, and smooth data
    # info reports the counts
    r = run(["info", str(out), "--json"])
    assert r.exit_code == 0, r.output
    js = json.loads(r.output)
    assert js["defect_pixels"] == s["defect_pixels"] and js["defects"]["hot"] == 3
    r = run(["info", str(out)])
    assert r.exit_code == 0 and "defect_pixels" in r.output and "hot" in r.output


def test_flipped_import_flips_the_map(tmp_path):
    _write_panel(tmp_path, n_flats=1)
    extra = np.zeros(SHAPE, np.uint8)
    extra[3, 4] = 1
    np.save(tmp_path / "map.npy", extra)
    out = tmp_path / "scan.h5"
    r = run(["import", str(tmp_path / "proj.tif"), *BASE, "--dark", str(tmp_path / "dark.tif"), "--flat",
             str(tmp_path / "flat.tif"), "--defect-map", str(tmp_path / "map.npy"), "--flip-cols", "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    info = read_scan_info(out)
    assert info.defects[3, SHAPE[1] - 1 - 4] and info.defects[:, SHAPE[1] - 1 - 30].all()
    assert info.defect_counts["file"] == 1 and info.defect_counts["noisy"] == 0  # one flat: no noise measured


def test_defect_map_file_for_line_integrals_and_tiff(tmp_path):
    li = np.tile(np.linspace(0, 1, SHAPE[1], dtype=np.float32), (3, SHAPE[0], 1))
    tifffile.imwrite(tmp_path / "li.tif", li, photometric="minisblack")
    m = np.zeros(SHAPE, np.uint8)
    m[:, 50] = 255
    tifffile.imwrite(tmp_path / "map.tif", m)
    out = tmp_path / "scan.h5"
    r = run(["import", str(tmp_path / "li.tif"), *BASE, "--kind", "line-integral", "--defect-map",
             str(tmp_path / "map.tif"), "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    info = read_scan_info(out)
    assert info.defects[:, 50].all() and info.defects.sum() == SHAPE[0]
    np.testing.assert_allclose(projections(out), li, atol=1e-6)  # linear in u: interpolated exactly


def test_bad_defect_input_is_one_line(tmp_path):
    _write_panel(tmp_path, n_flats=1)
    common = ["import", str(tmp_path / "proj.tif"), *BASE, "--dark", str(tmp_path / "dark.tif"), "--flat",
              str(tmp_path / "flat.tif"), "-o", str(tmp_path / "o.h5")]
    np.save(tmp_path / "small.npy", np.zeros((10, 10), np.uint8))
    one_line_error(run(common + ["--defect-map", str(tmp_path / "small.npy")]), "is 10 x 10, the frames are 120 x 160")
    np.save(tmp_path / "all.npy", np.ones(SHAPE, np.uint8))
    one_line_error(run(common + ["--defect-map", str(tmp_path / "all.npy")]), "every one of the 19200 pixels is defective")
    half = np.zeros(SHAPE, np.uint8)
    half[:70] = 1
    np.save(tmp_path / "half.npy", half)
    one_line_error(run(common + ["--defect-map", str(tmp_path / "half.npy")]), "more than 50 %")
    (tmp_path / "junk.npy").write_bytes(b"not numpy")
    one_line_error(run(common + ["--defect-map", str(tmp_path / "junk.npy")]), "cannot read it")
    # a flat darker than the dark everywhere
    dark = tifffile.imread(tmp_path / "dark.tif")
    tifffile.imwrite(tmp_path / "darkflat.tif", (dark - 50).astype(np.float32), photometric="minisblack")
    one_line_error(run(["import", str(tmp_path / "proj.tif"), *BASE, "--dark", str(tmp_path / "dark.tif"), "--flat",
                        str(tmp_path / "darkflat.tif"), "-o", str(tmp_path / "o.h5")]), "not brighter than the dark")
    assert not (tmp_path / "o.h5").exists()
    with pytest.raises(ImportFormatError, match="not brighter"):
        defect_map(np.ones(SHAPE), np.zeros(SHAPE))


@pytest.fixture(scope="module")
def dead_column_scans(tmp_path_factory):
    """A simulated scan (noise-free) imported three ways: clean; with a dead column whose flat equals
    the dark (interpolated and mapped now); and as the old import stored it (the column at I0)."""
    tmp = tmp_path_factory.mktemp("dc")
    det = Detector(352, 352, 0.5, 0.5)  # 2 mm BBs: shadows of radius ~3 px
    sim = tmp / "sim.h5"
    simulate_scan(sim, PH, circular_orbit(16, det), FlexModel.preset("linac"),
                  SimulationSettings(i0=1e5, seed=3, ss_sphere=4, noise=False, blur_sigma_px=0.7))
    info = read_scan_info(sim)
    counts = projections(sim)
    uv = info.truth.bb_uv
    # the column: 1.5 px beside the centre of a BB of view 0 near the middle of the panel
    j = int(np.argmin(np.abs(uv[0, :, 0] - 176) + np.abs(uv[0, :, 1] - 176)))
    col = int(np.floor(uv[0, j, 0] + 1.5))
    geo = GeometrySpec(pitch_u=0.5, pitch_v=0.5, sid=1000.0, sdd=1536.0)
    tifffile.imwrite(tmp / "p.tif", counts, photometric="minisblack")
    import_scan([tmp / "p.tif"], tmp / "clean.h5", PH, geo, i0=1e5)
    flat = np.full(counts.shape[1:], 1e5, np.float32)
    flat[:, col] = 0.0
    tifffile.imwrite(tmp / "flat.tif", flat)
    tifffile.imwrite(tmp / "dark.tif", np.zeros_like(flat))
    import_scan([tmp / "p.tif"], tmp / "new.h5", PH, geo, dark=[tmp / "dark.tif"], flat=[tmp / "flat.tif"])
    old = counts.copy()
    old[:, :, col] = 1e5  # what the import did before: flat <= dark set to I0
    tifffile.imwrite(tmp / "old.tif", old, photometric="minisblack")
    import_scan([tmp / "old.tif"], tmp / "old.h5", PH, geo, i0=1e5)
    return info, col, {k: tmp / f"{k}.h5" for k in ("clean", "new", "old")}


@pytest.mark.slow
def test_a_dead_column_through_bb_shadows_is_left_out_of_the_centres(dead_column_scans):
    info, col, scans = dead_column_scans
    truth = info.truth.bb_uv
    new_info = read_scan_info(scans["new"])
    assert new_info.defects is not None and new_info.defects[:, col].all() and new_info.defects.sum() == 352
    dets = {k: detect_scan(read_scan_info(p))[0] for k, p in scans.items()}
    # the BBs whose shadow the column crosses (radius ~ 3 px here), in every view
    hit = np.abs(truth[..., 0] - col) < 4.0
    assert hit.sum() >= 10
    err = {}
    for k, d in dets.items():
        e = np.linalg.norm(d.uv - truth, axis=-1)
        e = np.where(d.status == BB_FOUND, e, np.inf)  # a BB lost counts as worst
        err[k] = e
    clean, new, old = (err[k][hit] for k in ("clean", "new", "old"))
    # a BB whose shadow the column takes more than DEFECT_SHARE_MAX of is left out (its centroid, blind
    # there, would be off beyond its stated error), rejected; the others near the column keep their centres
    lost = np.isfinite(clean) & ~np.isfinite(new)
    assert lost.sum() > 0 and np.all(dets["new"].status[hit][lost] == BB_REJECTED)
    kept = np.isfinite(clean) & np.isfinite(new)
    assert not kept.any() or np.max(new[kept]) < 0.05, np.max(new[kept])  # px
    # beside the column (its edge 1-5 px from the shadow's): kept, and as good as in the clean scan
    beside = (np.abs(truth[..., 0] - col) >= 4.0) & (np.abs(truth[..., 0] - col) < 8.0) & np.isfinite(err["clean"])
    assert beside.sum() >= 3 and np.all(np.isfinite(err["new"][beside]))
    assert np.max(err["new"][beside]) < 0.05 and np.max(err["new"][beside] - err["clean"][beside]) < 0.02
    # the old behaviour (the column at I0: a bright line through the shadow) is far worse
    worst_old = np.max(old[np.isfinite(clean)])
    assert worst_old > 0.2, worst_old
    # BBs the column does not cross: as in the clean scan
    far = ~hit & np.isfinite(err["clean"]) & (np.abs(truth[..., 0] - col) > 12)
    # (the view's refitted projection, from a BB fewer, moves their windows a little: within the noise)
    rms = {k: float(np.sqrt(np.mean((dets[k].uv[far] - truth[far]) ** 2))) for k in ("new", "clean")}
    assert rms["new"] < 1.1 * rms["clean"], rms
    assert np.max(np.abs(dets["new"].uv[far] - dets["clean"].uv[far])) < 0.02


def test_detect_without_a_map_is_unchanged(dead_column_scans):
    """A scan without /defects reads ``defects`` None, and an empty map changes nothing."""
    info, _, scans = dead_column_scans
    assert read_scan_info(scans["clean"]).defects is None and info.defects is None
    from cbctcal.detect import DetectSettings, PhantomModel, detect_view
    from cbctcal.detect.candidates import to_line_integral

    c = read_scan_info(scans["clean"])
    L = to_line_integral(projections(scans["clean"])[0], "intensity", c.i0)
    model = PhantomModel.from_phantom(PH, DetectSettings())
    a = detect_view(L, c.nominal[0], model, i0=c.i0)
    b = detect_view(L, c.nominal[0], model, i0=c.i0, defects=np.zeros(L.shape, bool))
    np.testing.assert_array_equal(a.uv, b.uv)
    np.testing.assert_array_equal(a.status, b.status)
