"""cbctcal compare with uncertainty (issue 23): the drift's standard errors, verdicts pass / drift /
inconclusive, the JSON and the table.

The end-to-end tests use cbctcal's own simulator (36 views of 256^2 at 1.6 mm: small enough to be
quick, noisy enough at I0 1e4 that the old fixed-tolerance verdict was DRIFT on noise alone): four
scans, ~5 s on an idle core, so not marked slow)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal.calib.common import FLAG_NAMES
from cbctcal.calibrate import calibrate
from cbctcal.cli import main
from cbctcal.compare import DEFAULT_TOL_MM, DriftDetails, compare_flexmaps, compare_orbits, covariances
from cbctcal.geometry import ANGLE_PARAMS, PARAM_NAMES, Detector, Orbit, circular_orbit, transform_orbit
from cbctcal.flex import FlexModel
from cbctcal.io import FlexmapFile, write_flexmap
from cbctcal.phantom import Pose, load_phantom

DET = Detector(256, 256, 1.6, 1.6)
POSE = Pose((1.5, -2.0, 3.0), (0.4, 0.0, -0.3))


def _machine(shift_u: float = 0.0) -> FlexModel:
    """The linac flexmap without its jitter (every scan the same geometry), the panel moved by ``shift_u`` mm."""
    base = FlexModel.preset("linac")
    fm = FlexModel({k: type(c)(**{**c.to_dict(), "jitter": 0.0}) for k, c in base.channels.items()})
    return fm.set("detector_u", offset=fm.channels["detector_u"].offset + shift_u) if shift_u else fm


def _scan_flexmap(path, tmp, flex, i0, seed, method="refine"):
    from cbctcal.detect import detect_scan
    from cbctcal.simulate import SimulationSettings, simulate_scan

    s = tmp / f"scan{seed}.h5"
    simulate_scan(s, load_phantom("cho24").with_pose(POSE), circular_orbit(36, DET), flex,
                  SimulationSettings(i0=i0, seed=seed))
    d, info = detect_scan(s, phantom=load_phantom("cho24"))
    ph = load_phantom("cho24")
    r = calibrate(d.uv, d.sigma, d.labels, ph.world_bbs(), info.nominal, method=method, view_ok=d.view_ok, phantom=ph)
    fm = FlexmapFile(orbit=r.orbit, nominal=r.nominal, method=method, std=r.fits.std, corr=r.fits.corr,
                     rms_px=r.fits.rms_px, max_px=r.fits.max_px, chi2=r.fits.chi2, n_bbs=r.fits.n_bbs,
                     flags=r.fits.flags, flag_names=FLAG_NAMES, summary=r.summary, phantom=ph)
    write_flexmap(path, fm, command="test")
    return path


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cmpu")
    return {"low_a": _scan_flexmap(tmp / "low_a.h5", tmp, _machine(), 1e4, 11),
            "low_b": _scan_flexmap(tmp / "low_b.h5", tmp, _machine(), 1e4, 12),
            "base": _scan_flexmap(tmp / "base.h5", tmp, _machine(), 1e5, 13),
            "slip": _scan_flexmap(tmp / "slip.h5", tmp, _machine(1.6 * DEFAULT_TOL_MM), 1e5, 14)}


def _check(s, name):
    return next(c for c in s["checks"] if c["name"] == name)


def test_noise_alone_is_never_drift(scans):
    """(a) Two scans of one machine at low dose: the smoothed differences exceed the tolerance (the
    old verdict was DRIFT), but within their errors: PASS or INCONCLUSIVE, never DRIFT; exit 1 with
    the one line that says why and what to do."""
    c = compare_flexmaps(scans["low_a"], scans["low_b"])
    s = c.summary
    old_drift = [ch.name for ch in s.checks if ch.decides_verdict and ch.name != "reprojection_shift"
                 and ch.value > ch.tolerance]
    assert old_drift, "the pair should have read as drift without its errors"
    assert s.verdict in ("pass", "inconclusive") and s.failed == []
    for ch in s.checks:
        if ch.name in old_drift:
            assert ch.details.verdict == "inconclusive" and ch.details.lower <= ch.tolerance < ch.details.upper
    r = CliRunner().invoke(main, ["compare", str(scans["low_a"]), str(scans["low_b"])], terminal_width=200)
    assert r.exit_code == (0 if s.verdict == "pass" else 1), r.output
    if s.verdict == "inconclusive":
        line = [ln for ln in r.output.splitlines() if ln.strip().startswith("inconclusive:")]
        assert len(line) == 1 and "is too large to judge a tolerance of" in line[0]
        assert "more dose" in line[0] and "--method smooth" in line[0] and "more views" in line[0]
        assert "verdict: INCONCLUSIVE" in r.output and "+/-" in r.output


def test_panel_slip_of_1_6_tolerances_is_drift_on_detector_u(scans):
    """(b) A 0.8 mm (1.6 x tolerance) panel shift is DRIFT naming detector_u, and no other quantity."""
    r = CliRunner().invoke(main, ["compare", str(scans["base"]), str(scans["slip"]), "--json"])
    assert r.exit_code == 1, r.output
    s = json.loads(r.output)
    assert s["verdict"] == "drift" and "detector_u" in s["failed"]
    assert set(s["failed"]) - {"reprojection_shift"} == {"detector_u"}
    du = _check(s, "detector_u")
    assert du["value"] == pytest.approx(0.8, abs=0.15) and du["lower"] > du["tolerance"]
    assert 0 < du["error"] < 0.1


def test_json_carries_value_error_and_class(scans):
    """(c) The JSON: every check's value, error and bounds, its class; the summary's class, the looks
    and the z it is corrected for."""
    r = CliRunner().invoke(main, ["compare", str(scans["low_a"]), str(scans["low_b"]), "--json"])
    s = json.loads(r.output)
    assert s["verdict"] in ("pass", "drift", "inconclusive") and r.exit_code == (0 if s["verdict"] == "pass" else 1)
    assert s["passed"] is (s["verdict"] == "pass")
    conf = s["confidence"]
    assert conf["level"] == 0.99 and conf["correction"] == "Sidak" and conf["looks"] > 36 and conf["z"] > 3
    for ch in s["checks"]:
        if "verdict" in ch:
            assert ch["verdict"] in ("pass", "drift", "inconclusive") and ch["error"] >= 0
            assert ch["lower"] <= ch["value"] + 1e-12 and ch["upper"] >= ch["value"] - 1e-12
            assert ch["passed"] is (ch["verdict"] == "pass")
    assert s["inconclusive"] == [ch["name"] for ch in s["checks"] if ch["gating"] and ch.get("verdict") == "inconclusive"]
    assert (s["inconclusive_reason"] is not None) == (s["verdict"] == "inconclusive")


# ---- fast: the propagation itself -----------------------------------------------------------

def _noisy(nominal: Orbit, sd: np.ndarray, rng) -> Orbit:
    return Orbit(nominal.params + rng.normal(0.0, 1.0, nominal.params.shape) * sd, nominal.detector)


def test_propagated_errors_match_monte_carlo():
    """Independent Gaussian noise of known covariance on each view's 9 parameters: the stated error
    of the smoothed drift is the scatter of the smoothed drift over realisations (within 25 %)."""
    rng = np.random.default_rng(3)
    nom = circular_orbit(72, DET)
    sd = np.array([2e-5 if n in ANGLE_PARAMS else 0.02 for n in PARAM_NAMES])
    cov = np.tile(np.diag(sd ** 2), (72, 1, 1))
    vals, errs = [], []
    for _ in range(30):
        c = compare_orbits(_noisy(nom, sd, rng), nom, _noisy(nom, sd, rng), nom, base_cov=cov, tonight_cov=cov,
                           align=False)
        vals.append(np.stack([c.smoothed[n] for n in ("detector_u", "source_v", "theta")]))
        errs.append(np.stack([c.smoothed_err[n] for n in ("detector_u", "source_v", "theta")]))
    mc = np.std(np.array(vals), axis=0).mean(1)
    stated = np.mean(np.array(errs), axis=0).mean(1)
    np.testing.assert_allclose(stated / mc, 1.0, atol=0.25)


def test_errors_through_the_source_frame_and_of_the_orbit_mean_match_monte_carlo():
    """With the alignment on, the parts are compared in the frame fitted to the source positions:
    that frame's own noise reaches every view (all of them alike), and the orbit mean, which the
    per-view smoothing alone would average down as if independent, carries it. The stated errors of
    the smoothed drift and of its orbit mean equal the scatter over realisations (within 25 %); a
    placement of the phantom (a rigid motion of tonight's orbit) changes no quantity."""
    rng = np.random.default_rng(5)
    nom = circular_orbit(72, DET)
    sd = np.array([2e-5 if n in ANGLE_PARAMS else 0.02 for n in PARAM_NAMES])
    cov = np.tile(np.diag(sd ** 2), (72, 1, 1))
    names = ("detector_u", "detector_v", "theta", "phi")
    rot = np.array([[np.cos(0.01), -np.sin(0.01), 0], [np.sin(0.01), np.cos(0.01), 0], [0, 0, 1]])
    vals, errs, means, mean_errs = [], [], [], []
    for _ in range(40):
        t = transform_orbit(_noisy(nom, sd, rng), rot, np.array([1.0, -2.0, 0.5]))  # placed elsewhere
        c = compare_orbits(_noisy(nom, sd, rng), nom, t, nom, base_cov=cov, tonight_cov=cov)
        assert c.summary.alignment.parts is not None
        by = {ch.name: ch for ch in c.summary.checks}
        vals.append([c.smoothed[n] for n in names])
        errs.append([c.smoothed_err[n] for n in names])
        means.append([by[n].details.orbit_mean for n in names])
        mean_errs.append([by[n].details.orbit_mean_error for n in names])
    np.testing.assert_allclose(np.mean(errs, 0).mean(1) / np.std(vals, 0).mean(1), 1.0, atol=0.25)
    np.testing.assert_allclose(np.mean(mean_errs, 0) / np.std(means, 0), 1.0, atol=0.3)
    # the placement is taken out: the means scatter about zero, within a few of their errors
    assert np.all(np.abs(np.mean(means, 0)) < 4 * np.mean(mean_errs, 0) / np.sqrt(40) + 1e-9)


def test_a_constant_panel_offset_is_drift_of_the_panel_and_the_orbit_mean_decides():
    """A constant axial shift of the panel moves every projection alike: the image alignment would
    take most of it for the phantom's placement. In the source orbit's frame it stays on the panel,
    whole; the per-view errors are too large to show 0.8 mm against 0.5 mm, the orbit mean is not."""
    rng = np.random.default_rng(6)
    nom = circular_orbit(72, DET)
    sd = np.array([2e-5 if n in ANGLE_PARAMS else 0.1 for n in PARAM_NAMES])
    cov = np.tile(np.diag(sd ** 2), (72, 1, 1))
    slipped = nom.params.copy()
    slipped[:, PARAM_NAMES.index("proj_offset_y")] += 0.8  # the panel 0.8 mm along the axis
    c = compare_orbits(_noisy(nom, sd, rng), nom, _noisy(Orbit(slipped, DET), sd, rng), nom, base_cov=cov,
                       tonight_cov=cov)
    by = {ch.name: ch for ch in c.summary.checks}
    assert c.summary.verdict == "drift" and set(c.summary.failed) == {"detector_v"}
    assert by["detector_v"].details.decided_by == "orbit mean"
    assert abs(by["detector_v"].details.orbit_mean) == pytest.approx(0.8, abs=0.1)
    assert abs(by["source_v"].details.orbit_mean) < 0.1


def test_correlated_views_are_not_averaged_down_and_no_errors_keep_old_verdict():
    nom = circular_orbit(72, DET)
    sd = np.array([2e-5 if n in ANGLE_PARAMS else 0.02 for n in PARAM_NAMES])
    cov = np.tile(np.diag(sd ** 2), (72, 1, 1))
    other = Orbit(nom.params + 1e-9, nom.detector)  # another calibration (one twice has no noise: below)
    a = compare_orbits(nom, nom, other, nom, base_cov=cov, tonight_cov=cov)
    b = compare_orbits(nom, nom, other, nom, base_cov=cov, tonight_cov=cov, base_correlated=True,
                       tonight_correlated=True)
    ea, eb = a.smoothed_err["detector_u"], b.smoothed_err["detector_u"]
    assert np.all(eb > 1.5 * ea)  # a 15 deg window holds 3 views: sqrt(3) less where independent
    # noise-free orbits, no covariances: zero errors, the verdict the values give (as before issue 23)
    c = compare_orbits(nom, nom, other, nom)
    assert c.summary.verdict == "pass" and all(ch.details.error < 1e-6 for ch in c.summary.checks
                                               if isinstance(ch.details, DriftDetails))
    # one calibration compared with itself: the errors cancel, whatever the covariances say
    d = compare_orbits(nom, nom, nom, nom, base_cov=cov * 1e6, tonight_cov=cov * 1e6)
    assert d.summary.verdict == "pass" and all(ch.details.error < 1e-9 for ch in d.summary.checks
                                               if isinstance(ch.details, DriftDetails))
    assert covariances(None, None) is None
