"""Phantom self-calibration (calibrate --refine-phantom, phantom measure / diff) against known truth.

BB centres are exact projections of a phantom whose BBs are displaced from the drawing, plus
Gaussian noise; the calibration is given the drawing.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal.calib.common import BAD_FLAGS
from cbctcal.camera.rule import CalibrationError
from cbctcal.calibrate import calibrate
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.rotations import rigid_fit, rotation_from_vector, similarity_fit
from cbctcal.phantom import load_phantom

DET = Detector(512, 512, 0.8, 0.8)
PH = load_phantom("cho24")
X0 = PH.world_bbs()
LAB = PH.bb_labels
NOISE = 0.01


def displaced(seed=5, rms=0.2):
    rng = np.random.default_rng(seed)
    return X0 + rng.normal(0, rms / np.sqrt(3), X0.shape)


def scan(xt, n=48, seed=1, noise=NOISE, preset="linac"):
    nom = circular_orbit(n, DET)
    true = perturb_orbit(nom, FlexModel.preset(preset), seed)
    uv = true.project(xt) + np.random.default_rng(seed + 50).normal(0, noise, (n, len(xt), 2))
    return nom, true, uv, np.full(uv.shape[:2], noise)


def in_gauge(xt, ref=X0, pair=None):
    """The true BBs expressed in the gauge: centroid and Procrustes orientation of ``ref``; and the
    scale: by default the one at which the least-squares scale from ``ref`` to them is 1 (``sum (X0 -
    c0) . X = sum |X0 - c0|^2``), or the pair's true one."""
    c0, ct = ref.mean(0), xt.mean(0)
    u, _, vt = np.linalg.svd((xt - ct).T @ (ref - c0))
    q = vt.T @ u.T
    x = (xt - ct) @ q.T
    k = np.sum((ref - c0) ** 2) / np.sum((ref - c0) * x) if pair is None else 1.0
    return k * x + c0


@pytest.fixture(scope="module")
def refined():
    xt = displaced()
    nom, true, uv, sig = scan(xt)
    r = calibrate(uv, sig, LAB, X0, nom, refine_phantom=True, truth_orbit=true)
    return xt, nom, true, uv, sig, r


@pytest.mark.slow
def test_recovers_known_displacements(refined):
    xt, nom, true, uv, sig, r = refined
    mp = r.phantom_measured
    err = np.linalg.norm(mp.points - in_gauge(xt), axis=1)
    assert np.linalg.norm(X0 - in_gauge(xt), axis=1).mean() > 0.1  # the drawing is 0.2 mm off
    assert np.sqrt(np.mean(err ** 2)) < 0.01
    z = (mp.points - in_gauge(xt)) / mp.std  # stated uncertainties are honest
    assert 0.4 < z.std() < 1.8  # one realisation of 75 correlated values (5 runs: 1.15)
    assert not np.any(r.fits.flags & BAD_FLAGS)
    assert np.median(r.fits.chi2 / r.fits.dof) < 1.5  # residuals at the noise, not at 0.2 mm
    # and the orbit is much better than with the drawing alone
    plain = calibrate(uv, sig, LAB, X0, nom, truth_orbit=true, max_chi2_dof=np.inf, max_rms_px=np.inf)
    for k in ("theta", "phi", "source_u", "detector_u"):
        assert r.accuracy.error(k).rms * 3 < plain.accuracy.error(k).rms, k
    # (the default gauge takes the drawing's scale, which this phantom does not have:
    # the scale error limits the held-out reprojection; see test_known_distance_sets_the_scale)
    assert r.accuracy.reprojection_px.rms * 2 < plain.accuracy.reprojection_px.rms
    rep = r.details.phantom_refinement
    assert rep.bbs_not_fitting == [] and rep.excluded_observations <= 2


def test_gauge_is_explicit_and_follows_a_rigid_motion_of_the_nominal(refined):
    xt, nom, true, uv, sig, r = refined
    pts = r.phantom_measured.points
    # the constraints hold: centroid, orientation (sum of (X0 - c0) x X = 0) and the scale (the
    # least-squares similarity from the drawing to the measured BBs is the identity)
    assert np.allclose(pts.mean(0), X0.mean(0), atol=1e-6)
    assert np.allclose(np.sum(np.cross(X0 - X0.mean(0), pts), 0), 0, atol=1e-4)
    c0 = X0 - X0.mean(0)
    assert abs(np.sum(c0 * pts) / np.sum(c0 ** 2) - 1) < 1e-8
    k, rot, _ = similarity_fit(X0, pts)
    assert abs(k - 1) < 1e-8 and np.abs(rot - np.eye(3)).max() < 1e-8
    # the nominal phantom moved rigidly: the same measured phantom, moved the same way
    q = rotation_from_vector([0.02, -0.01, 0.015])
    t = np.array([2.0, -1.0, 3.0])
    moved = X0 @ q.T + t
    r2 = calibrate(uv, sig, LAB, moved, nom, refine_phantom=True)
    assert np.abs(r2.phantom_measured.points - (pts @ q.T + t)).max() < 2e-4


def test_known_distance_sets_the_scale():
    xt = displaced(seed=8)
    nom, true, uv, sig = scan(xt, n=36, seed=2)
    d_true = float(np.linalg.norm(xt[0] - xt[18]))
    r = calibrate(uv, sig, LAB, X0, nom, refine_phantom=True, known_distance=(0, 18, d_true), truth_orbit=true)
    pts = r.phantom_measured.points
    assert abs(np.linalg.norm(pts[0] - pts[18]) - d_true) < 1e-6
    assert np.sqrt(np.mean(np.sum((pts - in_gauge(xt, pair=(0, 18))) ** 2, 1))) < 0.01
    # the default gauge assumes the drawing's scale (the least-squares similarity of all BBs); this
    # phantom's differs by 1.4e-4, so the measured phantom (and the along-beam positions of the
    # orbit) are off by that ratio, which no image shows; with the known distance they are not
    r_sim = calibrate(uv, sig, LAB, X0, nom, refine_phantom=True, truth_orbit=true)
    c0 = X0 - X0.mean(0)
    k_drawing = np.sum(c0 ** 2) / np.sum(c0 * (xt - xt.mean(0)))  # truth -> the default gauge
    assert abs(k_drawing - 1) > 1e-4
    k_sim, k_kd = similarity_fit(xt, r_sim.phantom_measured.points)[0], similarity_fit(xt, pts)[0]
    assert abs(k_sim - k_drawing) < 0.2 * abs(k_drawing - 1) and abs(k_kd - 1) < 0.2 * abs(k_drawing - 1)
    assert r.accuracy.reprojection_px.rms < r_sim.accuracy.reprojection_px.rms  # 0.030 vs 0.038
    perfect = calibrate(uv, sig, LAB, xt, nom, truth_orbit=true)
    assert r.accuracy.reprojection_px.rms < 4 * perfect.accuracy.reprojection_px.rms  # 36 views
    with pytest.raises(CalibrationError, match="known-distance"):
        calibrate(uv, sig, LAB, X0, nom, refine_phantom=True, known_distance=(3, 3, 10.0))
    with pytest.raises(CalibrationError, match="positive"):
        calibrate(uv, sig, LAB, X0, nom, refine_phantom=True, known_distance=(0, 1, -1.0))


@pytest.mark.slow
def test_a_loose_bb_and_a_wrong_label_are_reported_not_absorbed():
    xt = displaced(seed=9)
    n = 48
    nom = circular_orbit(n, DET)
    true = perturb_orbit(nom, FlexModel.preset("linac"), 3)
    uv = true.project(xt)
    loose = xt.copy()
    loose[5] += [0.0, 0.8, 0.6]  # BB 5 knocked 1 mm from view 30 on
    uv[30:, 5] = true[30:].project(loose[5:6])[:, 0]
    uv[12, [3, 4]] = uv[12, [4, 3]]  # view 12: two BBs' labels swapped
    uv = uv + np.random.default_rng(4).normal(0, NOISE, uv.shape)
    r = calibrate(uv, np.full(uv.shape[:2], NOISE), LAB, X0, nom, refine_phantom=True)
    rep = r.details.phantom_refinement
    assert 5 in rep.bbs_not_fitting
    d5 = next(b for b in rep.bbs if b["bb"] == 5)
    assert d5["view_runs"] == [[30, n - 1]]  # excluded from the knock on
    assert d5["moved_at_view"] == 30 and abs(d5["moved_by_mm"] - 1.0) < 0.05
    assert rep.bbs_not_fitting == [5]
    assert 12 in rep.views_not_fitting
    # not absorbed: BB 5 is measured where it was first, the others as if nothing happened
    err = np.linalg.norm(r.phantom_measured.points - in_gauge(xt), axis=1)
    assert err[5] < 0.02 and np.sqrt(np.mean(np.delete(err, 5) ** 2)) < 0.01
    assert np.median(r.fits.chi2 / r.fits.dof) < 1.5


def test_joint_bound_against_a_dense_fisher_matrix():
    """bundle.joint_bound (Schur complement, weighted gauge rows) against the textbook computation:
    a dense Fisher matrix from finite differences of Orbit.project (not the numba kernel), the gauge
    fixed by its 7 constraints through their null space, ``Z (Z^T F Z)^-1 Z^T``."""
    from cbctcal.calib.bundle import Gauge, joint_bound
    from cbctcal.calib.common import check_observations
    from cbctcal.geometry import Orbit

    xt = displaced(seed=3)
    n, m = 10, len(xt)
    nom, true, uv, sig = scan(xt, n=n, noise=0.02)
    obs = check_observations(uv, sig, LAB, xt, nom)
    gauge = Gauge(xt, float(np.linalg.norm(xt[0] - xt[18])), (0, 18))
    jb = joint_bound(obs, true.params, xt, np.ones(n, bool), gauge)

    def model(z):
        p, x = z[:9 * n].reshape(n, 9), z[9 * n:].reshape(m, 3)
        return (Orbit(p, DET).project(x) / 0.02).ravel()

    z0 = np.concatenate([true.params.ravel(), xt.ravel()])
    jac = np.empty((2 * n * m, len(z0)))
    for k in range(len(z0)):
        h = 1e-5 if k >= 9 * n or k % 9 in (0, 1, 3, 4, 7, 8) else 1e-8
        zp, zm = z0.copy(), z0.copy()
        zp[k] += h
        zm[k] -= h
        jac[:, k] = (model(zp) - model(zm)) / (2 * h)
    fisher = jac.T @ jac
    cons = np.zeros((7, len(z0)))
    cons[:, 9 * n:] = gauge.jacobian(xt)
    zn = np.linalg.svd(cons)[2][7:].T  # null space of the constraints
    cov = zn @ np.linalg.inv(zn.T @ fisher @ zn) @ zn.T
    rel = lambda a, b: np.linalg.norm(a - b) / np.linalg.norm(b)  # noqa: E731
    assert rel(jb.points, cov[9 * n:, 9 * n:]) < 1e-3
    for v in range(n):
        blk = slice(9 * v, 9 * v + 9)
        assert rel(jb.views[v], cov[blk, blk]) < 1e-3
        assert rel(jb.views_known[v], np.linalg.inv(fisher[blk, blk])) < 1e-3
    # not knowing the BBs never lowers a variance
    var = lambda c: np.array([np.diag(a) for a in c])  # noqa: E731
    assert np.all(var(jb.views) >= var(jb.views_known) * (1 - 1e-9))
    # heldout_bound: the held-out reprojection after the rigid alignment, from the same dense
    # covariance (views correlated through the BBs) and differences of Orbit.project
    from cbctcal.calib.bundle import heldout_bound

    grid = np.random.default_rng(0).uniform(-60, 60, (15, 3))
    hb = heldout_bound(obs, true.params, xt, np.ones(n, bool), gauge, grid)
    proj = lambda p, g: Orbit(p.reshape(n, 9), DET).project(g).ravel()  # noqa: E731
    jg = np.empty((2 * n * len(grid), 9 * n))
    for k in range(9 * n):
        h = 1e-8 if k % 9 in (2, 5, 6) else 1e-5
        zp, zm = true.params.ravel().copy(), true.params.ravel().copy()
        zp[k] += h
        zm[k] -= h
        jg[:, k] = (proj(zp, grid) - proj(zm, grid)) / (2 * h)
    ja = np.empty((2 * n * len(grid), 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = 1e-5
        ja[:, k] = (proj(true.params, (grid - e[3:]) @ rotation_from_vector(e[:3]))
                    - proj(true.params, (grid + e[3:]) @ rotation_from_vector(-e[:3]))) / 2e-5
    off = np.eye(len(ja)) - ja @ np.linalg.pinv(ja)
    known = np.zeros_like(cov[:9 * n, :9 * n])
    for v in range(n):
        known[9 * v:9 * v + 9, 9 * v:9 * v + 9] = np.linalg.inv(fisher[9 * v:9 * v + 9, 9 * v:9 * v + 9])
    rms = lambda c: np.sqrt(np.trace(off @ jg @ c @ jg.T @ off) / (n * len(grid)))  # noqa: E731
    assert abs(hb["joint"] / rms(cov[:9 * n, :9 * n]) - 1) < 2e-3
    assert abs(hb["known"] / rms(known) - 1) < 2e-3
    assert hb["joint"] > hb["known"] and hb["joint"] <= hb["joint_unaligned"]


def test_smooth_on_top_of_the_refined_phantom():
    xt = displaced(seed=14)
    nom, true, uv, sig = scan(xt, n=60, seed=7, noise=0.05)
    d = float(np.linalg.norm(xt[0] - xt[18]))
    ref = calibrate(uv, sig, LAB, X0, nom, refine_phantom=True, known_distance=(0, 18, d), truth_orbit=true)
    sm = calibrate(uv, sig, LAB, X0, nom, method="smooth", refine_phantom=True, known_distance=(0, 18, d),
                   truth_orbit=true)
    assert np.allclose(sm.phantom_measured.points, ref.phantom_measured.points)
    assert sm.accuracy.error("source_w").rms < ref.accuracy.error("source_w").rms
    assert sm.accuracy.reprojection_px.rms < ref.accuracy.reprojection_px.rms


def test_refine_phantom_bad_input():
    nom, true, uv, sig = scan(displaced(), n=6)
    with pytest.raises(CalibrationError, match="refine or smooth"):
        calibrate(uv, sig, LAB, X0, nom, method="cho", refine_phantom=True)
    with pytest.raises(CalibrationError, match="give both"):
        calibrate(uv, sig, LAB, X0, nom, known_distance=(0, 1, 50.0))
    with pytest.raises(CalibrationError, match="'auto'"):
        calibrate(uv, sig, LAB, X0, nom, refine_phantom="yes")
    with pytest.raises(CalibrationError, match=">= 0"):
        calibrate(uv, sig, LAB, X0, nom, refine_phantom=True, fabrication_tolerance=-0.1)


# -- files and CLI ----------------------------------------------------------------------------

def _bbs_file(tmp_path, xt, n=36, seed=6, name="bbs.h5"):
    from cbctcal.io import ScanInfo, Truth, write_bbs
    from cbctcal.measured import BBDetections
    from cbctcal.phantom import phantom_from_dict

    nom, true, uv, sig = scan(xt, n=n, seed=seed)
    src = dict(PH.source)
    src.pop("rings")
    src.pop("markers")
    src.update(kind="bb-list", name="cho24-displaced",
               bbs=[{"position": list(p), "diameter": 2.0, "ring": int(l[0]), "index": int(l[1])}
                    for p, l in zip(xt[:24], LAB[:24])],
               markers=[{"position": list(xt[24]), "diameter": 3.0}])
    truth_ph = phantom_from_dict(src)
    det = BBDetections(uv, sig, np.zeros(sig.shape, int), LAB, np.ones(n, bool), "marker")
    info = ScanInfo(tmp_path / "scan.h5", "intensity", 1e5, nom, truth_ph, Truth(true, true.project(xt)), {}, {})
    p = tmp_path / name
    write_bbs(p, det, info, command="test")
    return p


def test_cli_refine_phantom_measure_and_diff(tmp_path):
    from cbctcal.cli import main
    from cbctcal.io import read_flexmap

    xt = displaced(seed=11)
    bbs = _bbs_file(tmp_path, xt)
    run = CliRunner()
    flex = tmp_path / "flex.h5"
    # the BB file carries the true (displaced) phantom; calibrate against the drawing
    r = run.invoke(main, ["calibrate", str(bbs), "--phantom", "cho24", "--refine-phantom", "-o", str(flex), "--json"])
    assert r.exit_code == 0, r.output
    head = json.loads(r.output)
    assert head["phantom_refinement"]["bb_shift_rms_mm"] > 0.1
    assert head["phantom_bbs_vs_truth_rms_mm"]["similarity"] < 0.012  # 36 views; the prior pulls ~5 %
    fm = read_flexmap(flex)
    assert fm.measured_phantom is not None and fm.measured_phantom.std.shape == (25, 3)
    assert fm.phantom.name == "cho24"
    mine = tmp_path / "mine.json"
    r = run.invoke(main, ["phantom", "measure", str(flex), "-o", str(mine), "--json"])
    assert r.exit_code == 0, r.output
    ph = load_phantom(mine)  # a phantom file like any other
    assert ph.n_bbs == 25 and np.array_equal(ph.bb_labels, LAB)
    assert np.sqrt(np.mean(np.sum((ph.world_bbs() - in_gauge(xt)) ** 2, 1))) < 0.012
    d = json.loads(mine.read_text())
    assert all(len(b["std_mm"]) == 3 and max(b["std_mm"]) < 0.01 for b in d["bbs"])
    # the measured phantom serves a later scan: residuals at the noise without refining again
    flex2 = tmp_path / "flex2.h5"
    r = run.invoke(main, ["calibrate", str(bbs), "--phantom", str(mine), "-o", str(flex2), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["views_good"] == 36
    # diff: nothing moved against itself; a BB moved 0.3 mm is found
    r = run.invoke(main, ["phantom", "diff", str(mine), str(mine)])
    assert r.exit_code == 0 and "moved: none" in r.output
    d["bbs"][7]["position"][2] += 0.3
    knocked = tmp_path / "knocked.json"
    knocked.write_text(json.dumps(d))
    r = run.invoke(main, ["phantom", "diff", str(mine), str(knocked), "--json"])
    assert r.exit_code == 1
    out = json.loads(r.output)
    assert out["moved"] == [7] and abs(out["bbs"][7]["distance_mm"] - 0.3) < 1e-3
    # the drawing against the measured phantom: BBs a few tenths off (as simulated)
    r = run.invoke(main, ["phantom", "diff", "cho24", str(mine), "--json", "--tol", "0.1"])
    out = json.loads(r.output)
    # (in diff's own frame: with most BBs moved it aligns on the few that did not, here 5)
    ref = np.setdiff1d(np.arange(25), out["moved"])
    q, t = rigid_fit(X0[ref], in_gauge(xt)[ref])
    true_moved = np.flatnonzero(np.linalg.norm(in_gauge(xt) - (X0 @ q.T + t), axis=1) > 0.15)
    assert len(true_moved) >= 10
    assert set(true_moved) <= set(out["moved"])


def _similarity_rms(a, b):
    """RMS 3-D distance of ``a`` to ``b`` after the best similarity (the gauge is then irrelevant)."""
    from cbctcal.calibrate import phantom_accuracy

    return phantom_accuracy(a, b)["similarity"]["rms"]


@pytest.mark.slow
def test_phantom_measure_pools_scans(tmp_path):
    """Four scans of one phantom, each self-calibrated: the pooled measurement (joint covariances
    combined) is about half as wrong as one scan's and says so; a BB knocked between scans is refused."""
    from cbctcal.cli import main

    xt = displaced(seed=21)
    run = CliRunner()
    flex, single_err, single_std = [], [], []
    for k in range(4):
        bbs = _bbs_file(tmp_path, xt, n=24, seed=40 + k, name=f"bbs{k}.h5")
        f = tmp_path / f"flex{k}.h5"
        r = run.invoke(main, ["calibrate", str(bbs), "--phantom", "cho24", "--refine-phantom", "-o", str(f)])
        assert r.exit_code == 0, r.output
        one = tmp_path / f"one{k}.json"
        assert run.invoke(main, ["phantom", "measure", str(f), "-o", str(one)]).exit_code == 0
        ph = load_phantom(one)
        single_err.append(_similarity_rms(ph.bb_positions, xt))
        single_std.append(np.median([b["std_mm"] for b in json.loads(one.read_text())["bbs"]]))
        flex.append(str(f))
    pooled = tmp_path / "pooled.json"
    r = run.invoke(main, ["phantom", "measure", *flex, "-o", str(pooled), "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    assert out["scans"] == 4
    d = json.loads(pooled.read_text())
    assert d["measured"]["scans"] == 4 and len(d["measured"]["scan_deviations"]) == 4
    err = _similarity_rms(load_phantom(pooled).bb_positions, xt)
    std = np.median([b["std_mm"] for b in d["bbs"]])
    # independent scans: the error and the stated std fall as 1/sqrt(4)
    assert 0.4 < std / np.mean(single_std) < 0.6
    assert err < 0.8 * np.sqrt(np.mean(np.square(single_err)))
    # and the stated std is the error's size (not a number pulled down by the pooling alone)
    assert 0.3 < err / (std * np.sqrt(3)) < 3.0
    # a BB knocked 0.3 mm between the scans: one readable line, exit 2, no file
    xk = xt.copy()
    xk[7, 2] += 0.3
    bbs = _bbs_file(tmp_path, xk, n=24, seed=50, name="bbs_knocked.h5")
    fk = tmp_path / "flex_knocked.h5"
    assert run.invoke(main, ["calibrate", str(bbs), "--phantom", "cho24", "--refine-phantom", "-o", str(fk)]).exit_code == 0
    bad = tmp_path / "bad.json"
    r = run.invoke(main, ["phantom", "measure", *flex, str(fk), "-o", str(bad)])
    assert r.exit_code == 2 and "BB 7" in r.output and "changed between" in r.output and r.output.count("\n") == 1
    assert not bad.exists()
    # a flexmap written before the joint covariance was kept: measured alone, yes; pooled, no (its
    # 3x3 blocks would overweight it along the correlated modes)
    import h5py

    old = tmp_path / "flex_old.h5"
    old.write_bytes(Path(flex[0]).read_bytes())
    with h5py.File(old, "r+") as h:
        del h["phantom_measured/bb_cov_full"]
    r = run.invoke(main, ["phantom", "measure", str(old), "-o", str(tmp_path / "old.json")])
    assert r.exit_code == 0, r.output
    np.testing.assert_allclose(load_phantom(tmp_path / "old.json").bb_positions, load_phantom(tmp_path / "one0.json").bb_positions)
    r = run.invoke(main, ["phantom", "measure", str(old), *flex[1:], "-o", str(bad)])
    assert r.exit_code == 2 and "no joint BB covariance" in r.output and not bad.exists()
    # different gauges are not pooled (a known distance near the true 141.42 mm: one far from it
    # scales the whole orbit, which calibrate's orbit check refuses as a wrong answer)
    fd = tmp_path / "flex_d.h5"
    r = run.invoke(main, ["calibrate", str(tmp_path / "bbs0.h5"), "--phantom", "cho24", "--refine-phantom",
                          "--known-distance", "0", "18", "141.0", "-o", str(fd)])
    assert r.exit_code == 0, r.output
    r = run.invoke(main, ["phantom", "measure", flex[1], str(fd), "-o", str(bad)])
    assert r.exit_code == 2 and "gauge" in r.output


def test_cli_phantom_bad_input(tmp_path):
    from cbctcal.cli import main

    xt = displaced(seed=12)
    bbs = _bbs_file(tmp_path, xt, n=12)
    run = CliRunner()
    flex = tmp_path / "flex.h5"
    r = run.invoke(main, ["calibrate", str(bbs), "-o", str(flex)])
    assert r.exit_code == 0, r.output
    r = run.invoke(main, ["phantom", "measure", str(flex), "-o", str(tmp_path / "x.json")])
    assert r.exit_code == 2 and "--refine-phantom" in r.output and r.output.count("\n") == 1
    r = run.invoke(main, ["calibrate", str(bbs), "--known-distance", "0", "1", "50", "-o", str(tmp_path / "y.h5")])
    assert r.exit_code == 2 and "--refine-phantom" in r.output
    r = run.invoke(main, ["calibrate", str(bbs), "--phantom", "example-bblist", "-o", str(tmp_path / "z.h5")])
    assert r.exit_code == 2 and "other labels" in r.output
    r = run.invoke(main, ["phantom", "diff", "cho24", "example-bblist"])
    assert r.exit_code == 2 and "same BBs" in r.output


@pytest.mark.slow
def test_cli_end_to_end_with_a_displaced_phantom(tmp_path):
    """simulate a 0.5 mm-off phantom -> detect with the drawing (wider checks) -> --refine-phantom."""
    from cbctcal.cli import main

    xt = displaced(seed=13, rms=0.5)
    src = dict(PH.source)
    src.pop("rings")
    src.pop("markers")
    src.update(kind="bb-list", name="displaced",
               bbs=[{"position": list(p), "diameter": 2.0, "ring": int(l[0]), "index": int(l[1])}
                    for p, l in zip(xt[:24], LAB[:24])], markers=[{"position": list(xt[24]), "diameter": 3.0}])
    phf = tmp_path / "displaced.json"
    phf.write_text(json.dumps(src))
    run = CliRunner()
    scan_f, bbs_f, flex_f = tmp_path / "scan.h5", tmp_path / "bbs.h5", tmp_path / "flex.h5"
    r = run.invoke(main, ["simulate", "--phantom", str(phf), "--views", "24", "--cols", "320", "--rows", "320",
                          "--flexmap", "linac", "--seed", "3", "-o", str(scan_f), "--quiet"])
    assert r.exit_code == 0, r.output
    r = run.invoke(main, ["detect", str(scan_f), "--phantom", "cho24", "--max-offset", "2.5", "--max-moved", "2.5",
                          "-o", str(bbs_f), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["views_ok"] == 24
    r = run.invoke(main, ["calibrate", str(bbs_f), "--refine-phantom", "-o", str(flex_f), "--json"])
    assert r.exit_code == 0, r.output
    head = json.loads(r.output)
    assert head["views_good"] == 24
    # the BB file carries the drawing (detect's --phantom), not the true BBs: no BB score against it
    assert "phantom_bbs_vs_truth_rms_mm" not in head
    assert head["phantom_refinement"]["bb_shift_rms_mm"] > 0.3
    assert head["vs_truth"]["reprojection_px"] < 0.1
    mine = tmp_path / "mine.json"
    assert run.invoke(main, ["phantom", "measure", str(flex_f), "-o", str(mine)]).exit_code == 0
    err = load_phantom(mine).bb_positions - in_gauge(xt)
    assert np.sqrt(np.mean(np.sum(err ** 2, 1))) < 0.03  # 24 views of a 320^2 panel


# -- the fabrication-tolerance prior, the drawing test, auto, unseen BBs (issue 16) -------------

def test_prior_pulls_towards_the_drawing_as_a_gaussian_prior_does():
    """A prior of 0.02 mm on a phantom 0.2 mm off (24 views: weak modes of ~0.02 mm) pulls the fit
    towards the drawing along those modes as a Gaussian prior does: the data-alone estimate is
    ``d = s + C P s`` (C the data-alone covariance, P the prior's information, s the shift fitted
    with the prior) to first order - the undoing the drawing test relies on; with an infinite
    tolerance the fit is the data-alone one; with 0 the drawing is exact."""
    from cbctcal.calib.bundle import GAUGE_WEIGHT, ShapePrior, _covariance, _Problem, bundle_adjust
    from cbctcal.calib.common import check_observations

    xt = displaced(seed=21)
    nom, true, uv, sig = scan(xt, n=24, seed=4)
    obs = check_observations(uv, sig, LAB, X0, nom)
    ok = np.ones(24, bool)
    free = bundle_adjust(obs, true.params, ok, tolerance_mm=np.inf, robust=False)
    tight = bundle_adjust(obs, true.params, ok, tolerance_mm=0.02, robust=False)
    s_free, s_tight = (free.points - X0).ravel(), (tight.points - X0).ravel()
    pull = np.abs(s_tight - s_free).max()
    assert pull > 0.02 and np.sqrt(np.mean(s_tight ** 2)) < np.sqrt(np.mean(s_free ** 2))  # pulled in
    prob = _Problem(obs, np.arange(24), obs.mask, tight.gauge, GAUGE_WEIGHT)
    c = _covariance(prob, np.concatenate([tight.params.ravel(), tight.points.ravel()])).points
    undone = s_tight + c @ (ShapePrior(X0, 0.02, np.zeros(25, bool)).information(tight.points) @ s_tight)
    assert np.abs(undone - s_free).max() < 0.2 * pull  # measured 0.13 (0.05 at 0.05 mm)
    t = tight.info["drawing_test"]
    assert abs(t["data_shift_rms_mm"] - np.sqrt(np.mean(np.sum(undone.reshape(-1, 3) ** 2, 1)))) < 1e-9
    # the gauge holds exactly with the prior (it is blind to the similarity the gauge fixes)
    assert np.abs(tight.info["gauge_residuals"]).max() < 1e-9
    # tolerance 0: the drawing is exact, the BBs stay
    exact = bundle_adjust(obs, true.params, ok, tolerance_mm=0.0, robust=False)
    assert np.abs(exact.points - X0).max() < 1e-5


def test_scatter_estimate_recovers_the_scatter_of_the_bbs():
    """The BBs' scatter about the drawing from the data-alone modes (type-II maximum likelihood):
    over draws ``shift_k ~ N(0, var_k + tau^2)`` it is unbiased to a few per cent, and 0 in most
    draws of a phantom made as drawn (tau = 0)."""
    from cbctcal.calib.bundle import scatter_estimate

    rng = np.random.default_rng(3)
    var = np.exp(rng.uniform(np.log(1e-8), np.log(4e-5), 68))  # mode variances as in a 360-view scan (mm^2)
    for tau in (0.002, 0.02, 0.1):
        est = [scatter_estimate(rng.normal(0, 1, 68) * np.sqrt(var + tau ** 2), var) for _ in range(100)]
        assert abs(np.mean(est) / tau - 1) < 0.05, (tau, np.mean(est))
    est = np.array([scatter_estimate(rng.normal(0, 1, 68) * np.sqrt(var), var) for _ in range(100)])
    assert np.mean(est == 0) > 0.3 and np.max(est) < 5e-4
    assert scatter_estimate(np.zeros(0), np.zeros(0)) == 0.0


def test_forced_refinement_moves_bbs_only_as_far_as_the_data_say():
    """``refine_phantom=True`` on a phantom made as drawn: the data show no scatter, the prior's width
    falls to the systematic floor, the BBs stay at the drawing and the orbit is plain refine's; with
    one BB 0.05 mm off, the width follows the data and that BB is recovered."""
    from cbctcal.calib.bundle import SYSTEMATIC_FLOOR_MM, bundle_adjust
    from cbctcal.calib.common import check_observations

    nom, true, uv, sig = scan(X0, n=48, seed=14)
    forced = calibrate(uv, sig, LAB, X0, nom, refine_phantom=True, truth_orbit=true, subpixel_bias=False)
    d = forced.details.phantom_refinement
    assert d.scatter_mm < SYSTEMATIC_FLOOR_MM and d.prior_width_mm == SYSTEMATIC_FLOOR_MM
    assert d.fabrication_tolerance_mm == 0.05 and "prior's width is 0.001 mm" in d.why
    plain = calibrate(uv, sig, LAB, X0, nom, truth_orbit=true, subpixel_bias=False)
    loose = bundle_adjust(check_observations(uv, sig, LAB, X0, nom), plain.orbit.params, np.ones(48, bool),
                          tolerance_mm=0.05)  # the file's width alone
    moved = np.sqrt(np.mean(np.sum((forced.phantom_measured.points - X0) ** 2, 1)))
    assert moved < 0.5 * np.sqrt(np.mean(np.sum((loose.points - X0) ** 2, 1)))  # measured 0.21
    rep = lambda r: r.accuracy.reprojection_px.rms  # noqa: E731
    assert rep(forced) < 1.1 * rep(plain)
    xt = X0.copy()
    xt[5] += (0.05, 0.0, 0.0)
    nom, true, uv, sig = scan(xt, n=48, seed=15)
    r = calibrate(uv, sig, LAB, X0, nom, refine_phantom="auto", truth_orbit=true, subpixel_bias=False)
    d = r.details.phantom_refinement
    assert d.decision == "refined" and SYSTEMATIC_FLOOR_MM < d.scatter_mm < 0.05
    assert d.prior_width_mm == pytest.approx(d.scatter_mm)
    err = r.phantom_measured.points - in_gauge(xt)
    assert np.linalg.norm(err[5]) < 0.005 and np.sqrt(np.mean(np.sum(err ** 2, 1))) < 0.003


@pytest.fixture(scope="module")
def perfect_and_off():
    """A perfect phantom and one 0.2 mm off, 48 views, Gaussian centre noise at the stated sigma."""
    out = {}
    for name, xt in (("perfect", X0), ("off", displaced(seed=23))):
        nom, true, uv, sig = scan(xt, n=48, seed=12)
        out[name] = (xt, nom, true, uv, sig, calibrate(uv, sig, LAB, X0, nom, refine_phantom="auto", truth_orbit=true))
    return out


@pytest.mark.slow
def test_auto_keeps_a_drawing_the_data_agree_with(perfect_and_off):
    xt, nom, true, uv, sig, r = perfect_and_off["perfect"]
    d = r.details.phantom_refinement
    assert d.decision == "kept the drawing" and "p = " in d.why
    t = d.drawing_test
    assert t.dof == 3 * 25 - 7 and t.p_value >= 0.01
    assert r.phantom_measured is None
    plain = calibrate(uv, sig, LAB, X0, nom, truth_orbit=true)
    assert np.allclose(r.orbit.params, plain.orbit.params, atol=1e-9, rtol=0)  # it *is* plain refine
    head = r.headline().phantom_refinement
    assert head.decision == "kept the drawing" and head.drawing_test.dof == 68
    # over noise realisations the statistic follows its chi-square (mean = dof): the test is calibrated
    stats = []
    for seed in (31, 32, 33):
        nom_, true_, uv_, sig_ = scan(X0, n=48, seed=seed)
        rr = calibrate(uv_, sig_, LAB, X0, nom_, refine_phantom=True)
        stats.append(rr.details.phantom_refinement.drawing_test.chi2_no_floor)
    assert 68 - 3 * 11.7 < np.mean(stats) < 68 + 3 * 11.7 / np.sqrt(3) * 1.5, stats


def test_auto_refines_a_phantom_off_its_drawing(perfect_and_off):
    xt, nom, true, uv, sig, r = perfect_and_off["off"]
    d = r.details.phantom_refinement
    assert d.decision == "refined" and d.drawing_test.p_value < 1e-6
    assert "off the drawing" in d.why
    assert r.phantom_measured is not None
    err = np.linalg.norm(r.phantom_measured.points - in_gauge(xt), axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 0.02  # (48 views: the prior's pull on the weak modes is ~6 %)
    plain = calibrate(uv, sig, LAB, X0, nom, truth_orbit=true, max_chi2_dof=np.inf, max_rms_px=np.inf)
    assert r.accuracy.reprojection_px.rms * 2 < plain.accuracy.reprojection_px.rms


def test_a_bb_never_seen_is_left_at_its_drawing_with_one_warning(tmp_path):
    from cbctcal.cli import main

    xt = displaced(seed=25)
    nom, true, uv, sig = scan(xt, n=36, seed=3)
    uv[:, 7] = np.nan  # BB 7 hidden in every view
    uv[:, 24] = np.nan  # and the marker
    sig = np.where(np.isfinite(uv[..., 0]), sig, np.nan)
    r = calibrate(uv, sig, LAB, X0, nom, refine_phantom=True, truth_orbit=true)
    mp = r.phantom_measured
    assert np.abs(mp.points[[7, 24]] - X0[[7, 24]]).max() < 1e-5
    assert np.allclose(mp.std[[7, 24]], 0.05)  # known to its fabrication tolerance, no better
    d = r.details.phantom_refinement
    assert [u["bb"] for u in d.bbs_unseen] == [7, 24] and len(d.warnings) == 1
    assert "BBs 7 (ring 0, index 7; 0 views), 24" in d.warnings[0]
    seen = np.setdiff1d(np.arange(25), [7, 24])  # the others are measured as ever
    err = np.linalg.norm(mp.points[seen] - in_gauge(xt[seen], X0[seen]), axis=1)  # (the seen BBs fix the gauge)
    assert np.sqrt(np.mean(err ** 2)) < 0.02
    assert d.drawing_test.dof == 3 * 23 - 7
    # through the CLI: one warning line on stderr, exit 0
    bbs = _bbs_file(tmp_path, xt, n=36, seed=3)
    from cbctcal.io import read_bbs, write_bbs
    bf = read_bbs(bbs)
    bf.detections.uv[:, 7] = np.nan
    bf.detections.sigma[:, 7] = np.nan
    bbs2 = tmp_path / "hidden.h5"
    write_bbs(bbs2, bf.detections, _scan_info(bf, tmp_path), command="test")
    res = CliRunner().invoke(main, ["calibrate", str(bbs2), "--phantom", "cho24", "--refine-phantom",
                                                    "-o", str(tmp_path / "f.h5"), "--json"])
    assert res.exit_code == 0, res.output
    warn = [ln for ln in res.stderr.splitlines() if ln.startswith("cbctcal: warning:")]
    assert len(warn) == 1 and "BB 7" in warn[0] and "left at the drawing" in warn[0]
    assert json.loads(res.stdout)["phantom_refinement"]["bbs_unseen"][0]["bb"] == 7


def _scan_info(bf, tmp_path):
    from cbctcal.io import ScanInfo

    return ScanInfo(tmp_path / "scan.h5", "intensity", 1e5, bf.nominal, bf.phantom, bf.truth, {}, {})


def test_cli_refine_phantom_auto_and_tolerance(tmp_path):
    from cbctcal.cli import main

    bbs = _bbs_file(tmp_path, X0, n=36, seed=8)  # a perfect phantom
    run = CliRunner()
    r = run.invoke(main, ["calibrate", str(bbs), "--refine-phantom", "auto", "-o", str(tmp_path / "a.h5"), "--json"])
    assert r.exit_code == 0, r.output
    pr = json.loads(r.output)["phantom_refinement"]
    assert pr["decision"] == "kept the drawing" and pr["drawing_test"]["p_value"] >= 0.01
    r = run.invoke(main, ["calibrate", str(bbs), "--refine-phantom", "-o", str(tmp_path / "b.h5"), "--json",
                          "--fabrication-tolerance", "0.02"])
    assert r.exit_code == 0, r.output
    pr = json.loads(r.output)["phantom_refinement"]
    assert pr["decision"] == "refined" and pr["fabrication_tolerance_mm"] == 0.02
    assert pr["prior_width_mm"] == 0.001 and pr["scatter_mm"] < 0.001  # a perfect phantom: the width from the data
    r = run.invoke(main, ["calibrate", str(bbs), "--refine-phantom", "auto", "-o", str(tmp_path / "d.h5")])
    assert r.exit_code == 0, r.output
    line = [x for x in r.output.splitlines() if x.startswith("phantom: ")]  # the terminal says which and why
    assert len(line) == 1 and line[0].startswith("phantom: kept the drawing: ") and "p = " in line[0]
    r = run.invoke(main, ["calibrate", str(bbs), "--fabrication-tolerance", "0.02", "-o", str(tmp_path / "c.h5")])
    assert r.exit_code == 2 and "cbctcal: error:" in r.output and "--refine-phantom" in r.output


def test_cli_fabrication_tolerance_inf_and_bad_values(tmp_path):
    from cbctcal.cli import main

    bbs = _bbs_file(tmp_path, displaced(seed=26), n=24, seed=9)
    r = CliRunner().invoke(main, ["calibrate", str(bbs), "--phantom", "cho24", "--refine-phantom", "--fabrication-tolerance",
                                  "inf", "-o", str(tmp_path / "f.h5"), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["phantom_refinement"]["fabrication_tolerance_mm"] is None  # no prior
    for bad in ("-1", "nan"):
        r = CliRunner().invoke(main, ["calibrate", str(bbs), "--refine-phantom", "--fabrication-tolerance", bad,
                                      "-o", str(tmp_path / "g.h5")])
        assert r.exit_code == 2 and "--fabrication-tolerance" in r.output, r.output
