"""Scatter's slope along the phantom's axis (``DetectSettings(scatter="auto")``, :mod:`cbctcal.detect.scatter`):
the band fit recovers a known slope under a tube's walls, BB shadows and noise, along a tilted axis too; the
field removed has the rings' slopes and no edge; the corrected frames lose it; and on a small scan through
tests/flatpanel.py with scatter, detect measures it, removes it, and the rings' opposite pull along the axis
goes, while a scatter-free scan is left as it is."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbctcal.detect import detect_scan
from cbctcal.detect.scatter import (SCATTER_FLOOR, ScatterCorrectedFrames, ScatterEstimate, TubeGeometry,
                                    ViewGeometry, ring_slopes, slope_field)
from cbctcal.detect.settings import DetectError, DetectSettings
from cbctcal.measured import BB_FOUND
from cbctcal.phantom import load_phantom

PH = load_phantom("cho24")


def _geometry(angle=0.0):
    """A tube's image: centre (100, 128), rings 60 px either side of it, ends 95 px, radius 45 px."""
    return ViewGeometry(angle, np.array([100.0, 128.0]), np.array([-60.0, 60.0]), (-95.0, 95.0), 45.0)


def _bbs(geo):
    """The synthetic view's BB shadows: 7 per ring across the tube, radius 2 px."""
    uv = []
    for wr in geo.ring_w:
        for xb in np.linspace(-38, 38, 7):
            uv.append((geo.centre[0] + xb * math.cos(geo.angle) + wr * math.sin(geo.angle),
                       geo.centre[1] - xb * math.sin(geo.angle) + wr * math.cos(geo.angle)))
    uv = np.array(uv)
    return uv, np.full(len(uv), 2.0)


def _view(geo, slope_at, curvature=2e-6, noise=0.003, bbs=True, seed=0, shape=(256, 200)):
    """A transmission: the tube's walls (constant along its axis' image), a scatter field with the given
    slope along the axis at w = 0 and a curvature, BB shadows on the rings, Gaussian noise."""
    rng = np.random.default_rng(seed)
    vv, uu = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    x, w = geo.coordinates(uu, vv)
    r = np.abs(x)
    walls = np.where(r < 45, np.exp(-0.02 * 2 * (np.sqrt(np.clip(45 ** 2 - r ** 2, 0, None))
                                                   - np.sqrt(np.clip(40 ** 2 - r ** 2, 0, None)))), 1.0)
    inside = np.abs(w) < 95
    t = np.where(inside, walls, 1.0)
    s = 0.2 + slope_at * w + curvature * w ** 2
    img = t + s
    if bbs:
        for u, v in _bbs(geo)[0]:
            d2 = (uu - u) ** 2 + (vv - v) ** 2
            img -= t * 0.6 * np.clip(1 - d2 / 4.0, 0, None)
    return img + noise * rng.standard_normal(shape)


@pytest.mark.parametrize("angle", [0.0, 0.12])
@pytest.mark.parametrize("slope", [0.0, 1.3e-3, -6e-4])
def test_the_band_fit_recovers_the_slope_along_the_axis(angle, slope):
    geo = _geometry(angle)
    fits = ring_slopes(_view(geo, slope, seed=int(1e4 * abs(slope)) + int(10 * angle)), geo, shadows=_bbs(geo))
    for wr, f in zip(geo.ring_w, fits):
        coef, sigma, n = f
        want = slope + 2 * 2e-6 * wr  # the field's slope at the ring
        assert n > 2000 and 0 < sigma < 2e-5
        assert abs(coef[0] - want) < max(4 * sigma, 0.02 * abs(want)), (wr, coef[0], want, sigma)


def test_a_band_beyond_the_tube_is_not_fitted():
    geo = ViewGeometry(0.0, np.array([100.0, 128.0]), np.array([-60.0, 90.0]), (-95.0, 95.0), 45.0)
    fits = ring_slopes(_view(geo, 1e-3), geo, shadows=_bbs(geo))
    assert fits[0] is not None and fits[1] is None  # 90 px is 5 px from the end: less than the margin


def test_a_band_its_trims_leave_too_small_gives_no_slope(monkeypatch):
    import cbctcal.detect.scatter as sc

    geo = _geometry(0.0)
    t = _view(geo, 1e-3, seed=3)
    rng = np.random.default_rng(4)
    spikes = rng.random(t.shape) < 0.1  # a tenth of the pixels far off: the trims take them out
    t = np.where(spikes, t + 0.5, t)
    monkeypatch.setattr(sc, "TRIMS", 1)  # one trim: the count is checked before it, and must be after it
    n = [f[2] for f in ring_slopes(t, geo, shadows=_bbs(geo))]  # the pixels left after the trim
    monkeypatch.setattr(sc, "MIN_BAND_PIXELS", int(max(n)) + 1)
    # enough before the trim (a tenth more), too few after: no slope, rather than one from too few
    assert all(f is None for f in ring_slopes(t, geo, shadows=_bbs(geo)))


def test_the_field_has_the_rings_slopes_and_no_edge():
    geo = _geometry(0.1)
    coefs = [np.array([1e-3, 2e-4, 0.0]), np.array([-1.2e-3, 0.0, 1e-4])]
    F = slope_field((256, 200), geo, coefs)
    assert abs(F[128, 100]) < 1e-12  # zero at the tube centre's image
    # the slope along the axis at each ring's centre is its first coefficient
    for wr, c in zip(geo.ring_w, coefs):
        p = lambda w: (geo.centre[0] + w * math.sin(0.1), geo.centre[1] + w * math.cos(0.1))  # noqa: E731
        (u1, v1), (u2, v2) = p(wr - 3), p(wr + 3)
        from scipy.ndimage import map_coordinates
        f1, f2 = map_coordinates(F, [[v1, v2], [u1, u2]], order=1)
        assert abs((f2 - f1) / 6 - c[0]) < 3e-5
    # C1: no step anywhere (the candidates' filter would see one)
    assert np.abs(np.diff(F, axis=0)).max() < 2e-3 and np.abs(np.diff(F, axis=1)).max() < 2e-3
    # constant beyond the tube's ends, along the axis
    assert abs(F[250, 100] - F[240, 100 + int(round(10 * math.tan(0.1)))]) < 2e-3


@pytest.mark.parametrize("kind", ["intensity", "line_integral"])
def test_the_corrected_frames_lose_the_slope(kind):
    geo = _geometry(0.0)
    t = _view(geo, 1.3e-3, curvature=0.0, noise=0.001, seed=5)
    fits = ring_slopes(t, geo, shadows=_bbs(geo))
    i0 = 3e4
    frame = t * i0 if kind == "intensity" else -np.log(t)
    corr = ScatterCorrectedFrames([frame], {0: (geo, [f[0] for f in fits])}, kind, i0)[0]
    back = corr / i0 if kind == "intensity" else np.exp(-corr)
    after = ring_slopes(back, geo, shadows=_bbs(geo))
    for f, g in zip(fits, after):
        assert abs(f[0][0] - 1.3e-3) < 5e-5 and abs(g[0][0]) < 5e-5
    other = ScatterCorrectedFrames([frame, frame], {0: (geo, [f[0] for f in fits])}, kind, i0)[1]
    np.testing.assert_array_equal(other, frame)  # a view without a field is passed on


def test_the_tube_is_found_about_the_rings():
    from cbctcal.detect.model import PhantomModel

    tube = TubeGeometry.of(PhantomModel.from_phantom(PH))
    assert tube is not None and len(tube.ring_ids) == 2
    np.testing.assert_allclose(sorted(tube.ring_centres[:, 1]), [-50.0, 50.0], atol=1e-9)
    assert tube.half_length == pytest.approx(75.0) and tube.radius == pytest.approx(60.0)
    bare = load_phantom("example-bblist")
    assert TubeGeometry.of(PhantomModel.from_phantom(bare)) is None or bare.tubes


def test_scatter_setting_is_checked():
    with pytest.raises(DetectError, match="scatter must be one of off, auto"):
        DetectSettings(scatter="on")
    e = ScatterEstimate(rings=[{"ring": 0, "slope": 1.3e-3, "sigma": 1e-6, "views": 40}], views=40, applied=True,
                        why="w")
    assert ScatterEstimate.from_fields(e.to_dict()) == e
    assert "ring 0 +13.000 +/- 0.010" in e.line() and "corrected" in e.line()
    assert "not measured" in ScatterEstimate(why="no tube").line()


@pytest.fixture(scope="module")
def small_scatter_scans(tmp_path_factory):
    """A 40-view scan (2 deg steps, 256^2 at 1.2 mm) through tests/flatpanel.py at I0 3e4, scatter-free
    and with SPR 0.4 (its field 30 px wide), imported with `--dark --flat`."""
    from tests.flatpanel import Panel, import_panel_scan, small_primaries

    work = tmp_path_factory.mktemp("scatterauto")
    prim, nominal, truth = small_primaries(work, PH)
    out = {"truth": truth}
    for name, spr in (("clean", 0.0), ("scatter", 0.4)):
        ps = import_panel_scan(work / name, iter(prim), Panel(i0=3e4, seed=1, spr=spr, scatter_sigma_px=30.0),
                               nominal, phantom_arg="cho24", geometry="flags")
        out[name] = ps.scan
    return out


def _ring_pull(det, truth):
    """The mean error along v of each ring's found BBs (px): the scatter's slope pulls the rings apart."""
    ring = PH.bb_labels[:, 0]
    found = det.status == BB_FOUND
    return np.array([np.nanmean(np.where(found & (ring == r)[None], det.uv[..., 1] - truth[..., 1], np.nan))
                     for r in (0, 1)])


@pytest.mark.slow
def test_detect_measures_the_slope_and_removes_it(small_scatter_scans):
    s = small_scatter_scans
    truth = s["truth"]
    clean_off, _ = detect_scan(s["clean"], settings=DetectSettings())
    clean, _ = detect_scan(s["clean"], settings=DetectSettings(scatter="auto"))
    est = clean.notes["scatter_estimated"]
    assert not est["applied"] and all(abs(r["slope"]) < max(3 * r["sigma"], SCATTER_FLOOR) for r in est["rings"])
    np.testing.assert_array_equal(clean.uv, clean_off.uv)  # nothing removed: the centres of scatter="off"
    assert "scatter_estimated" not in clean_off.notes
    off, _ = detect_scan(s["scatter"], settings=DetectSettings())
    on, _ = detect_scan(s["scatter"], settings=DetectSettings(scatter="auto"))
    est = on.notes["scatter_estimated"]
    assert est["applied"] and est["remeasured"] >= 35, est
    slopes = [r["slope"] for r in est["rings"]]
    assert slopes[0] * slopes[1] < 0 and min(abs(x) for x in slopes) > 10 * SCATTER_FLOOR  # the hump: opposite
    before, after, base = _ring_pull(off, truth), _ring_pull(on, truth), _ring_pull(clean_off, truth)
    assert abs(before[0] - before[1]) > 0.006  # the rings pulled apart along v ...
    assert abs((after[0] - after[1]) - (base[0] - base[1])) < 0.3 * abs(before[0] - before[1])  # ... no more


@pytest.mark.slow
def test_detect_cli_says_what_it_measured_and_did(small_scatter_scans, tmp_path):
    import json

    from click.testing import CliRunner

    from cbctcal.cli import main

    out = tmp_path / "bbs.h5"
    r = CliRunner().invoke(main, ["detect", str(small_scatter_scans["scatter"]), "--scatter", "auto", "-o", str(out)])
    assert r.exit_code == 0, r.output
    line = next(x for x in r.output.splitlines() if x.strip().startswith("scatter:"))
    assert "ring 0" in line and "ring 1" in line and "; corrected (" in line
    r = CliRunner().invoke(main, ["detect", str(small_scatter_scans["clean"]), "--scatter", "auto", "-o",
                                  str(tmp_path / "c.h5"), "--json"])
    assert r.exit_code == 0, r.output
    est = json.loads(r.output)["scatter_estimated"]
    assert not est["applied"] and len(est["rings"]) == 2 and est["views"] >= 35
    r = CliRunner().invoke(main, ["detect", str(small_scatter_scans["clean"]), "-o", str(tmp_path / "d.h5"), "--json"])
    assert "scatter_estimated" not in json.loads(r.output)  # off: nothing said, the file as before
