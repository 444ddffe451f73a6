"""Sub-pixel phase-bias self-calibration (calib/phase.py): an injected S-curve is measured and removed,
data without one are left alone, and on rendered images the corrected centres are closer to the truth."""

from __future__ import annotations

import numpy as np
import pytest

from cbctcal.calib.phase import PhaseBias
from cbctcal.calibrate import calibrate
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.phantom import load_phantom

DET = Detector(512, 512, 0.8, 0.8)
PH = load_phantom("cho24")
X = PH.world_bbs()
LAB = PH.bb_labels


def scan(a=0.0, n=72, noise=0.005, seed=3):
    """True centres + ``a sin(2 pi phase)`` (phase of the true centre, both coordinates) + Gaussian noise."""
    nom = circular_orbit(n, DET)
    true = perturb_orbit(nom, FlexModel.preset("linac"), seed)
    t = true.project(X)
    rng = np.random.default_rng(seed)
    uv = t + a * np.sin(2 * np.pi * (t - np.round(t))) + rng.normal(0, noise, t.shape)
    return nom, true, t, uv, np.full(uv.shape[:2], np.hypot(noise, a / np.sqrt(2)))


def test_an_injected_s_curve_is_measured_and_removed():
    a = 0.01
    nom, true, t, uv, sig = scan(a)
    on = calibrate(uv, sig, LAB, X, nom, truth_orbit=true)
    off = calibrate(uv, sig, LAB, X, nom, truth_orbit=true, subpixel_bias=False)
    d = on.details.subpixel_bias
    assert d.applied
    coef = np.array(d.coef_px["ring_bbs"])  # (coordinate, harmonic)
    assert np.all(np.abs(coef[:, 0] / a - 1) < 0.05)  # the first harmonic, both coordinates
    assert np.all(np.abs(coef[:, 1]) < 0.1 * a)  # no second harmonic was put in
    # the corrected centres are at the noise, and the geometry follows
    model = PhaseBias.from_report(d)
    e_on = (uv - model.bias(uv, LAB) - t)[:, :24]
    assert np.sqrt(np.mean(e_on ** 2)) < 1.15 * 0.005
    # (the noise falls from 0.0087 to 0.005 px; the along-beam and phi errors fall less, since the
    # S-curve of a BB sweeping across pixels is smooth over views and partly looks like geometry)
    for c in ("source_u", "source_v", "eta", "theta", "reprojection_px"):
        assert on.accuracy.error(c).rms < 0.75 * off.accuracy.error(c).rms, c
    for c in ("source_w", "detector_w", "phi"):
        assert on.accuracy.error(c).rms < 0.95 * off.accuracy.error(c).rms, c
    # the sigmas lose the variance that was removed (here a / sqrt(2) of the stated 0.0087 px)
    assert d.sigma_median_after_px < 0.7 * d.sigma_median_before_px
    assert d.sigma_median_after_px >= 0.5 * d.sigma_median_before_px


def test_data_without_the_bias_are_left_alone():
    nom, true, t, uv, sig = scan(0.0)
    on = calibrate(uv, sig, LAB, X, nom)
    off = calibrate(uv, sig, LAB, X, nom, subpixel_bias=False)
    assert not on.details.subpixel_bias.applied
    np.testing.assert_array_equal(on.orbit.params, off.orbit.params)
    np.testing.assert_array_equal(on.fits.std, off.fits.std)


@pytest.mark.parametrize("method", ["cho", "dlt", "single-bb"])
def test_closed_forms_do_not_touch_the_centres(method):
    nom, true, t, uv, sig = scan(0.01, n=12)
    r = calibrate(uv, sig, LAB, X, nom, method=method)
    assert r.details.subpixel_bias is None


@pytest.mark.slow
def test_rendered_scan_centres_move_toward_the_truth():
    """The bundled sample scan (36 views of 320^2, rendered, Poisson noise at I0 1e5): detect, then
    calibrate; the measured bias brings the detected centres closer to the exact projections."""
    from pathlib import Path

    from cbctcal.detect import detect_scan

    det, info = detect_scan(Path(__file__).resolve().parents[1] / "sample_data" / "scan_small.h5")
    ph = info.phantom
    r = calibrate(det.uv, det.sigma, det.labels, ph.world_bbs(), info.nominal, view_ok=det.view_ok, phantom=ph,
                  truth_orbit=info.truth.orbit)
    d = r.details.subpixel_bias
    assert d.applied
    model = PhaseBias.from_report(d)
    f = np.all(np.isfinite(det.uv), -1)
    before = np.sqrt(np.mean((det.uv - info.truth.bb_uv)[f] ** 2))
    after = np.sqrt(np.mean((det.uv - model.bias(det.uv, det.labels) - info.truth.bb_uv)[f] ** 2))
    assert after < 0.85 * before
