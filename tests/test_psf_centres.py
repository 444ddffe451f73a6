"""Centres that model the panel (``DetectSettings(centres="model")``, cbctcal.detect.psf): the PSF
estimate, the fitted centres' bias against the simulator's truth, honest errors, defects, the CLI."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.ndimage import gaussian_filter

from cbctcal.cli import main
from cbctcal.detect import DetectSettings, PhantomModel, detect_projections
from cbctcal.detect.matrices import radii_from_P
from cbctcal.detect.psf import estimate_psf, fit_shadow, shadow_profile
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel
from cbctcal.io import iter_projections, read_bbs, read_scan_info
from cbctcal.measured import BB_FOUND
from cbctcal.phantom import load_phantom
from cbctcal.simulate import SimulationSettings, simulate_scan

DEFAULT = Detector(512, 512, 0.8, 0.8)


@pytest.fixture(scope="module")
def clean_scan(tmp_path_factory):
    """12 views of cho24, noise-free, unblurred intensities (blur, gradient and noise added here)."""
    p = tmp_path_factory.mktemp("psf") / "scan.h5"
    simulate_scan(p, load_phantom("cho24"), circular_orbit(12, DEFAULT), FlexModel.preset("linac"),
                  SimulationSettings(i0=1e5, noise=False, seed=3))
    info = read_scan_info(p)
    I = np.concatenate([b for _, b in iter_projections(p, 16)]).astype(float)
    return p, info, I


def _panel(I, sigma, gradient=True, i0=None, seed=0):
    """The panel: a sloped line-integral field (the phantom's body, heel) before the Gaussian blur of
    the intensities, then Poisson noise at ``i0`` photons (None: none)."""
    vv, uu = np.mgrid[0:I.shape[1], 0:I.shape[2]]
    g = np.exp(-(0.0004 * (uu - 256) + 0.0003 * (vv - 256))) if gradient else 1.0
    out = np.stack([gaussian_filter(x * g, sigma, mode="nearest") if sigma > 0 else x * g for x in I])
    if i0 is not None:
        out = np.random.default_rng(seed).poisson(out * (i0 / 1e5)) * (1e5 / i0)
    return out.astype(np.float32)


def _detect(info, I, mode, defects=None):
    s = DetectSettings(centres=mode)
    return detect_projections([(0, I)], info.nominal, info.phantom, info.kind, info.i0, s, defects=defects)


def _bias(det, truth):
    f = det.status == BB_FOUND
    e = (det.uv - truth)[f]
    return e.mean(0), e, det.sigma[f]


def test_profile_matches_a_brute_force_convolution():
    from scipy.signal import fftconvolve

    A, R, s = 0.94, 2.0, 0.8
    x = np.linspace(-8, 8, 641)
    X, Y = np.meshgrid(x, x)
    f = 1 - np.exp(-A * np.sqrt(np.clip(1 - (X ** 2 + Y ** 2) / R ** 2, 0, None)))
    g = np.exp(-0.5 * x ** 2 / s ** 2)
    g /= g.sum()
    b = fftconvolve(fftconvolve(f, g[None], mode="same"), g[:, None], mode="same")
    rho = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    ref = b[320, 320 + np.round(rho / (x[1] - x[0])).astype(int)]
    assert np.allclose(shadow_profile(rho, A, R, s), ref, atol=2e-4)
    D, Dr, DA, DR = shadow_profile(rho[1:], A, R, s, True)
    e = 1e-6
    assert np.allclose(Dr, (shadow_profile(rho[1:] + e, A, R, s) - shadow_profile(rho[1:] - e, A, R, s)) / 2 / e, atol=1e-7)
    assert np.allclose(DR, (shadow_profile(rho[1:], A, R + e, s) - shadow_profile(rho[1:], A, R - e, s)) / 2 / e, atol=1e-7)


def _psf_of(info, I, det, forms=("optical", "crosstalk")):
    model = PhantomModel.from_phantom(info.phantom)
    L = -np.log(np.maximum(I, 0.5) / info.i0)
    f = det.status == BB_FOUND
    rs = [radii_from_P(det.view_matrix[i], model.world, model.diameters) for i in range(len(L))]
    cs = [np.where(f[i][:, None], det.uv[i], np.nan) for i in range(len(L))]
    return estimate_psf(list(L), cs, rs, i0_var=1 / info.i0, max_shadows=60, forms=forms)


@pytest.mark.slow
@pytest.mark.parametrize("sigma", [0.7, 1.0])
def test_psf_estimate_recovers_a_known_blur(clean_scan, sigma):
    """The optical form's search (one form: the width alone). This simulator averages the *line
    integrals* of a BB's sub-rays, not their intensities, so neither form is exact on its shadows (the
    two forms' chi-squares differ by 5-30 % noise-free, and the crosstalk form reads 0.81 px for this
    0.7 px pixel-grid blur); tests/test_psf_forms.py checks the choice of form on shadows whose aperture
    integrates the light."""
    _, info, I = clean_scan
    Ib = _panel(I, sigma, gradient=False)
    det = _detect(info, Ib, "centroid")
    est = _psf_of(info, Ib, det, forms=("optical",))
    print(sigma, est)
    assert est.ok and est.n_shadows >= 10
    assert abs(est.sigma - sigma) < 0.1 * sigma, est
    assert 0 < est.sigma_std < 0.05


@pytest.mark.slow
def test_model_centres_remove_the_bias_on_a_blurred_sloped_panel(clean_scan):
    _, info, I = clean_scan
    Ib = _panel(I, 0.8)
    truth = info.truth.bb_uv
    res = {}
    for mode in ("centroid", "model"):
        det = _detect(info, Ib, mode)
        m, e, _ = _bias(det, truth)
        res[mode] = (m, np.sqrt((e ** 2).mean(0)), len(e))
    print("bias / rms / n", res)
    assert res["model"][2] >= 0.95 * res["centroid"][2]
    assert np.all(np.abs(res["model"][0]) < 0.003), res
    # per BB the model is better than the centroid (the RMS over the BBs, bias and scatter together)
    assert np.all(res["model"][1] < 0.9 * res["centroid"][1]), res
    assert np.all(res["model"][1] < 0.008), res


@pytest.mark.slow
def test_model_errors_are_honest_on_a_noisy_scan(clean_scan):
    _, info, I = clean_scan
    Ib = _panel(I, 0.8, i0=3e4, seed=5)
    det = detect_projections([(0, Ib)], info.nominal, info.phantom, info.kind, 3e4, DetectSettings(centres="model"))
    assert det.notes["centres"]["fitted"] > 200
    _, e, s = _bias(det, info.truth.bb_uv)
    z = np.sqrt(np.mean((e / s[:, None]) ** 2, 0))
    print("z rms", z, "psf", det.notes["centres"]["psf"])
    assert np.all((z > 0.8) & (z < 1.25)), z
    assert abs(det.notes["centres"]["psf"]["sigma_px"] - 0.8) < 0.08


def test_defect_pixels_across_a_shadow_do_not_bias_it():
    """A synthetic shadow (the model itself, blurred), a defective column through it with wrong values:
    zero weight leaves the centre where it is."""
    n = 31
    vv, uu = np.mgrid[0:n, 0:n].astype(float)
    c = np.array([15.3, 14.8])
    s = np.sqrt(0.8 ** 2 + 1 / 12)
    L = 0.2 + 0.01 * (uu - 15) - np.log(1 - shadow_profile(np.hypot(uu - c[0], vv - c[1]), 0.94, 2.0, s))
    defects = np.zeros((n, n), bool)
    defects[:, 16] = True
    bad = L.copy()
    bad[defects] = 3.0  # a dead column (no interpolation at all)
    ok = fit_shadow(bad, np.array([[15.0, 15.0]]), np.array([2.0]), 0.8, i0_var=1e-5, defects=defects,
                    blurred_background=False)
    assert ok.ok and np.all(np.abs(ok.uv[0] - c) < 1e-3), ok.uv
    wrong = fit_shadow(bad, np.array([[15.0, 15.0]]), np.array([2.0]), 0.8, i0_var=1e-5, blurred_background=False)
    assert not wrong.ok or np.max(np.abs(wrong.uv[0] - c)) > 0.05


def test_settings_refuse_an_unknown_mode():
    from cbctcal.detect.settings import CENTRE_MODES, DetectError

    assert CENTRE_MODES == ("centroid", "model") and DetectSettings().centres == "centroid"
    with pytest.raises(DetectError):
        DetectSettings(centres="gauss")


@pytest.mark.slow
def test_cli_detect_centres_model_end_to_end(tmp_path):
    p = tmp_path / "blur.h5"
    simulate_scan(p, load_phantom("cho24"), circular_orbit(12, DEFAULT), FlexModel.preset("linac"),
                  SimulationSettings(i0=1e5, seed=2, blur_sigma_px=0.8))
    out = tmp_path / "bbs.h5"
    r = CliRunner().invoke(main, ["detect", str(p), "-o", str(out), "--centres", "model"])
    assert r.exit_code == 0, r.output
    det = read_bbs(out)[0] if isinstance(read_bbs(out), tuple) else read_bbs(out)
    notes = det.notes if hasattr(det, "notes") else det.detections.notes
    assert notes["settings"]["centres"] == "model"
    assert notes["centres"]["mode"] == "model" and notes["centres"]["fitted"] > 100
    assert abs(notes["centres"]["psf"]["sigma_px"] - 0.8) < 0.1
    from cbctcal.detect.files import summarise

    js = summarise(read_bbs(out).detections).to_dict()  # what --json prints of the summary
    assert js["centres_model"]["fitted"] == notes["centres"]["fitted"]
    assert js["centres_model"]["psf"]["form"] == notes["centres"]["psf"]["form"] in ("optical", "crosstalk")
    # the output says which PSF was read, in what form, and how many BBs were fitted
    line = [x for x in r.output.splitlines() if "centres: model" in x]
    assert len(line) == 1 and f"{notes['centres']['psf']['sigma_px']:.3f}" in line[0], r.output
    assert f"{notes['centres']['fitted']} fitted" in line[0]
    r = CliRunner().invoke(main, ["detect", str(p), "-o", str(out), "--centres", "blob", "--force"])
    assert r.exit_code != 0
