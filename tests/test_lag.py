"""Panel lag (``--lag a1[,a2...]``): the recursive correction inverts the forward model (y_n = (1 - sum a)
x_n + sum a_k x_(n-k)) to float precision, at import with and without dark and flat fields; bad
coefficients are refused in one line; and a lagged scan detected without the correction keeps its BBs,
its centres shifted against the motion by about a x the step (docs/INTEROP.md), which the correction
removes. Detect's own estimate (``DetectSettings(lag="auto")``, :mod:`cbctcal.detect.lag`): the ghost
estimator recovers the lag of moving shadows, the corrected frames invert add_lag, and on a small scan
through tests/flatpanel.py a 3 % lag is measured within its error and corrected to the lag-free
centres, a lag-free scan measures ~0 and changes nothing, an imported --lag is not corrected again."""

from __future__ import annotations

import json

import numpy as np
import pytest
import tifffile
from click.testing import CliRunner

from cbctcal.cli import main
from cbctcal.detect import detect_scan
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel
from cbctcal.importers import GeometrySpec, ImportFormatError, LagCorrection, add_lag, check_lag, import_scan
from cbctcal.io import iter_projections, read_scan_info
from cbctcal.measured import BB_FOUND
from cbctcal.phantom import load_phantom
from cbctcal.simulate import SimulationSettings, simulate_scan

PH = load_phantom("cho24")
BASE = ["--phantom", "cho24", "--pitch", "2", "--sid", "1000", "--sdd", "1536"]


def projections(path):
    return np.concatenate([b for _, b in iter_projections(path)])


def run(args):
    return CliRunner().invoke(main, args)


def test_the_recursion_inverts_the_forward_model():
    rng = np.random.default_rng(0)
    x = 1000 + 500 * rng.random((25, 6, 7))
    for a in [(0.05,), (0.04, 0.02, 0.01), (0.2, 0.0, 0.05)]:
        y = add_lag(x, a)
        assert np.abs(y - x).max() > 1  # the lag is there
        c = LagCorrection(a)
        back = np.stack([c.apply(f) for f in y])
        np.testing.assert_allclose(back, x, rtol=1e-12)
    # the forward model by hand: frame 1 = (1 - a) x1 + a x0
    y = add_lag(x, (0.1,))
    np.testing.assert_allclose(y[1], 0.9 * x[1] + 0.1 * x[0])
    np.testing.assert_allclose(y[0], 0.9 * x[0])  # no beam before the first frame


def test_import_with_lag_recovers_the_frames(tmp_path):
    rng = np.random.default_rng(1)
    x = 2000 + 1000 * rng.random((12, 16, 20))  # counts, as the beam gave them
    a = (0.05, 0.02)
    tifffile.imwrite(tmp_path / "y.tif", add_lag(x, a).astype(np.float32), photometric="minisblack")
    out = tmp_path / "s.h5"
    r = run(["import", str(tmp_path / "y.tif"), *BASE, "--i0", "3000", "--lag", "0.05,0.02", "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["lag"] == [0.05, 0.02]
    np.testing.assert_allclose(projections(out), x.astype(np.float32), rtol=1e-6)
    # without --lag the frames keep it
    import_scan([tmp_path / "y.tif"], tmp_path / "n.h5", PH,
                GeometrySpec(pitch_u=2.0, pitch_v=2.0, sid=1000.0, sdd=1536.0), i0=3000)
    assert np.abs(projections(tmp_path / "n.h5") / x - 1).max() > 0.01


def test_lag_is_corrected_after_the_dark_and_before_the_gain(tmp_path):
    rng = np.random.default_rng(2)
    n, shape = 10, (16, 20)
    dark = 100 + 10 * rng.random(shape)
    gain = 20000 * (1 + 0.2 * rng.random(shape))
    t = np.exp(-0.5 * rng.random((n, *shape)))  # transmission
    raw = dark + add_lag(gain * t, (0.08,))
    tifffile.imwrite(tmp_path / "p.tif", raw.astype(np.float64), photometric="minisblack")
    tifffile.imwrite(tmp_path / "d.tif", dark[None].astype(np.float64), photometric="minisblack")
    tifffile.imwrite(tmp_path / "f.tif", (dark + gain)[None].astype(np.float64), photometric="minisblack")
    out = tmp_path / "s.h5"
    r = run(["import", str(tmp_path / "p.tif"), *BASE, "--dark", str(tmp_path / "d.tif"), "--flat",
             str(tmp_path / "f.tif"), "--lag", "0.08", "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    i0 = read_scan_info(out).i0
    np.testing.assert_allclose(projections(out), (i0 * t).astype(np.float32), rtol=1e-6)


@pytest.mark.parametrize("lag, msg", [
    ("-0.01", "must be finite and >= 0"),
    ("0.5,0.6", "sum to less than 1"),
    ("0.6", "unstable"),
    ("abc", "give the coefficients as numbers"),
    ("nan", "must be finite"),
    (",".join(["0.001"] * 65), "1 to 64 coefficients"),
])
def test_bad_lag_is_one_line(tmp_path, lag, msg):
    tifffile.imwrite(tmp_path / "y.tif", np.ones((3, 8, 8), np.float32), photometric="minisblack")
    r = run(["import", str(tmp_path / "y.tif"), *BASE, "--i0", "10", "--lag", lag, "-o", str(tmp_path / "o.h5")])
    assert r.exit_code == 2 and msg in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1 and "Traceback" not in r.output
    assert not (tmp_path / "o.h5").exists()


def test_lag_on_line_integrals_is_refused(tmp_path):
    tifffile.imwrite(tmp_path / "y.tif", np.ones((3, 8, 8), np.float32), photometric="minisblack")
    r = run(["import", str(tmp_path / "y.tif"), *BASE, "--kind", "line-integral", "--lag", "0.05", "-o",
             str(tmp_path / "o.h5")])
    assert r.exit_code == 2 and "not line integrals" in r.output
    with pytest.raises(ImportFormatError, match="unstable"):
        check_lag([0.45, 0.3])  # sum < 1, but the recursion diverges


@pytest.mark.slow
def test_lag_left_in_shifts_centres_against_the_motion_and_the_correction_removes_it(tmp_path):
    """A scan with a 0.6 deg step (a BB 50 mm from the axis moves ~1.6 px a view at this pitch): a 10 %
    first-frame lag leaves a trailing copy of each shadow; detection still finds the BBs, each centre
    shifted back along its motion by roughly a x its step; ``--lag`` removes the shift."""
    det = Detector(352, 352, 0.5, 0.5)
    n = 30
    sim = tmp_path / "sim.h5"
    simulate_scan(sim, PH, circular_orbit(n, det, arc_deg=0.6 * n), FlexModel(name="none"),
                  SimulationSettings(i0=1e5, seed=4, ss_sphere=4, noise=False, blur_sigma_px=0.7))
    info = read_scan_info(sim)
    truth = info.truth.bb_uv
    a = 0.1
    tifffile.imwrite(tmp_path / "lag.tif", add_lag(projections(sim), (a,)).astype(np.float32),
                     photometric="minisblack")
    geo = GeometrySpec(pitch_u=0.5, pitch_v=0.5, sid=1000.0, sdd=1536.0, step_deg=0.6)
    import_scan([tmp_path / "lag.tif"], tmp_path / "left.h5", PH, geo, i0=1e5)
    import_scan([tmp_path / "lag.tif"], tmp_path / "fixed.h5", PH, geo, i0=1e5, lag=(a,))
    clean, _ = detect_scan(sim)
    left, _ = detect_scan(tmp_path / "left.h5")
    fixed, _ = detect_scan(tmp_path / "fixed.h5")
    ok = clean.status == BB_FOUND
    ok[:3] = False  # the first frames: no lag yet
    assert np.sum(left.status[ok] == BB_FOUND) >= 0.95 * ok.sum()  # robust: the BBs are still found
    both = ok & (left.status == BB_FOUND) & (fixed.status == BB_FOUND)
    motion = np.gradient(truth, axis=0)  # px per view
    e_left = left.uv - truth
    along = np.sum(e_left * motion, -1) / np.maximum(np.linalg.norm(motion, axis=-1), 1e-9)
    speed = np.linalg.norm(motion, axis=-1)
    moving = both & (speed > 0.5)
    assert moving.sum() > 100
    # against the motion by about a x the step: the centroid of (1 - a) x_n + a x_(n-1)
    ratio = -along[moving] / speed[moving]
    assert 0.6 * a < np.median(ratio) < 1.2 * a, np.median(ratio)  # 0.09 here: the window cuts part of the copy
    # the correction removes it
    e_fixed = np.linalg.norm(fixed.uv - truth, axis=-1)[both]
    e_clean = np.linalg.norm(clean.uv - truth, axis=-1)[both]
    assert np.max(np.abs(e_fixed - e_clean)) < 2e-3
    assert np.median(np.linalg.norm(e_left, axis=-1)[moving]) > 5 * np.median(e_clean)


# ---- the lag left in the projections, measured by detect (``DetectSettings(lag="auto")``) ----------------------

def _disk_deficits(n, centres, radius, a, i0, rng):
    """Views of BB-like shadows (deficit 0.5 inside ``radius``) moving by ``centres[k]`` per view, lagged by
    ``a`` (fir) and with Gaussian noise of a panel at ``i0``; returned as deficits ``1 - t``."""
    vv, uu = np.mgrid[0:64, 0:64]
    x = np.ones((n, 64, 64))
    for k in range(n):
        for c in centres(k):
            x[k][(uu - c[0]) ** 2 + (vv - c[1]) ** 2 <= radius ** 2] = 0.5
    y = add_lag(x, (a,)) if a else x
    return 1 - (y + rng.normal(0, 1 / np.sqrt(i0), y.shape)), x


@pytest.mark.parametrize("mirror", [False, True])
@pytest.mark.parametrize("a", [0.0, 0.02, 0.05])
def test_the_ghost_estimator_recovers_the_lag_of_moving_shadows(a, mirror):
    from cbctcal.detect.lag import ghost_sums, solve_lag

    rng = np.random.default_rng(1)
    def centres(k):
        return [(8 + (4.0 * k) % 48, 20.0), (56 - (3.2 * k) % 48, 44.0)]  # 4 and 3.2 px a view
    d, _ = _disk_deficits(40, centres, 3.5, a, 3e4, rng)  # radius 3.5 px: a crescent beyond the 2 px margin
    rows = []
    for k in range(2, 40):
        cur = np.array(centres(k))
        rows.append(ghost_sums(d[k], d[k - 1], d[k - 2], cur, np.full(2, 3.5), np.array(centres(k - 1)),
                               np.full(2, 3.5), np.full(2, 0.7),  # the instrument's shape need not be exact
                               prev_index=[0, 1] if mirror else None))
    est, s_pix, s_view = solve_lag(np.array(rows))
    sigma = max(s_pix, s_view)
    assert 0 < sigma < 0.01
    assert abs(est - a) < 3 * sigma, (est, a, sigma)


def test_the_corrected_frames_invert_add_lag_in_scan_order():
    from cbctcal.detect.lag import LagCorrectedFrames

    rng = np.random.default_rng(2)
    x = 0.2 + rng.random((9, 5, 6))
    y = add_lag(x, (0.04,))
    c = LagCorrectedFrames(y, 9, (0.04,), "intensity")
    np.testing.assert_allclose(c[5], x[5], rtol=1e-12)
    np.testing.assert_allclose(c[2], x[2], rtol=1e-12)  # back: the recursion starts again from view 0
    L = LagCorrectedFrames(-np.log(y), 9, (0.04,), "line_integral")
    np.testing.assert_allclose(L[8], -np.log(x[8]), rtol=1e-10)


@pytest.fixture(scope="module")
def small_panel_scans(tmp_path_factory):
    """A 40-view scan (2 deg steps, 256^2 at 1.2 mm) through tests/flatpanel.py at I0 3e4, lag-free and with a
    3 % first-frame lag, imported with `--dark --flat` (no `--lag`), and the same imported with `--lag 0.03`."""
    from tests.flatpanel import Panel, import_panel_scan, small_primaries

    work = tmp_path_factory.mktemp("lagauto")
    prim, nominal, truth = small_primaries(work, PH)
    out = {"truth": truth}
    for name, lag, corr in (("clean", 0.0, False), ("lag", 0.03, False), ("imported", 0.03, True)):
        ps = import_panel_scan(work / name, iter(prim), Panel(i0=3e4, seed=1, lag=lag), nominal, phantom_arg="cho24",
                               geometry="flags", lag_correct=corr)
        out[name] = ps.scan
    return out


@pytest.mark.slow
def test_detect_measures_a_lag_left_in_and_corrects_it(small_panel_scans):
    from cbctcal.detect.settings import DetectSettings

    s = small_panel_scans
    clean_off, _ = detect_scan(s["clean"], settings=DetectSettings(lag="off"))
    clean, _ = detect_scan(s["clean"], settings=DetectSettings(lag="auto"))
    est = clean.notes["lag_estimated"]
    assert abs(est["a"]) < 3 * est["sigma"] and not est["applied"]  # lag-free: ~0, nothing applied
    np.testing.assert_array_equal(clean.uv, clean_off.uv)  # ... and the centres are those of lag="off"
    assert "lag_estimated" not in clean_off.notes
    left_off, _ = detect_scan(s["lag"], settings=DetectSettings(lag="off"))
    left, _ = detect_scan(s["lag"], settings=DetectSettings(lag="auto"))
    est = left.notes["lag_estimated"]
    assert abs(est["a"] - 0.03) < 3 * est["sigma"] and est["sigma"] < 0.005 and est["applied"], est
    truth = s["truth"]
    both = (clean_off.status == BB_FOUND) & (left.status == BB_FOUND) & (left_off.status == BB_FOUND)
    both[:2] = False
    err = lambda d: np.sqrt(np.mean((d.uv - truth)[both] ** 2))  # noqa: E731
    assert err(left_off) > 1.3 * err(clean_off)  # the lag left in costs the centres ...
    assert err(left) < 1.05 * err(clean_off)  # ... and the estimate's correction takes it out
    assert np.median(np.abs(left.uv - clean_off.uv)[both]) < 0.01
    imported, _ = detect_scan(s["imported"], settings=DetectSettings(lag="auto"))  # the import corrected it
    est = imported.notes["lag_estimated"]
    assert est["imported"] == [0.03] and not est["applied"] and abs(est["a"]) < 3 * est["sigma"] + 0.003
