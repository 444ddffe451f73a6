"""The PSF's two forms (cbctcal.detect.psf.PSF_FORMS): a continuous Gaussian before the pixel's
aperture ("optical") and a discrete one on the pixel grid after it ("crosstalk"). Shadows are drawn
here independently of the model: a 15 x 15 sub-sampled sphere projection (close to the pixel's
continuous aperture), blurred on the fine grid before the pixels are formed, or blurred on the pixel
grid after (tests/flatpanel.py's discrete Gaussian), over a sloped background."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from cbctcal.detect.psf import PSF_FORMS, crosstalk_kernel, estimate_psf, fit_shadow
from tests.flatpanel import blur as pixel_grid_blur

A, R, SUB = 0.94, 3.0, 15
SLOPE = (0.01, 0.005)  # line integral per px (u, v)


def _image(centres, n: int, form: str, sigma: float) -> np.ndarray:
    """Line integrals of an ``n x n`` panel with BB shadows at ``centres``, the PSF ``sigma`` px of ``form``."""
    o = (np.arange(n * SUB) + 0.5) / SUB - 0.5  # fine sample positions, px
    U, V = np.meshgrid(o, o)
    li = SLOPE[0] * (U - n / 2) + SLOPE[1] * (V - n / 2)
    for cu, cv in centres:
        r2 = ((U - cu) ** 2 + (V - cv) ** 2) / R ** 2
        li = li + A * np.sqrt(np.clip(1 - r2, 0, None))
    t = np.exp(-li)
    if form == "optical" and sigma > 0:
        t = gaussian_filter(t, sigma * SUB, mode="nearest", truncate=5.0)
    t = t.reshape(n, SUB, n, SUB).mean(axis=(1, 3))
    if form == "crosstalk" and sigma > 0:
        t = pixel_grid_blur(t, sigma)
    return -np.log(t)


def _grid(n: int, step: int, rng) -> np.ndarray:
    k = np.arange(step, n - step + 1, step, dtype=float)
    c = np.stack(np.meshgrid(k, k), -1).reshape(-1, 2)
    return c + rng.uniform(0, 1, c.shape)  # every sub-pixel phase


def test_the_kernel_is_the_discrete_gaussian():
    for s in (0.3, 0.5, 1.0, 2.0):
        k = crosstalk_kernel(s)
        x = np.arange(len(k)) - len(k) // 2
        assert k.sum() == pytest.approx(1.0)
        assert np.allclose(k, k[::-1])
        assert np.sum(k * x ** 2) == pytest.approx(s * s, rel=1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("true_form", PSF_FORMS)
def test_the_data_decide_the_form_and_the_width(true_form):
    sigma = 0.5
    c = _grid(100, 20, np.random.default_rng(2))  # 16 shadows
    L = _image(c, 100, true_form, sigma)
    est = estimate_psf([L], [c + 0.05], [np.full(len(c), R)], i0_var=1 / 3e4)
    print(true_form, est)
    assert est.ok and est.form == true_form, est
    assert abs(est.sigma - sigma) < 0.05, est
    assert 0 < est.sigma_std < 0.01, est  # 16 shadows, all of them the choice's subset: the error is read
    # the other form does not fit: its chi-square is clearly worse (noise-free: only the model's error)
    assert est.form_ratio > 3, est


@pytest.mark.slow
@pytest.mark.parametrize("true_form", PSF_FORMS)
def test_the_right_form_removes_the_phase_bias_the_wrong_one_leaves(true_form):
    """Across sub-pixel phases the centre is right to 0.001 px with the true form; with the other form
    at its own best width the error reaches several thousandths of a pixel (phase and slope)."""
    c = 24 + np.stack([np.linspace(0, 0.875, 8), np.full(8, 0.3)], 1)
    errs = {}
    for form in PSF_FORMS:
        L_img = [_image([cc], 48, true_form, 0.5) for cc in c]
        est = estimate_psf(L_img, [cc[None] + 0.05 for cc in c], [np.array([R])] * len(c), i0_var=1 / 3e4,
                           forms=(form,))
        e = np.array([fit_shadow(L, cc[None] + 0.1, np.array([R]), i0_var=1 / 3e4, **est.fit_args).uv[0] - cc
                      for L, cc in zip(L_img, c)])
        errs[form] = np.abs(e).max()
    print(true_form, errs)
    other = [f for f in PSF_FORMS if f != true_form][0]
    assert errs[true_form] < 0.0012, errs
    assert errs[other] > 3 * errs[true_form], errs


@pytest.mark.slow
def test_a_sharp_panel_is_optical_and_not_resolved():
    """No blur: the forms are the same model (their chi-squares' ratio ~1); the PSF is reported as the
    optical form's, below the resolution."""
    c = _grid(75, 20, np.random.default_rng(3))  # 4 shadows
    est = estimate_psf([_image(c, 75, "optical", 0.0)], [c + 0.05], [np.full(len(c), R)], i0_var=1 / 3e4)
    print(est)
    assert est.ok and est.form == "optical" and est.sigma < 0.09, est


def test_an_unknown_form_is_refused():
    with pytest.raises(ValueError, match="unknown PSF form"):
        estimate_psf([np.zeros((40, 40))], [np.array([[20.0, 20.0]])], [np.array([3.0])], forms=("gaussian",))
    with pytest.raises(ValueError, match="unknown PSF form"):
        estimate_psf([np.zeros((40, 40))], [np.array([[20.0, 20.0]])], [np.array([3.0])], forms=())
