"""calibrate: every method against known truth (no image rendering: BB centres + Gaussian noise)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal.calib.common import FLAG_DEVIATES, FLAG_FILLED, FLAG_TOO_FEW, BAD_FLAGS
from cbctcal.camera.rule import CalibrationError
from cbctcal.calib.orbit import cramer_rao, physical_local, phys_difference
from cbctcal.calibrate import calibrate
from cbctcal.geometry import Detector, Orbit, circular_orbit, wrap_angle
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.camera.decompose import params_from_general_matrix_mm
from cbctcal.camera.jacobian import project_with_jacobian
from cbctcal.phantom import load_phantom

DET = Detector(512, 512, 0.8, 0.8)
PH = load_phantom("cho24")
X = PH.world_bbs()
LAB = PH.bb_labels


def scan(n=36, preset="linac", seed=1, noise=0.0, flex=None):
    nom = circular_orbit(n, DET)
    true = perturb_orbit(nom, flex or FlexModel.preset(preset), seed)
    rng = np.random.default_rng(seed + 100)
    uv = true.project(X) + rng.normal(0, noise, (n, len(X), 2)) if noise else true.project(X)
    sig = np.full(uv.shape[:2], noise if noise else 0.1)
    return nom, true, uv, sig


def param_err(a: Orbit, b: Orbit) -> np.ndarray:
    d = a.params - b.params
    d[:, [2, 5, 6]] = wrap_angle(d[:, [2, 5, 6]])
    return d


# -- geometry helpers ------------------------------------------------------------------------

def test_jacobian_matches_finite_differences():
    _, true, _, _ = scan(4, "carm")
    uv, j = project_with_jacobian(true.params, DET, X)
    assert np.allclose(uv, true.project(X), atol=1e-9)
    for k in range(9):
        h = 1e-6 if k not in (2, 5, 6) else 1e-8
        p1, p2 = true.params.copy(), true.params.copy()
        p1[:, k] += h
        p2[:, k] -= h
        fd = (Orbit(p1, DET).project(X) - Orbit(p2, DET).project(X)) / (2 * h)
        assert np.allclose(j[..., k], fd, rtol=1e-5, atol=1e-5 * np.abs(fd).max()), k


def test_compiled_projection_matches_reference():
    from cbctcal.camera.fastproj import detector_vector, view_residuals

    _, true, _, _ = scan(5, "carm")
    uv, j = project_with_jacobian(true.params, DET, X)
    obs = uv + 0.3
    w = np.linspace(0.5, 2.0, len(X))
    for i in range(5):
        r, jj, ok = view_residuals(true.params[i], X, obs[i], w, detector_vector(DET), True)
        assert ok
        assert np.allclose(r, ((uv[i] - obs[i]) * w[:, None]).ravel(), atol=1e-9)
        assert np.allclose(jj, (j[i] * w[:, None, None]).reshape(-1, 9), atol=1e-9)
    behind = true.params[0].copy()
    behind[0] = 10.0  # source inside the phantom: BBs behind it
    assert not view_residuals(behind, X, obs[0], w, detector_vector(DET), False)[2]


def test_general_matrix_projection_exact_for_model_matrices():
    _, true, _, _ = scan(8, "carm")
    m = true.matrices_mm() * np.array([1, -2.5, 7, -0.1, 3, 1, -1, 2])[:, None, None]
    assert np.allclose(param_err(Orbit(params_from_general_matrix_mm(m), DET), true), 0, atol=1e-8)


# -- exactness on noise-free data ------------------------------------------------------------

@pytest.mark.parametrize("method", ["cho", "dlt", "refine"])
@pytest.mark.parametrize("preset", ["linac", "carm"])
def test_noise_free_exact(method, preset):
    nom, true, uv, sig = scan(24, preset)
    r = calibrate(uv, sig, LAB, X, nom, method=method)
    e = np.abs(param_err(r.orbit, true))
    assert np.all((r.fits.flags & BAD_FLAGS) == 0)
    assert e[:, [0, 1, 3, 4, 7, 8]].max() < 1e-6  # mm
    assert np.degrees(e[:, [2, 5, 6]]).max() < 1e-6  # deg
    assert r.fits.rms_px.max() < 1e-6


def test_cho_with_missing_bbs_exact():
    nom, true, uv, sig = scan(6)
    uv = uv.copy()
    uv[0, [0, 1, 2, 3, 4, 5, 6], :] = np.nan  # ring 0 keeps 5, no opposite pair
    uv[1, [12, 14, 16, 18, 20, 22]] = np.nan  # ring 1 keeps 6, no opposite pair
    uv[2, [0, 3, 6, 13, 17, 19, 21, 24]] = np.nan  # 8 missing, marker gone
    r = calibrate(uv, sig, LAB, X, nom, method="cho")
    assert np.abs(param_err(r.orbit, true)[:3]).max() < 1e-6


def test_cho_linear_step_makes_the_closed_form_usable_under_noise():
    from cbctcal.calib.cho import cho_fit
    from cbctcal.calib.common import check_observations

    nom, true, uv, sig = scan(30, "linac", seed=9, noise=0.02)
    obs = check_observations(uv, sig, LAB, X, nom)
    e_pure = np.abs(param_err(Orbit(cho_fit(obs, n_linear=0)[0], DET), true))
    e_lin = np.abs(param_err(Orbit(cho_fit(obs)[0], DET), true))
    # the projective closed form alone puts SID/SDD off by tens to hundreds of mm at 0.02 px
    assert np.median(e_pure[:, 1]) > 20
    # with the linear step the closed form is within a few mm (a DLT-like start for refine)
    assert np.median(e_lin[:, 1]) < 5 and np.median(e_lin[:, 0]) < 3
    assert np.degrees(np.median(e_lin[:, [2, 5, 6]], 0)).max() < 0.2


# -- noise: refine vs cho/dlt, standard errors ----------------------------------------------

@pytest.fixture(scope="module")
def noisy():
    nom, true, uv, sig = scan(120, "linac", seed=3, noise=0.1)
    res = {m: calibrate(uv, sig, LAB, X, nom, method=m, truth_orbit=true) for m in ("dlt", "refine", "smooth")}
    return nom, true, uv, sig, res


def test_refine_starts_from_cho_without_fallback(noisy):
    from cbctcal.calib.common import FLAG_FALLBACK

    r = noisy[4]["refine"]
    assert r.details.refine_starts["cho"] == 120
    assert not np.any(r.fits.flags & FLAG_FALLBACK)


def test_refine_falls_back_when_cho_fails():
    from cbctcal.calib.common import FLAG_FALLBACK

    nom, true, uv, sig = scan(6, noise=0.05, seed=11)
    uv = uv.copy()
    uv[2, [0, 1, 2, 3, 4, 5, 6, 7]] = np.nan  # ring 0 keeps 4: no conic, Cho is undefined
    r = calibrate(uv, sig, LAB, X, nom, method="refine", min_per_ring=4)
    assert r.fits.flags[2] & FLAG_FALLBACK and not r.fits.flags[2] & BAD_FLAGS
    assert r.details.refine_starts["cho"] == 5
    z = param_err(r.orbit, true)[2] / r.fits.std[2]  # a real estimate, within its stated error
    assert np.abs(z).max() < 4 and r.fits.rms_px[2] < 0.1


def test_refine_beats_dlt_and_reaches_cramer_rao(noisy):
    nom, true, uv, sig, res = noisy
    ref, dlt = res["refine"].accuracy.to_dict(), res["dlt"].accuracy.to_dict()
    assert ref["reprojection_px"]["rms"] <= dlt["reprojection_px"]["rms"]
    crb = cramer_rao(true, X, 0.1, nom)
    for k, bound in crb.items():
        assert ref[k]["rms"] < 1.3 * bound, (k, ref[k]["rms"], bound)  # 120 views: sampling ~ +/-7 %
    assert ref["eta"]["rms"] < 0.02 and ref["detector_u"]["rms"] < 0.25


def test_refine_standard_errors_are_consistent(noisy):
    nom, true, uv, sig, res = noisy
    r = res["refine"]
    z = param_err(r.orbit, true) / r.fits.std
    sd = z.std(0)
    assert np.all((sd > 0.75) & (sd < 1.3)), sd
    assert np.all(np.abs(z.mean(0)) < 0.35)
    # chi-square of the 9-vector with the full covariance, averaged over views ~ 9
    cov = r.fits.corr * r.fits.std[:, :, None] * r.fits.std[:, None, :]
    d = param_err(r.orbit, true)
    chi = np.einsum("ni,nij,nj->n", d, np.linalg.inv(cov), d)
    assert 7.0 < chi.mean() < 11.5
    # reduced chi2 of the residuals ~ 1
    assert 0.8 < np.median(r.fits.chi2 / r.fits.dof) < 1.2


def test_smooth_beats_refine_on_along_beam_and_tilts(noisy):
    _, _, _, _, res = noisy
    sm, ref = res["smooth"].accuracy.to_dict(), res["refine"].accuracy.to_dict()
    for k in ("source_w", "detector_w", "theta", "phi"):
        assert sm[k]["rms"] * 3 < ref[k]["rms"], (k, sm[k]["rms"], ref[k]["rms"])
    assert sm["reprojection_px"]["rms"] < ref["reprojection_px"]["rms"]
    assert 1 <= res["smooth"].details.smooth["order"] <= 6


def test_smooth_keeps_a_step():
    flex = FlexModel.preset("linac")
    nom, true0, _, _ = scan(120, flex=flex, seed=3)
    # 1 mm step of the panel along u from gantry 180 deg on
    p = true0.params.copy()
    p[60:, 3] += 1.0
    true = Orbit(p, DET)
    rng = np.random.default_rng(5)
    uv = true.project(X) + rng.normal(0, 0.1, (120, len(X), 2))
    sig = np.full(uv.shape[:2], 0.1)
    ref = calibrate(uv, sig, LAB, X, nom, method="refine", truth_orbit=true)
    sm = calibrate(uv, sig, LAB, X, nom, method="smooth", truth_orbit=true)
    assert 60 in sm.details.smooth["steps_at_views"]
    assert sm.accuracy.reprojection_px.rms <= ref.accuracy.reprojection_px.rms
    assert sm.accuracy.error("detector_u").rms <= ref.accuracy.error("detector_u").rms


def test_smooth_keeps_a_deviating_view():
    nom, true0, _, _ = scan(120, seed=3)
    p = true0.params.copy()
    p[40, 4] += 2.0  # one view's panel 2 mm off along v
    true = Orbit(p, DET)
    rng = np.random.default_rng(6)
    uv = true.project(X) + rng.normal(0, 0.1, (120, len(X), 2))
    sm = calibrate(uv, np.full(uv.shape[:2], 0.1), LAB, X, nom, method="smooth")
    assert sm.fits.flags[40] & FLAG_DEVIATES
    # the panel's physical position at that view is kept (RTK's offset alone trades off with the tilt)
    e = phys_difference(physical_local(sm.orbit, nom), physical_local(true, nom))
    assert abs(e[40, 4]) < 0.5


# -- single BB ------------------------------------------------------------------------------

def test_single_bb_recovers_pure_detector_shifts():
    nom = circular_orbit(30, DET)
    p = nom.params.copy()
    rng = np.random.default_rng(2)
    p[:, 3] += rng.normal(0, 2, 30)
    p[:, 4] += rng.normal(0, 2, 30)
    true = Orbit(p, DET)
    r = calibrate(true.project(X), None, LAB, X, nom, method="single-bb")
    assert r.details.bb == 24  # the marker is nearest the isocentre
    assert np.abs(r.orbit.params - p).max() < 1e-9
    r2 = calibrate(true.project(X), None, LAB, X, nom, method="single-bb", bb=3)
    assert np.abs(r2.orbit.params - p).max() < 1e-9


# -- missing BBs and bad input --------------------------------------------------------------

def test_missing_bbs_and_unusable_views():
    nom, true, uv, sig = scan(36, noise=0.1, seed=4)
    uv = uv.copy()
    uv[5, [0, 2, 4, 6, 13, 15, 17, 24]] = np.nan  # 8 missing, >= 5 per ring: still calibrates
    uv[9, :11] = np.nan  # ring 0 has 1 left: cannot
    uv[13, 12:22] = np.nan  # ring 1 has 2 left, ring 0 whole (a ring seen edge-on): measured
    r = calibrate(uv, sig, LAB, X, nom, method="refine")
    assert not r.fits.flags[13] & BAD_FLAGS and np.all(np.isfinite(r.fits.std[13]))
    assert np.median(r.fits.std[13] / np.nanmedian(r.fits.std, 0)) > 1.05
    assert not r.fits.flags[5] & BAD_FLAGS
    assert np.all(np.isfinite(r.fits.std[5]))
    assert np.median(r.fits.std[5] / np.nanmedian(r.fits.std, 0)) > 1.05  # its larger uncertainty is stated
    assert r.fits.flags[9] & FLAG_TOO_FEW and r.fits.flags[9] & FLAG_FILLED
    e = phys_difference(physical_local(r.orbit, nom), physical_local(true, nom))
    assert np.abs(e[9, 3:5]).max() < 1.0  # filled from neighbours: panel within 1 mm


def test_any_pattern_of_up_to_8_missing_bbs_calibrates():
    from cbctcal.calib.common import FLAG_FALLBACK

    n = 40
    nom, true, uv, sig = scan(n, "carm", noise=0.02, seed=13)
    uv = uv.copy()
    rng = np.random.default_rng(3)
    rings = [np.flatnonzero(LAB[:, 0] == r) for r in (0, 1)]
    for i in range(n):  # random patterns of 8 missing ring BBs, >= 5 left in each ring
        k0 = rng.integers(0, 8)
        drop = list(rng.choice(rings[0], min(k0, 7), replace=False))
        drop += list(rng.choice(rings[1], min(8 - len(drop), 7), replace=False))
        uv[i, drop] = np.nan
    r = calibrate(uv, sig, LAB, X, nom, method="refine")
    assert not np.any(r.fits.flags & BAD_FLAGS)
    assert not np.any(r.fits.flags & FLAG_FALLBACK)  # Cho's closed form copes with every pattern
    z = param_err(r.orbit, true) / r.fits.std
    assert np.abs(z).max() < 5 and 0.6 < z.std() < 1.4


def test_degenerate_phantom_and_collapsed_view():
    nom, true, uv, sig = scan(6)
    flat = X.copy()
    flat[:, 1] = 0.0  # both rings in one plane (and on top of each other)
    with pytest.raises(CalibrationError, match="coplanar"):
        calibrate(uv, sig, LAB, flat, nom)
    bad = uv.copy()
    bad[2] = 250.0  # every BB of view 2 at one pixel: no geometry, not a confident result
    r = calibrate(bad, sig, LAB, X, nom)
    assert r.fits.flags[2] & BAD_FLAGS
    assert np.sum((r.fits.flags & BAD_FLAGS) != 0) == 1
    with pytest.raises(CalibrationError, match="no view could be calibrated"):
        calibrate(np.full_like(uv, 250.0), sig, LAB, X, nom)


@pytest.mark.parametrize("bad", ["all_nan", "too_few", "sigma_nan", "shape", "method"])
def test_bad_input_is_a_clear_error(bad):
    nom, true, uv, sig = scan(6)
    kw = {}
    if bad == "all_nan":
        uv = np.full_like(uv, np.nan)
    elif bad == "too_few":
        uv = uv.copy()
        uv[:, 3:] = np.nan
    elif bad == "sigma_nan":
        sig = sig.copy()
        sig[2, 3] = np.nan
    elif bad == "shape":
        uv = uv[:, :10]
    elif bad == "method":
        kw["method"] = "magic"
    with pytest.raises(CalibrationError) as e:
        calibrate(uv, sig, LAB, X, nom, **kw)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("method", ["refine", "smooth", "cho", "dlt"])
def test_progress_is_reported_per_view(method):
    nom, true, uv, sig = scan(12, noise=0.05, seed=12)
    ticks = []
    calibrate(uv, sig, LAB, X, nom, method=method, progress=ticks.append)
    assert sum(ticks) == 12


def test_garbage_views_are_flagged_not_trusted():
    nom, true, uv, sig = scan(24, noise=0.1, seed=7)
    uv = uv.copy()
    uv[3] = np.random.default_rng(0).uniform(0, 512, uv[3].shape)  # garbage view
    r = calibrate(uv, sig, LAB, X, nom)
    assert r.fits.flags[3] & BAD_FLAGS
    assert np.sum((r.fits.flags & BAD_FLAGS) != 0) == 1


# -- file round trip and CLI ----------------------------------------------------------------

def read_orbit_of(path):
    import h5py

    from cbctcal.io import read_orbit

    with h5py.File(path, "r") as f:
        return read_orbit(f["geometry"])


def _bbs_file(tmp_path, n=24):
    from cbctcal.io import ScanInfo, Truth, write_bbs
    from cbctcal.measured import BBDetections

    nom, true, uv, sig = scan(n, noise=0.05, seed=8)
    sig = np.full(sig.shape, 0.05)
    det = BBDetections(uv, sig, np.zeros(sig.shape, int), LAB, np.ones(n, bool), "marker")
    info = ScanInfo(tmp_path / "scan.h5", "intensity", 1e5, nom, PH, Truth(true, true.project(X)), {}, {})
    p = tmp_path / "bbs.h5"
    write_bbs(p, det, info, command="test")
    return p, true


def test_cli_calibrate_writes_a_readable_flexmap(tmp_path):
    from cbctcal.cli import main
    from cbctcal.io import read_flexmap

    p, true = _bbs_file(tmp_path)
    out = tmp_path / "flex.h5"
    r = CliRunner().invoke(main, ["calibrate", str(p), "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output
    head = json.loads(r.output)
    assert head["method"] == "refine" and head["views_good"] == 24
    assert head["vs_truth"]["reprojection_px"] < 0.1
    assert head["subpixel_bias"] == {"applied": False}  # Gaussian noise: no phase bias to remove
    fm = read_flexmap(out)
    assert fm.details.subpixel_bias.applied is False and fm.details.subpixel_bias.rounds
    assert fm.method == "refine" and len(fm.orbit) == 24
    e = phys_difference(physical_local(fm.orbit, fm.nominal), physical_local(true, fm.nominal))
    assert np.abs(e[:, [0, 1, 3, 4]]).max() < 1.0  # transverse source/panel positions, mm
    assert np.allclose(fm.orbit.matrices(), read_orbit_of(out).matrices())
    assert np.all(np.isfinite(fm.std)) and fm.flags.shape == (24,)
    # refuses to overwrite, and a wrong kind of file is a one-line error
    r = CliRunner().invoke(main, ["calibrate", str(p), "-o", str(out)])
    assert r.exit_code == 2 and "exists" in r.output
    r = CliRunner().invoke(main, ["calibrate", str(out), "-o", str(tmp_path / "x.h5")])
    assert r.exit_code == 2 and "cbctcal-flexmap" in r.output
    # --force replaces it (a new file, written atomically), and the same input gives the same calibration
    inode = out.stat().st_ino
    r = CliRunner().invoke(main, ["calibrate", str(p), "-o", str(out), "--force", "--json"])
    assert r.exit_code == 0, r.output
    assert out.stat().st_ino != inode
    assert json.loads(r.output)["vs_truth"] == head["vs_truth"]
    np.testing.assert_array_equal(read_flexmap(out).orbit.params, fm.orbit.params)


def test_calibration_runs_numpys_blas_on_one_thread_and_restores_it(monkeypatch):
    """calibrate limits numpy's BLAS to one thread (threadpoolctl), only while it runs."""
    import os

    import threadpoolctl

    from cbctcal.calib import common

    libdir = os.path.realpath(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs"))

    def numpy_blas_threads():
        return [i["num_threads"] for i in threadpoolctl.threadpool_info()
                if i["user_api"] == "blas" and os.path.realpath(i["filepath"]).startswith(libdir)]

    before = numpy_blas_threads()
    if not before:
        pytest.skip("numpy's BLAS is not one threadpoolctl knows (nothing to limit)")
    with threadpoolctl.threadpool_limits(limits=2, user_api="blas"):
        assert numpy_blas_threads() == [2] * len(before)
        seen = []
        real = common.check_observations

        def spy(*a, **kw):
            seen.append(numpy_blas_threads())
            return real(*a, **kw)

        import cbctcal.calibrate as cal

        monkeypatch.setattr(cal, "check_observations", spy)
        nom, _, uv, sig = scan(n=12)
        calibrate(uv, sig, LAB, X, nom, method="dlt")
        assert seen == [[1] * len(before)]
        assert numpy_blas_threads() == [2] * len(before)


def test_headline_is_typed_and_its_dict_keeps_the_printed_order():
    from cbctcal.calibrate import Headline

    nom, true, uv, sig = scan(n=24, noise=0.05)
    r = calibrate(uv, sig, LAB, X, nom, truth_orbit=true)
    h = r.headline()
    assert isinstance(h, Headline) and h.views == 24 and h.views_good == 24 and h.phantom_refinement is None
    assert h.method_details == {"refine_starts": r.details.refine_starts}
    d = h.to_dict()
    assert list(d) == ["method", "views", "views_good", "views_flagged", "complete", "views_filled", "filled_views",
                       "largest_gap_deg", "residual_rms_px", "residual_max_px", "mean_sid_mm", "mean_sdd_mm",
                       "isocentre_mm", "rotation_axis_direction", "refine_starts", "flag_counts", "subpixel_bias",
                       "vs_truth"]
    assert d["vs_truth"]["reprojection_px"] == r.accuracy.reprojection_px.rms and d["filled_views"] == "none"
    json.dumps(d)  # what `calibrate --json` prints
    s = calibrate(uv, sig, LAB, X, nom, method="single-bb").headline().to_dict()
    assert list(s)[-3:] == ["rotation_axis_direction", "bb", "flag_counts"] and "vs_truth" not in s
