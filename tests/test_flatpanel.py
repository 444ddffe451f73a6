"""tests/flatpanel.py, the flat panel's artefacts (docs/PANEL.md): each model does what it says.

Fast (no itk): the panel on synthetic transmissions, numpy's dark/flat correction, and
``cbctcal import --dark --flat`` with flag geometry. The itk-rtk render through the panel is one
slow test, skipped where itk-rtk is not importable.
"""

from __future__ import annotations

import numpy as np
import pytest

from cbctcal.geometry import Detector, circular_orbit
from cbctcal.io import iter_projections, read_scan_info

from .flatpanel import (FlatPanel, Panel, correct, discrete_gaussian_kernel, import_options, import_panel_scan,
                        wide_blur)

SHAPE = (64, 96)


def disc(shape=SHAPE, r=18.0, t=0.7, centre=None):
    """Transmission ``t`` inside a disc of ``r`` px, 1 outside."""
    rows, cols = shape
    cy, cx = centre if centre is not None else (rows / 2, cols / 2)
    yy, xx = np.mgrid[:rows, :cols]
    return np.where(np.hypot(yy + 0.5 - cy, xx + 0.5 - cx) < r, t, 1.0)


def frames_of(fp: FlatPanel, scenes) -> np.ndarray:
    return np.stack(list(fp.scan(scenes))).astype(float)


def test_ideal_panel_is_poisson_at_i0():
    fp = FlatPanel(Panel(i0=1e4), SHAPE)
    f = frames_of(fp, [np.ones(SHAPE)] * 8)
    assert abs(f.mean() / 1e4 - 1) < 2e-3
    assert abs(f.std() / 100.0 - 1) < 0.05  # sqrt(I0)
    assert f.dtype == float and fp.dead.sum() == 0 and len(fp.hot) == 0


def test_gain_map_rms_and_banding():
    fp = FlatPanel(Panel(gain_rms=0.03), (256, 256))
    assert abs(fp.gain.std() / fp.gain.mean() - 0.03) < 0.002
    fp = FlatPanel(Panel(banding_rms=0.02), (256, 256))
    assert np.allclose(fp.gain, fp.gain[:1])  # the same in every row: column banding
    assert abs(fp.gain[0].std() - 0.02) < 0.004
    # what the flats show: (flat - dark) / its median has the gain's rms
    fp = FlatPanel(Panel(i0=3e4, gain_rms=0.03, dark_level=100.0, dark_rms=10.0, noise_rms=5.0), (128, 128))
    ff = fp.flats().astype(float).mean(0) - fp.darks().astype(float).mean(0)
    assert abs((ff / np.median(ff)).std() - 0.03) < 0.003


def test_heel_and_bowtie_profiles():
    fp = FlatPanel(Panel(heel=0.1), SHAPE)
    assert np.allclose(fp.beam[:, -1] - fp.beam[:, 0], 0.1 * (1 - 1 / SHAPE[1]))  # linear, 10 % end to end
    fp = FlatPanel(Panel(heel=0.1, heel_axis="v"), SHAPE)
    assert np.allclose(fp.beam, fp.beam[:, :1]) and fp.beam[-1, 0] > fp.beam[0, 0]
    fp = FlatPanel(Panel(bowtie=1.0), SHAPE)
    edge = fp.beam[0, 0]
    assert np.isclose(edge, np.exp(-1.0 * ((0.5 - SHAPE[1] / 2) / (SHAPE[1] / 2)) ** 2))
    assert fp.beam.max() > 0.99 and np.allclose(fp.beam, fp.beam[::-1, ::-1])  # symmetric across u


def test_dead_lines_and_hot_pixels():
    p = Panel(i0=1e4, dead_cols=3, dead_rows=2, hot_pixels=20, dark_level=100.0, noise_rms=5.0, seed=4)
    fp = FlatPanel(p, SHAPE)
    assert len(fp.dead_cols) == 3 and len(fp.dead_rows) == 2 and len(fp.hot) == 20
    dark, flat = fp.darks().astype(float).mean(0), fp.flats().astype(float).mean(0)
    assert np.all(flat[fp.dead] <= dark[fp.dead])  # dead: flat <= dark (import sets them to I0)
    assert np.all(flat[~fp.dead] > dark[~fp.dead] + 5000)
    # the same seed draws the same defects; given positions are kept
    assert np.array_equal(FlatPanel(p, SHAPE).dead_cols, fp.dead_cols)
    g = FlatPanel(Panel(dead_cols=(5, 7), dead_rows=(9,), hot_pixels=((1, 2), (3, 4))), SHAPE)
    assert g.dead_cols.tolist() == [5, 7] and g.dead_rows.tolist() == [9] and g.hot.tolist() == [[1, 2], [3, 4]]
    # hot pixels: a large offset in the darks, flickering from frame to frame
    d = fp.darks().astype(float)
    h = tuple(fp.hot.T)
    on = ~fp.dead[h]
    assert np.all(d.mean(0)[h][on] > 100 + 0.8 * p.hot_level[0])
    rel = d.std(0)[h][on] / fp.hot_offset[on]
    assert 0.05 < np.median(rel) < 0.15  # hot_flicker 0.1
    # corrected, a dead line reads I0 (no attenuation)
    c = correct(frames_of(fp, [disc()]), fp.darks(), fp.flats())
    i0 = np.median(flat - dark)
    assert np.allclose(c[0][fp.dead], i0)


def test_dark_flat_correction_removes_gain():
    """A frame with no phantom, corrected with the darks and flats, is I0 with the gain removed."""
    p = Panel(i0=3e4, gain_rms=0.03, banding_rms=0.01, heel=0.1, dark_level=100.0, dark_rms=10.0, noise_rms=5.0,
              n_flat=32, seed=2)
    fp = FlatPanel(p, (128, 128))
    raw = frames_of(fp, [np.ones((128, 128))])[0]
    dark, flats = fp.darks(), fp.flats()
    assert (raw - dark.mean(0)).std() / (raw - dark.mean(0)).mean() > 0.035  # gain + heel + banding
    c = correct(raw[None], dark, flats)[0]
    i0 = np.median(flats.astype(float).mean(0) - dark.astype(float).mean(0))
    assert abs(c.mean() / i0 - 1) < 2e-3
    # what is left is noise: Poisson of this frame and of the flats' mean (at the pixel's I0 B g)
    expect = np.sqrt(np.mean(1 / (p.i0 * fp.beam)) * (1 + 1 / p.n_flat))
    assert abs((c / i0).std() / expect - 1) < 0.1


def test_fir_lag_carries_a_of_the_previous_frame():
    a, i0 = 0.03, 5e4
    seq = [np.ones(SHAPE)] * 4 + [np.zeros(SHAPE)] * 3
    f = frames_of(FlatPanel(Panel(i0=i0, poisson=False, lag=a), SHAPE), seq)
    assert np.allclose(f[0], i0)  # steady state before the scan
    assert np.allclose(f[4], a * i0, atol=0.5)  # the first dark frame after the bright ones: a of it
    assert np.allclose(f[5], 0, atol=0.5)
    f = frames_of(FlatPanel(Panel(i0=i0, poisson=False, lag=a, lag_model="iir"), SHAPE), seq)
    assert np.allclose(f[4], a * i0, atol=0.5)
    assert np.allclose(f[5], a * a * i0, atol=0.5)  # the tail
    with pytest.raises(ValueError):
        FlatPanel(Panel(lag=a, lag_model="odd"), SHAPE)


def test_lag_conserves_charge_and_moves_a_shadow():
    a = 0.05
    seq = [disc(centre=(32, 20 + 4 * k)) for k in range(8)]
    f0 = frames_of(FlatPanel(Panel(i0=5e4, poisson=False), SHAPE), seq)
    f1 = frames_of(FlatPanel(Panel(i0=5e4, poisson=False, lag=a), SHAPE), seq)
    k = 5
    assert np.allclose(f1[k], (1 - a) * f0[k] + a * f0[k - 1], atol=0.5)
    assert abs(f1.sum() / f0.sum() - 1) < 1e-3


@pytest.mark.parametrize("sigma", [0.5, 1.0, 2.0])
def test_blur_edge_has_the_stated_sigma(sigma):
    """The corrected profile across an edge (a step at a pixel boundary) is the step through the
    PSF: its first difference is the kernel, whose standard deviation is ``sigma``."""
    prim = np.ones(SHAPE)
    prim[:, 48:] = 0.25
    fp = FlatPanel(Panel(i0=5e4, poisson=False, blur_px=sigma), SHAPE)
    c = correct(frames_of(fp, [prim]), fp.darks(), fp.flats(), i0=5e4)[0] / 5e4
    prof = c[32]
    d = -np.diff(prof) / 0.75
    assert abs(d.sum() - 1) < 1e-3
    x = np.arange(len(d))
    m = (d * x).sum()
    s = np.sqrt((d * (x - m) ** 2).sum())
    assert abs(m - 47) < 0.01 and abs(s / sigma - 1) < 0.02
    k = discrete_gaussian_kernel(sigma)
    r = (len(k) - 1) // 2
    assert abs(np.sqrt((k * np.arange(-r, r + 1) ** 2).sum()) - sigma) < 1e-5


def test_tube_fluctuation_rms():
    p = Panel(i0=5e4, tube_rms=0.02, n_flat=200, seed=5)
    fp = FlatPanel(p, (8, 8))
    f = frames_of(fp, [np.ones((8, 8))] * 400)
    m = f.mean(axis=(1, 2)) / 5e4
    assert abs(m.std() / 0.02 - 1) < 0.12
    assert np.allclose(m, fp.tube, atol=2e-3)  # the recorded factors
    fl = fp.flats().astype(float).mean(axis=(1, 2)) / 5e4  # the flats: their own draws
    assert abs(fl.std() / 0.02 - 1) < 0.2 and not np.allclose(fl[:10], m[:10])


@pytest.mark.parametrize("spr", [0.3, 0.5])
def test_scatter_spr_under_the_body(spr):
    prim = disc((128, 128), r=40, t=0.6)
    fp = FlatPanel(Panel(i0=4e4, poisson=False, spr=spr, bowtie=0.5, heel=0.1, scatter_sigma_px=40.0), (128, 128))
    c = correct(frames_of(fp, [prim]), fp.darks(), fp.flats(), i0=4e4)[0] / 4e4
    body = (1 - prim) >= 0.05
    s = c - prim  # the scatter, seen through the flat field: S / B
    assert abs(np.mean(s[body] / prim[body]) / spr - 1) < 2e-3
    assert s.min() > 0 and len(fp.scatter_k) == 1
    # low frequency: no edge of the disc in it
    assert np.abs(np.diff(s, axis=1)).max() < 0.02 * s.max()
    assert np.allclose(frames_of(fp, [np.ones((128, 128))]), 4e4 * fp.beam, atol=0.5)  # nothing in the beam: none


def test_wide_blur_is_a_gaussian_of_sigma():
    a = np.zeros((256, 256))
    a[128, 128] = 1.0
    b = wide_blur(a, 24.0)
    yy, xx = np.mgrid[:256, :256]
    w = b / b.sum()
    s = np.sqrt((w * (xx - (w * xx).sum()) ** 2).sum())
    assert abs(s / 24.0 - 1) < 0.05


def test_counts_are_uint16_and_clipped():
    fp = FlatPanel(Panel(i0=1e5, gain_rms=0.03), SHAPE)
    f = next(fp.scan([np.ones(SHAPE)]))
    assert f.dtype == np.uint16 and f.max() == 65535
    assert fp.darks().dtype == np.uint16 and fp.flats().shape == (16, *SHAPE)


def test_same_seed_same_frames():
    p = Panel(gain_rms=0.03, hot_pixels=5, tube_rms=0.02, noise_rms=5.0, lag=0.03, seed=9)
    a = frames_of(FlatPanel(p, SHAPE), [disc()] * 3)
    b = frames_of(FlatPanel(p, SHAPE), [disc()] * 3)
    c = frames_of(FlatPanel(p.with_(seed=10), SHAPE), [disc()] * 3)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def _scan_frames(path) -> np.ndarray:
    return np.concatenate([b for _, b in iter_projections(path)]).astype(float)


def test_cbctcal_import_dark_flat(tmp_path):
    """The TIFFs through ``cbctcal import --dark --flat`` (flag geometry, no itk): the scan holds
    ``(raw - dark) / (flat - dark) * I0`` with I0 = median(flat - dark), as numpy's :func:`correct`."""
    det = Detector(SHAPE[1], SHAPE[0], 1.6, 1.6)
    nominal = circular_orbit(4, det)
    p = Panel(i0=2e4, gain_rms=0.03, banding_rms=0.01, heel=0.1, dark_level=100.0, dark_rms=10.0, noise_rms=5.0)
    prims = [disc(centre=(32, 40 + 4 * k)) for k in range(4)]
    ps = import_panel_scan(tmp_path, prims, p, nominal, phantom_arg="cho24", geometry="flags")
    info = read_scan_info(ps.scan)
    got = _scan_frames(ps.scan)
    import tifffile

    fr, dk, fl = (tifffile.imread(x) for x in (ps.frames, ps.dark, ps.flat))
    want = correct(fr, dk, fl)
    i0 = np.median(fl.astype(float).mean(0) - dk.astype(float).mean(0))
    assert info.kind == "intensity" and abs(info.i0 / i0 - 1) < 1e-3
    ok = np.ones(SHAPE, bool) if getattr(info, "defects", None) is None else ~info.defects
    assert np.allclose(got[:, ok], want[:, ok], rtol=1e-3, atol=1.0)
    assert np.allclose(info.nominal.params, nominal.params, atol=1e-6)
    # the gain is gone: the open field is flat to the noise; the disc's transmission is kept
    out = np.stack(prims) == 1.0
    assert np.std(got[out & ok[None]] / i0) < 0.015
    assert abs(np.median(got[(np.stack(prims) < 1) & ok[None]] / i0) - 0.7) < 0.01


@pytest.mark.skipif("--lag" not in import_options(), reason="cbctcal import has no --lag yet")
def test_cbctcal_import_lag_undoes_fir_lag(tmp_path):
    """Noise-free fir lag, imported with ``--lag a``: the frames as without lag (after the first few)."""
    det = Detector(SHAPE[1], SHAPE[0], 1.6, 1.6)
    nominal = circular_orbit(6, det)
    prims = [disc(centre=(32, 30 + 6 * k)) for k in range(6)]
    base = Panel(i0=2e4, poisson=False, dark_level=100.0)
    ref = _scan_frames(import_panel_scan(tmp_path / "ref", prims, base, nominal, phantom_arg="cho24",
                                         geometry="flags").scan)
    lagged = base.with_(lag=0.05)
    raw = _scan_frames(import_panel_scan(tmp_path / "raw", prims, lagged, nominal, phantom_arg="cho24",
                                         geometry="flags").scan)
    fixed = _scan_frames(import_panel_scan(tmp_path / "fix", prims, lagged, nominal, phantom_arg="cho24",
                                           geometry="flags", lag_correct=True).scan)
    assert np.abs(raw[2:] - ref[2:]).max() > 100  # the lag is there
    assert np.abs(fixed[2:] - ref[2:]).max() < 0.02 * np.abs(raw[2:] - ref[2:]).max()


# ---------------------------------------------------------------------------------------------
# itk-rtk through the panel (slow)
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def rtk_ok():
    try:
        from .rtk_render import rtk_modules

        rtk_modules()
    except ImportError as e:  # itk-rtk missing: only these tests are skipped
        pytest.skip(f"itk-rtk is not importable: {e}")
    return True


@pytest.mark.slow
def test_rtk_render_through_panel_and_import(tmp_path, rtk_ok):
    from cbctcal.flex import FlexModel, perturb_orbit
    from cbctcal.phantom import load_phantom

    from .flatpanel import render_panel_scan, render_primary
    from .rtk_render import read_truth, render_settings

    det = Detector(160, 160, 1.6, 1.6)
    nominal = circular_orbit(3, det)
    true = perturb_orbit(nominal, FlexModel.preset("linac"), 1)
    ph = load_phantom("cho24")
    prim = np.stack(list(render_primary(true, ph, rays=1)))
    assert prim.shape == (3, 160, 160) and 0.05 < prim.min() < 0.5 and prim.max() == 1.0
    p = Panel(i0=2e4, gain_rms=0.03, dark_level=100.0, noise_rms=5.0, dead_cols=(40,), lag=0.03, spr=0.3)
    ps = render_panel_scan(tmp_path, true, nominal, ph, p, primaries=prim)
    tr = read_truth(ps.scan)
    assert np.allclose(tr.bb_uv, true.project(ph.world_bbs()))
    s = render_settings(ps.scan)
    assert s["panel"]["lag"] == 0.03 and s["dead_cols"] == [40] and len(s["tube"]) == 3
    info = read_scan_info(ps.scan)
    assert np.allclose(info.nominal.params, nominal.params, atol=1e-6)
    got = _scan_frames(ps.scan) / info.i0
    ok = np.ones(prim.shape[1:], bool) if getattr(info, "defects", None) is None else ~info.defects
    ok[:, 40] = False
    # the transmission with the scatter on top: SPR 0.3 under the body (through noise and 3 % lag)
    body = ((1 - prim) >= p.body_threshold) & ok[None]
    assert abs(np.mean((got[body] - prim[body]) / prim[body]) - 0.3) < 0.03
    far = (prim == 1.0) & ok[None]
    assert np.all(np.median(got - prim, axis=(1, 2)) > 0)  # scatter reaches the open field too
    assert abs(np.percentile(got[far], 1) - 1) < 0.1
