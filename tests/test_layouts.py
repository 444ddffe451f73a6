"""Calibration of any BB layout: the view rule (camera.rule.view_rule) and the DLT start for
phantoms without two rings (the helix example-bblist, the scattered-BB phantom scatter18), against
known truth (BB centres projected by the true orbit, plus Gaussian noise)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal.calib.common import BAD_FLAGS, FLAG_FALLBACK, FLAG_FILLED, FLAG_TOO_FEW
from cbctcal.camera.rule import CalibrationError, ViewRule, view_rule
from cbctcal.calib.orbit import cramer_rao
from cbctcal.calibrate import calibrate
from cbctcal.geometry import Detector, Orbit, circular_orbit, wrap_angle
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.phantom import load_phantom, phantom_from_dict

DET = Detector(512, 512, 0.8, 0.8)
LAYOUTS = ("example-bblist", "scatter18")


def scan(name, n=24, preset="carm", seed=2, noise=0.0):
    ph = load_phantom(name)
    x = ph.world_bbs()
    nom = circular_orbit(n, DET)
    true = perturb_orbit(nom, FlexModel.preset(preset), seed)
    uv = true.project(x)
    if noise:
        uv = uv + np.random.default_rng(seed + 5).normal(0, noise, uv.shape)
    sig = np.full(uv.shape[:2], noise if noise else 0.1)
    return ph, nom, true, uv, sig


def param_err(a: Orbit, b: Orbit) -> np.ndarray:
    d = a.params - b.params
    d[:, [2, 5, 6]] = wrap_angle(d[:, [2, 5, 6]])
    return d


# -- the view rule ------------------------------------------------------------------------------

def test_view_rule_follows_the_layout():
    cho = load_phantom("cho24")
    r = view_rule(cho.bb_labels, cho.world_bbs())
    assert (r.min_total, r.min_per_ring, r.rings) == (9, 4, (0, 1))  # today's two-ring rule
    for name in LAYOUTS:
        ph = load_phantom(name)
        r = view_rule(ph.bb_labels, ph.world_bbs())
        assert (r.min_total, r.min_per_ring, r.rings) == (7, 0, ())
    # the same BBs with every label in ring 0: no rings, so the general rule
    flat_lab = np.c_[np.zeros(cho.n_bbs, int), np.arange(cho.n_bbs)]
    assert view_rule(flat_lab, cho.world_bbs()).rings == ()
    assert view_rule(cho.bb_labels, cho.world_bbs(), min_total=12, min_per_ring=5) == ViewRule(12, 5, (0, 1))
    with pytest.raises(CalibrationError, match="at least 6"):
        view_rule(cho.bb_labels, cho.world_bbs(), min_total=5)


def test_two_ring_rule_decides_both_ways():
    ph = load_phantom("cho24")
    lab = ph.bb_labels
    r = view_rule(lab, ph.world_bbs())
    found = np.zeros((4, ph.n_bbs), bool)
    found[0, [0, 1, 2, 3, 12, 13, 14, 15, 24]] = True  # 4 + 4 + marker = 9
    found[1, [0, 1, 2, 12, 13, 14, 15, 16, 17, 24]] = True  # 10 BBs but ring 0 holds 3
    found[2, [0, 1, 2, 3, 12, 13, 14, 15]] = True  # 4 per ring, 8 in all
    found[3] = True
    assert r.usable(found, lab).tolist() == [True, False, False, True]
    assert r.usable(found[0], lab) is True and r.usable(found[1], lab) is False
    assert r.why_not(found[0], lab) == "" and r.why_not(found[3], lab) == ""
    assert r.why_not(found[1], lab) == ("too few BBs (10 found, need 9; per ring [3, 6], need 4 (or 10 in one "
                                        "and 2 in the other))")
    assert r.why_not(found[2], lab) == "too few BBs (8 found, need 9; per ring [4, 4], need 4)"


def test_general_rule_decides_both_ways():
    ph = load_phantom("example-bblist")
    lab, x = ph.bb_labels, ph.world_bbs()
    r = view_rule(lab, x)
    found = np.ones((3, ph.n_bbs), bool)
    found[1, [2, 5]] = False  # two merged: 7 left
    found[2, [2, 5, 7]] = False  # three: 6 left
    assert r.usable(found, lab).tolist() == [True, True, False]
    assert r.why_not(found[2], lab) == "too few BBs (6 found, need 7)"
    # enough BBs, but all in one plane: cho24's ring 0 labelled as a plain list
    cho = load_phantom("cho24")
    lab0 = np.c_[np.zeros(cho.n_bbs, int), np.arange(cho.n_bbs)]
    g = view_rule(lab0, cho.world_bbs())
    ring0 = np.arange(cho.n_bbs) < 12
    assert not g.usable(ring0, lab0) and "in one plane" in g.why_not(ring0, lab0)
    ring0[12] = True  # one BB of the other ring lifts the plane
    assert g.usable(ring0, lab0) and g.why_not(ring0, lab0) == ""


def test_observations_use_the_rule_and_say_why_not():
    ph, nom, true, uv, sig = scan("example-bblist", n=8, noise=0.02)
    full = calibrate(uv, sig, ph.bb_labels, ph.world_bbs(), nom, subpixel_bias=False)
    uv = uv.copy()
    uv[1, [2, 5]] = np.nan  # merged: 7 left, still calibrated
    uv[3, [0, 2, 5]] = np.nan  # 6 left: too few, filled from neighbours
    r = calibrate(uv, sig, ph.bb_labels, ph.world_bbs(), nom, subpixel_bias=False)
    assert r.fits.flags[3] & FLAG_TOO_FEW and r.fits.flags[3] & FLAG_FILLED
    assert np.sum((r.fits.flags & BAD_FLAGS) != 0) == 1
    # the view with 7 BBs is measured, within its (larger) standard errors
    assert not r.fits.flags[1] & BAD_FLAGS and r.fits.n_bbs[1] == 7
    assert np.all(np.abs(param_err(r.orbit, true)[1] / r.fits.std[1]) < 4)
    assert np.all(r.fits.std[1] > full.fits.std[1])
    uv[:, :3] = np.nan
    with pytest.raises(CalibrationError) as e:
        calibrate(uv, sig, ph.bb_labels, ph.world_bbs(), nom)
    msg = str(e.value)
    assert "need >= 7 BBs in all" in msg and "too few BBs (6 found, need 7)" in msg and "\n" not in msg


def _tiny(points):
    return phantom_from_dict({"schema": "cbctcal-phantom", "schema_version": 1, "name": "tiny", "kind": "bb-list",
                              "bbs": [{"position": list(map(float, p)), "diameter": 2.0} for p in points]})


@pytest.mark.parametrize("case", ["five_coplanar", "eight_coplanar", "six"])
def test_a_too_small_layout_is_refused(case):
    nom = circular_orbit(4, DET)
    a = np.radians(np.arange(8) * 45.0 + 10)
    if case == "five_coplanar":
        pts = np.c_[40 * np.sin(a[:5]), np.zeros(5), 40 * np.cos(a[:5])]
    elif case == "eight_coplanar":
        pts = np.c_[40 * np.sin(a), np.zeros(8), 40 * np.cos(a)]
    else:  # off one plane but one BB short of the general rule
        pts = np.c_[40 * np.sin(a[:6]), np.linspace(-50, 50, 6), 40 * np.cos(a[:6])]
    ph = _tiny(pts)
    uv = nom.project(ph.world_bbs())
    with pytest.raises(CalibrationError) as e:
        calibrate(uv, None, ph.bb_labels, ph.world_bbs(), nom)
    msg = str(e.value)
    want = {"five_coplanar": "has 5 BBs; a view's 9 parameters need at least 6 off one plane",
            "eight_coplanar": "coplanar or collinear", "six": "has 6 BBs but a view needs >= 7 BBs in all"}[case]
    assert want in msg and "\n" not in msg


# -- calibration from the DLT start -------------------------------------------------------------

@pytest.mark.parametrize("method", ["dlt", "refine"])
@pytest.mark.parametrize("name", LAYOUTS)
def test_noise_free_exact(name, method):
    ph, nom, true, uv, sig = scan(name, n=12)
    r = calibrate(uv, sig, ph.bb_labels, ph.world_bbs(), nom, method=method)
    assert np.all((r.fits.flags & BAD_FLAGS) == 0)
    e = np.abs(param_err(r.orbit, true))
    assert e[:, [0, 1, 3, 4, 7, 8]].max() < 1e-6  # mm
    assert np.degrees(e[:, [2, 5, 6]]).max() < 1e-6  # deg
    if method == "refine":
        assert r.details.refine_starts == {"cho": 0, "dlt": 12, "nominal": 0}
        assert not np.any(r.fits.flags & FLAG_FALLBACK)


@pytest.fixture(scope="module", params=LAYOUTS)
def noisy(request):
    name = request.param
    ph, nom, true, uv, sig = scan(name, n=60, noise=0.05, seed=2)
    x = ph.world_bbs()
    res = {m: calibrate(uv, sig, ph.bb_labels, x, nom, method=m, truth_orbit=true, phantom=ph)
           for m in ("dlt", "refine", "smooth", "single-bb")}
    return name, ph, nom, true, uv, sig, res


#: Held-out reprojection (FOV grid, px RMS) of refine at 0.05 px BB noise, 60 views, carm; the
#: measured figures are 0.235 (helix: 9 BBs within 40 mm of the axis) and 0.082 (scatter18).
REPROJ_MAX = {"example-bblist": 0.3, "scatter18": 0.11}


def test_refine_from_the_dlt_reaches_cramer_rao(noisy):
    name, ph, nom, true, uv, sig, res = noisy
    ref, dlt = res["refine"], res["dlt"]
    assert ref.details.refine_starts == {"cho": 0, "dlt": 60, "nominal": 0}
    assert np.all((ref.fits.flags & BAD_FLAGS) == 0) and not np.any(ref.fits.flags & FLAG_FALLBACK)
    a = ref.accuracy.to_dict()
    crb = cramer_rao(true, ph.world_bbs(), 0.05, nom)
    for k, bound in crb.items():
        assert a[k]["rms"] < 1.3 * bound, (k, a[k]["rms"], bound)  # measured 0.83-1.07 x the bound
    assert a["reprojection_px"]["rms"] < REPROJ_MAX[name]
    assert a["reprojection_px"]["rms"] < dlt.accuracy.reprojection_px.rms
    # the standard errors mean what they say
    z = param_err(ref.orbit, true) / ref.fits.std
    assert np.all((z.std(0) > 0.7) & (z.std(0) < 1.35)), z.std(0)
    assert 0.75 < np.median(ref.fits.chi2 / ref.fits.dof) < 1.3


def test_smooth_and_single_bb_on_any_layout(noisy):
    name, ph, nom, true, uv, sig, res = noisy
    ref, sm, one = res["refine"], res["smooth"], res["single-bb"]
    assert sm.accuracy.reprojection_px.rms < 0.8 * ref.accuracy.reprojection_px.rms
    assert np.all((sm.fits.flags & BAD_FLAGS) == 0)
    # the Fahrig & Holdsworth comparator runs (on the marker nearest the isocentre) and is worse
    assert one.details.bb == int(np.argmin(np.linalg.norm(ph.world_bbs(), axis=1)))
    assert one.accuracy.reprojection_px.rms > ref.accuracy.reprojection_px.rms


def test_cho_is_refused_without_two_rings():
    ph, nom, true, uv, sig = scan("scatter18", n=4)
    with pytest.raises(CalibrationError, match="needs a two-ring phantom"):
        calibrate(uv, sig, ph.bb_labels, ph.world_bbs(), nom, method="cho")


def _bbs_file(tmp_path, ph, n=24, noise=0.05, seed=4):
    from cbctcal.io import ScanInfo, Truth, write_bbs
    from cbctcal.measured import BBDetections

    nom = circular_orbit(n, DET)
    true = perturb_orbit(nom, FlexModel.preset("linac"), seed)
    x = ph.world_bbs()
    uv = true.project(x) + np.random.default_rng(seed).normal(0, noise, (n, ph.n_bbs, 2))
    sig = np.full(uv.shape[:2], noise)
    det = BBDetections(uv, sig, np.zeros(sig.shape, int), ph.bb_labels, np.ones(n, bool), "marker")
    info = ScanInfo(tmp_path / "scan.h5", "intensity", 1e5, nom, ph, Truth(true, true.project(x)), {}, {})
    p = tmp_path / f"bbs-{ph.name}.h5"
    write_bbs(p, det, info, command="test")
    return p


def test_cli_calibrates_scatter18_and_refuses_cho_and_a_flat_phantom(tmp_path):
    from cbctcal.cli import main

    p = _bbs_file(tmp_path, load_phantom("scatter18"))
    r = CliRunner().invoke(main, ["calibrate", str(p), "-o", str(tmp_path / "f.h5"), "--json"])
    assert r.exit_code == 0, r.output
    head = json.loads(r.output)
    assert head["views_good"] == 24 and head["refine_starts"]["dlt"] == 24
    assert head["vs_truth"]["reprojection_px"] < 0.1
    r = CliRunner().invoke(main, ["calibrate", str(p), "--method", "cho", "-o", str(tmp_path / "g.h5")])
    assert r.exit_code == 2 and r.output.startswith("cbctcal: error:") and "two-ring" in r.output
    assert r.output.count("\n") == 1
    a = np.radians(np.arange(5) * 72.0)
    p = _bbs_file(tmp_path, _tiny(np.c_[40 * np.sin(a), np.zeros(5), 40 * np.cos(a)]))
    r = CliRunner().invoke(main, ["calibrate", str(p), "-o", str(tmp_path / "h.h5")])
    assert r.exit_code == 2 and r.output.startswith("cbctcal: error:") and "at least 6" in r.output


# -- the new phantom renders --------------------------------------------------------------------

def test_scatter18_renders_every_bb_where_the_geometry_puts_it():
    from cbctcal.simulate import SimulationSettings, line_integrals

    ph = load_phantom("scatter18")
    orbit = perturb_orbit(circular_orbit(4, DET, start_deg=17), FlexModel.preset("linac"), 1)
    li = line_integrals(orbit, ph, SimulationSettings(noise=False, kind="line_integral"))
    uv = orbit.project(ph.world_bbs())
    assert np.all((uv > 5) & (uv < 506))  # the whole phantom is on a 41 cm panel
    for k in range(len(orbit)):
        for b in range(ph.n_bbs):
            iu, iv = np.round(uv[k, b]).astype(int)
            win = li[k, iv - 4:iv + 5, iu - 4:iu + 5]
            dv, du = np.unravel_index(np.argmax(win), win.shape)
            assert abs(du - 4) <= 1 and abs(dv - 4) <= 1, (k, b)  # the BB's peak at its projection
            assert win.max() - np.median(win) > 0.3  # a steel chord of ~1-4 mm, 0.47 /mm


# -- simulate -> detect -> calibrate ------------------------------------------------------------

@pytest.fixture(scope="module")
def helix_scan(tmp_path_factory):
    """The helix rendered by cbctcal's simulator: 24 views, 512^2 at 0.8 mm, carm flexmap, I0 1e5."""
    from cbctcal.simulate import SimulationSettings, simulate_scan

    p = tmp_path_factory.mktemp("helix") / "scan.h5"
    simulate_scan(p, load_phantom("example-bblist"), circular_orbit(24, DET), FlexModel.preset("carm"),
                  SimulationSettings(i0=1e5, seed=3))
    return p


def _calibrate_detected(det, info):
    r = calibrate(det.uv, det.sigma, det.labels, info.phantom.world_bbs(), info.nominal, view_ok=det.view_ok,
                  truth_orbit=info.truth.orbit, phantom=info.phantom)
    assert r.headline().views_good >= 23 and r.details.refine_starts["dlt"] >= 23
    assert r.accuracy.reprojection_px.rms < 0.05
    return r


@pytest.mark.slow
def test_helix_end_to_end_with_detect_defaults(helix_scan):
    from cbctcal.detect import detect_scan

    det, info = detect_scan(helix_scan)
    _calibrate_detected(det, info)


