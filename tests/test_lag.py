"""Panel lag (``--lag a1[,a2...]``): the recursive correction inverts the forward model (y_n = (1 - sum a)
x_n + sum a_k x_(n-k)) to float precision, at import with and without dark and flat fields; bad
coefficients are refused in one line; and a lagged scan detected without the correction keeps its BBs,
its centres shifted against the motion by about a x the step (docs/INTEROP.md), which the correction
removes."""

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
