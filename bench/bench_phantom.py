"""Benchmark of phantom self-calibration (issue 8): `calibrate --refine-phantom` on a phantom whose BBs
are off the drawing, end to end at the default dose.

Run: .venv/bin/python bench/bench_phantom.py [--views 360]
Exit status 1 if a requirement of the issue is not met.

For each displacement (random, 0.2 and 0.5 mm RMS in 3-D, independent per BB) a phantom is built
from the drawing (phantoms/cho24.json) with its BBs moved, placed off the isocentre and tilted, and
scanned: `simulate` (linac flexmap, 360 views, I0 1e5, Poisson noise) -> `detect` with the drawing
(as a user would) -> `calibrate` given
  * perfect:  the true (displaced) phantom file - the reference;
  * drawing:  the drawing, per-view refine (what a user without self-calibration gets);
  * refined:  the drawing with --refine-phantom (default gauge: the drawing's scale, the least-squares
    similarity of all BBs);
  * refined+d: the same with --known-distance 0 18 D, D the true distance of BBs 0 and 18 (as
    measured with calipers).
Errors are RMS over views after the 6-DOF alignment of each orbit to the truth (as bench_calibrate).
BB errors: 3-D RMS over BBs, in the frame of the orbit's alignment ("orbit frame"; the phantom moves
with its orbit) and after a rigid fit of the BBs alone.

Section "drawing" (issue 16): a perfect phantom and the two displaced ones, each scanned twice - by
cbctcal's simulator and by itk-rtk's analytic projector (3 x 3 rays per pixel, intensity-averaged,
the tube, Poisson counts at I0 1e5; ``tests/rtk_render.py``) brought in through ``cbctcal import``
with only the drawing's name, as a user's scan arrives - then `--refine-phantom auto` (the drawing
test decides), forced refinement with the fabrication-tolerance prior, and plain refine with the
drawing and with the true BBs. RTK renders are cached in ``--cache`` (about 5 min each).

Section "amplify" (issue 16): which part of the detected centres' error the joint fit amplifies (the
centres replaced by the truth plus parts of their error: the noise, permuted, less or only each BB's
mean; see docs/CALIBRATE.md).

Run: .venv/bin/python bench/bench_phantom.py [--views 360] [--sections sim,drawing,amplify,pool] [--cache DIR]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.rtk_render (the RTK-rendered scans)

import numpy as np

from cbctcal.calib.bundle import Gauge, heldout_bound, joint_bound
from cbctcal.calib.common import check_observations
from cbctcal.calib.orbit import PHYS_NAMES, fov_grid, physical_std
from cbctcal.calibrate import calibrate, phantom_accuracy
from cbctcal.phantom_measure import measurement, pool_measurements
from cbctcal.detect import DetectSettings, detect_scan
from cbctcal.geometry import circular_orbit
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.phantom import DEFAULT_FABRICATION_TOLERANCE_MM, Pose, load_phantom, phantom_from_dict
from cbctcal.simulate import SimulationSettings, simulate_scan

from bench_calibrate import DET, POSE, SHORT, check, finish  # same scene and requirement bookkeeping

COLS = PHYS_NAMES + ("reprojection_px",)


def displaced_phantom(rms: float, seed: int):
    """cho24 with every BB moved by an isotropic Gaussian of 3-D RMS ``rms`` mm, as a bb-list file."""
    ph = load_phantom("cho24")
    rng = np.random.default_rng(seed)
    pos = ph.bb_positions + rng.normal(0, rms / np.sqrt(3), ph.bb_positions.shape)
    src = dict(ph.source)
    for k in ("rings", "markers"):
        src.pop(k)
    ring = ph.bb_labels[:, 0] >= 0
    src.update(kind="bb-list", name=f"cho24-displaced-{rms:g}mm", bb_material="steel",
               bbs=[{"position": [float(x) for x in p], "diameter": float(d), "ring": int(l[0]), "index": int(l[1])}
                    for p, d, l in zip(pos[ring], ph.bb_diameters[ring], ph.bb_labels[ring])],
               markers=[{"position": [float(x) for x in p], "diameter": float(d)}
                        for p, d in zip(pos[~ring], ph.bb_diameters[~ring])])
    return phantom_from_dict(src)


def drawing_scale(truth_ph, drawing) -> str:
    """How far the drawing's scale is from the scanned phantom's, which no image shows: the
    default gauge's (least-squares similarity of all BBs) and the ring separation's (the default
    before), as relative errors."""
    x0, xt = drawing.bb_positions, truth_ph.bb_positions
    c0 = x0 - x0.mean(0)
    k = float(np.sum(c0 * (xt - xt.mean(0))) / np.sum(c0 ** 2))
    ring = drawing.bb_labels[:, 0]
    sep = lambda x: np.linalg.norm(x[ring == 1].mean(0) - x[ring == 0].mean(0))  # noqa: E731
    return (f"the drawing's scale is off the phantom's by {k - 1:+.2e} (similarity of all BBs; "
            f"ring separation: {sep(xt) / sep(x0) - 1:+.2e})")


def stated(r, nominal) -> dict:
    """RMS over good views of each physical quantity's stated standard error (mm, deg)."""
    return physical_std(r.fits.corr * r.fits.std[:, :, None] * r.fits.std[:, None, :], r.orbit.params, nominal)


def bound_at_truth(det, info, true_world, pair, step: int = 1) -> dict:
    """Price of not knowing the BBs by the Cramer-Rao bound at the TRUE geometry (every view's 9
    parameters and the BBs unknown, against the BBs known), with the scan's own observation mask and
    sigmas and the gauge of ``pair``: a property of the data, not of our estimator. Every
    ``step``-th view."""
    uv = np.where(np.isfinite(det.uv), info.truth.bb_uv, np.nan)
    obs = check_observations(uv, det.sigma, det.labels, true_world, info.nominal, det.view_ok)
    views = np.zeros(obs.n_views, bool)
    views[::step] = True
    views &= obs.usable
    d = float(np.linalg.norm(true_world[pair[0]] - true_world[pair[1]]))
    jb = joint_bound(obs, info.truth.orbit.params, true_world, views, Gauge(true_world, d, pair))
    p, nom = info.truth.orbit.params[views], info.nominal[np.flatnonzero(views)]
    joint, known = physical_std(jb.views, p, nom), physical_std(jb.views_known, p, nom)
    return {"views": int(views.sum()), **{c: joint[c] / known[c] for c in PHYS_NAMES}}


def header():
    return " ".join([f"{'':<10}"] + [f"{SHORT.get(c, c):>8}" for c in COLS] + [f"{'bb_orb':>8} {'bb_rig':>8} {'time_s':>6}"])


def row(name, r, t, bb=None):
    cells = [f"{name:<10}"] + [f"{r.accuracy.error(c).rms:>8.4g}" for c in COLS]
    cells += [f"{bb['orbit_frame']['rms']:>8.4f}" if bb else f"{'':>8}", f"{bb['rigid']['rms']:>8.4f}" if bb else f"{'':>8}"]
    return " ".join(cells) + f" {t:>6.1f}"


SECTIONS = {"sim", "drawing", "pool", "amplify"}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=360)
    ap.add_argument("--pool", type=int, default=10, help="scans to pool for the measured phantom (0: skip)")
    ap.add_argument("--sections", default="sim,drawing,amplify,pool",
                    help="comma-separated: sim (self-calibration), drawing (issue 16: auto, prior, RTK), amplify "
                         "(which part of the centres' error the joint fit amplifies), pool")
    ap.add_argument("--cache", default=None, help="folder for the RTK-rendered scans (kept between runs)")
    a = ap.parse_args()
    n = a.views
    sections = set(a.sections.split(","))
    if sections - SECTIONS:
        ap.error(f"unknown section(s) {', '.join(sorted(sections - SECTIONS))}; choose from {', '.join(sorted(SECTIONS))}")
    t_all = time.perf_counter()
    drawing = load_phantom("cho24")
    with tempfile.TemporaryDirectory() as tmp:
        if "drawing" in sections:
            drawing_section(Path(a.cache) if a.cache else Path(tmp) / "rtk", drawing, n)
        if "amplify" in sections:
            amplify_section(Path(tmp), drawing, n)
        for rms, seed in ((0.2, 31), (0.5, 32)) if sections & {"sim", "pool"} else ():
            truth_ph = displaced_phantom(rms, seed)
            path = Path(tmp) / f"scan_{rms:g}.h5"
            t0 = time.perf_counter()
            simulate_scan(path, truth_ph.with_pose(POSE), circular_orbit(n, DET), FlexModel.preset("linac"),
                          SimulationSettings(i0=1e5, seed=seed))
            t1 = time.perf_counter()
            # the drawing's BBs are up to ~1 mm off: widen detect's consistency checks (px)
            det, info = detect_scan(path, phantom=drawing, settings=DetectSettings(max_offset=2.5, max_moved=2.5))
            t2 = time.perf_counter()
            truth = info.truth
            f = np.all(np.isfinite(det.uv), -1)
            e = (det.uv - truth.bb_uv)[f]
            off = np.linalg.norm(truth_ph.bb_positions - drawing.bb_positions, axis=1)
            print(f"== BBs displaced {rms:g} mm RMS (3-D; max {off.max():.2f} mm) from the drawing; {n} views, "
                  f"I0 1e5: simulate {t1 - t0:.1f} s, detect with the drawing (max_offset/max_moved 2.5 px) {t2 - t1:.1f} s, {int(f.sum())} BBs "
                  f"found, views ok {int(det.view_ok.sum())}/{n}, centre error RMS {np.sqrt(np.mean(e ** 2)):.4f} px")
            print(header())
            true_world = truth_ph.with_pose(POSE).world_bbs()
            d018 = float(np.linalg.norm(truth_ph.bb_positions[0] - truth_ph.bb_positions[18]))
            res = {}
            cases = (("perfect", truth_ph, {}), ("drawing", drawing, {}),
                     ("refined", drawing, {"refine_phantom": True}),
                     ("refined+d", drawing, {"refine_phantom": True, "known_distance": (0, 18, d018)}))
            for name, ph, kw in cases:
                t = time.perf_counter()
                extra = {} if kw else {"max_rms_px": np.inf, "max_chi2_dof": np.inf} if name == "drawing" else {}
                r = calibrate(det.uv, det.sigma, det.labels, ph.world_bbs(), info.nominal, view_ok=det.view_ok,
                              phantom=ph, truth_orbit=truth.orbit, **kw, **extra)
                dt = time.perf_counter() - t
                bb = None
                if r.phantom_measured is not None:
                    al = r.accuracy.alignment
                    bb = phantom_accuracy(r.phantom_measured.points, true_world, al["matrix"], al["translation_mm"])
                res[name] = (r, bb, dt)
                print(row(name, r, dt, bb))
            ref = res["perfect"][0].accuracy.to_dict()
            for name in ("refined", "refined+d"):
                r, bb, dt = res[name]
                q = {c: r.accuracy.error(c).rms / ref[c]["rms"] for c in COLS}
                print(" ".join([f"{name + '/p':<10}"] + [f"{q[c]:>8.3f}" for c in COLS]))
            sb_p, sb_r = stated(res["perfect"][0], info.nominal), stated(res["refined+d"][0], info.nominal)
            print(" ".join([f"{'bound r/p':<10}"] + [f"{sb_r[c] / sb_p[c]:>8.3f}" for c in PHYS_NAMES])
                  + "   (stated std, refined+d / perfect: the price of not knowing the BBs)")
            bt = [bound_at_truth(det, info, true_world, (0, 18), step) for step in (4, 2, 1)]
            for b in bt:
                print(" ".join([f"{'CRB ' + str(b['views']) + 'v':<10}"] + [f"{b[c]:>8.3f}" for c in PHYS_NAMES])
                      + f"   (Cramer-Rao at the truth, BBs unknown / known, {b['views']} views)")
            # the excess variance falls as 1/views: views (or pooled scans) needed for 10 %
            weak = max(PHYS_NAMES, key=lambda c: bt[-1][c])
            excess = [(b[weak] ** 2 - 1) * b["views"] for b in bt]
            need = excess[-1] / (1.1 ** 2 - 1)
            print(f"{'':<10} the bound itself: {weak} {bt[-1][weak]:.2f}x with {bt[-1]['views']} views, for ANY unbiased "
                  f"estimator; (ratio^2 - 1) x views = {', '.join(f'{e:.0f}' for e in excess)} at "
                  f"{', '.join(str(b['views']) for b in bt)} views (constant: 1/views), so 10 % needs ~{need:.0f} views "
                  f"(~{need / bt[-1]['views']:.1f} scans like this one pooled)")
            r, bb, dt = res["refined+d"]
            rep = r.details.phantom_refinement
            worst = max(res["refined+d"][0].accuracy.error(c).rms / ref[c]["rms"] for c in COLS)
            print(f"{'':<10} BB positions (refined+d): {bb['orbit_frame']['rms']:.4f} mm RMS in the orbit frame, "
                  f"{bb['rigid']['rms']:.4f} rigid, {bb['similarity']['rms']:.4f} similarity (target 0.02) -> "
                  f"{check(f'BBs 0.02 mm ({rms:g} mm)', bb['orbit_frame']['rms'] <= 0.02)}; stated std median "
                  f"{rep.bb_std_median_mm:.4f} mm")
            print(f"{'':<10} flexmap vs perfect phantom (refined+d), worst ratio {worst:.2f} (target <= 1.10) -> "
                  f"{check(f'flexmap within 10 % ({rms:g} mm)', worst <= 1.10)}")
            rr = res["refined"][1]
            print(f"{'':<10} default gauge (the drawing's scale, similarity of all BBs): BBs {rr['orbit_frame']['rms']:.4f} mm "
                  f"orbit frame, {rr['similarity']['rms']:.4f} similarity; {drawing_scale(truth_ph, drawing)}")
            if rms == 0.2:
                pool_case = (truth_ph, det, info, ref, d018, (bt[-1][weak] ** 2 - 1), weak)
            print(f"{'':<10} refine-phantom: excluded {rep.excluded_observations} observations, BBs not fitting "
                  f"{rep.bbs_not_fitting}, views not fitting {rep.views_not_fitting[:10]}; "
                  f"time {dt:.1f} s for {n} views x 25 BBs (target < 60 s) -> {check(f'speed ({rms:g} mm)', dt < 60)}")
            print()
        if a.pool and "pool" in sections:
            pooled(tmp, drawing, n, a.pool, *pool_case)
    return finish("bench_phantom", t_all)


def rtk_scan(cache: Path, truth_ph, n: int, seed: int, blur_px: float = 0.0):
    """The RTK-rendered scan of ``truth_ph`` placed at POSE (linac flexmap, I0 1e5, 3 x 3 rays,
    tube; the intensity blurred by ``blur_px``) imported with the drawing's name only; (scan path,
    truth). Cached in ``cache``."""
    from tests.rtk_render import read_truth, render_rtk_scan

    work = cache / (f"{truth_ph.name}_{n}v_s{seed}" + (f"_blur{blur_px:g}" if blur_px else ""))
    scan = work / "scan.h5"
    if not (scan.exists() and (work / "scan.truth.h5").exists()):
        nom = circular_orbit(n, DET)
        true = perturb_orbit(nom, FlexModel.preset("linac"), seed)
        render_rtk_scan(work, true, nom, truth_ph.with_pose(POSE), rays=3, i0=1e5, seed=seed, blur_px=blur_px,
                        phantom_arg="cho24")
        (work / "scan.tif").unlink()
    return scan, read_truth(scan)


def drawing_section(cache: Path, drawing, n: int):
    """Issue 16: the drawing test and the prior, on cbctcal-simulated and RTK-rendered scans."""
    cache.mkdir(parents=True, exist_ok=True)
    print("== the drawing test and the fabrication-tolerance prior (issue 16): perfect phantom and BBs displaced "
          f"0.2 / 0.5 mm, {n} views, I0 1e5, phantom at POSE; sim = cbctcal simulate, rtk = itk-rtk 3 x 3 rays "
          "through cbctcal import")
    print(f"{'case':<14} {'decision':<16} {'chi2/dof':>12} {'p':>9} {'rep_auto':>8} {'rep_kd':>8} {'rep_forc':>8} "
          f"{'rep_nopr':>8} {'rep_ref':>8} {'rep_true':>8} {'width':>7} {'bb_auto':>8} {'bb_forc':>8} {'moved':>8} "
          f"{'bb_noprior':>10} {'t_auto':>6}")
    forced_ratios = {"sim": [], "rtk": []}
    # the perfect phantom in three noise realisations (forced refinement's price varies with the
    # noise along the few weak modes), each displaced phantom in one
    for label, rms, seed in (("perfect", 0.0, 41), ("perfect", 0.0, 42), ("perfect", 0.0, 43), ("0.2 mm", 0.2, 31),
                             ("0.5 mm", 0.5, 32)):
        truth_ph = drawing if rms == 0 else displaced_phantom(rms, seed)
        true_world = truth_ph.with_pose(POSE).world_bbs()
        for kind in ("sim", "rtk"):
            t0 = time.perf_counter()
            if kind == "sim":
                path = cache / f"sim_{label.replace(' ', '')}_{n}_s{seed}.h5"
                simulate_scan(path, truth_ph.with_pose(POSE), circular_orbit(n, DET), FlexModel.preset("linac"),
                              SimulationSettings(i0=1e5, seed=seed), force=True)
                det, info = detect_scan(path, phantom=drawing, settings=DetectSettings(max_offset=2.5, max_moved=2.5))
                truth = info.truth.orbit
                path.unlink()
            else:
                path, tr = rtk_scan(cache, truth_ph, n, seed)
                det, info = detect_scan(path, settings=DetectSettings(max_offset=2.5, max_moved=2.5))
                truth = tr.orbit
            t_scan = time.perf_counter() - t0
            kw = dict(view_ok=det.view_ok, truth_orbit=truth)
            pts = drawing.world_bbs()  # the scan's calibration frame: the phantom file as given (no pose)
            auto, t_auto, forced, loose, plain = drawing_fits(det, info.nominal, drawing, truth)
            perfect = calibrate(det.uv, det.sigma, det.labels, truth_ph.world_bbs(), info.nominal, phantom=truth_ph, **kw)
            # the scale from a measured distance (BBs 0 and 18, the true one): what the default gauge cannot know
            d018 = float(np.linalg.norm(truth_ph.bb_positions[0] - truth_ph.bb_positions[18]))
            kd = calibrate(det.uv, det.sigma, det.labels, pts, info.nominal, phantom=drawing, refine_phantom="auto",
                           known_distance=(0, 18, d018), **kw)
            d = auto.details.phantom_refinement
            tst = d.drawing_test

            def bb_err(r):
                al = r.accuracy.alignment
                return phantom_accuracy(r.phantom_measured.points, true_world, al["matrix"],
                                        al["translation_mm"])["orbit_frame"]["rms"]

            rp = lambda r: r.accuracy.reprojection_px.rms  # noqa: E731
            fd = forced.details.phantom_refinement
            moved = fd.bb_shift_rms_mm
            bb_auto = bb_err(auto) if auto.phantom_measured is not None else float("nan")
            print(f"{kind + ' ' + label:<14} {d.decision:<16} {tst.chi2:>7.1f}/{tst.dof:<4} {tst.p_value:>9.2g} "
                  f"{rp(auto):>8.4f} {rp(kd):>8.4f} {rp(forced):>8.4f} {rp(loose):>8.4f} {rp(plain):>8.4f} "
                  f"{rp(perfect):>8.4f} {fd.prior_width_mm:>7.4f} {bb_auto:>8.4f} {bb_err(forced):>8.4f} {moved:>8.4f} "
                  f"{bb_err(loose):>10.4f} {t_auto:>6.1f}   (scan + detect {t_scan:.0f} s; seed {seed})")
            truth_k = info.truth if kind == "sim" else tr
            if rms and kind == "rtk":
                print(f"{'':<14} {drawing_scale(truth_ph, drawing)}")
            if rms:
                hb = heldout_bound(*_bound_inputs(det, truth_k, info.nominal, true_world),
                                   Gauge(true_world, d018, (0, 18)), fov_grid(info.nominal),
                                   tolerance_mm=DEFAULT_FABRICATION_TOLERANCE_MM)
                print(f"{'':<14} kd vs the true BBs' refine: {rp(kd) / rp(perfect):.2f}x; the bound of that ratio "
                      f"{hb['joint'] / hb['known']:.2f}x ({hb['joint']:.4f} / {hb['known']:.4f} px)")
            else:
                forced_ratios[kind].append((rp(plain), rp(forced), rp(loose)))
            if rms == 0 and seed == 41:
                forced_at_the_bound(det, truth_k, info.nominal, drawing, true_world, rp(loose) / rp(plain))
            tag = f"{kind} {label} (seed {seed})"
            if rms == 0:
                check(f"{tag}: auto keeps the drawing", d.decision == "kept the drawing")
                check(f"{tag}: auto equals refine", abs(rp(auto) - rp(plain)) <= 1e-9)
                check(f"{tag}: forced within 1.3x of refine", rp(forced) <= 1.3 * rp(plain))
                check(f"{tag}: forced moves BBs <= 0.005 mm RMS", moved <= 0.005)
            else:
                check(f"{tag}: auto refines", d.decision == "refined")
                check(f"{tag}: BBs within 0.02 mm", bb_auto <= 0.02)
                if kind == "rtk":  # issue 16 sets 1.2x on the RTK-rendered scans; the simulator's are to stay as they were
                    check(f"{tag}: with a known distance, within 1.2x of the true BBs' refine", rp(kd) <= 1.2 * rp(perfect))
    blurred_panel(cache, drawing, n)
    for kind, v in forced_ratios.items():
        v = np.array(v)
        pooled = lambda k: np.sqrt(np.mean(v[:, k] ** 2) / np.mean(v[:, 0] ** 2))  # noqa: E731
        print(f"{'':<14} {kind} perfect, {len(v)} realisations: forced / refine {', '.join(f'{b / a:.3f}' for a, b, _ in v)}"
              f" (pooled {pooled(1):.3f}x); without the prior {', '.join(f'{c / a:.2f}' for a, _, c in v)} "
              f"(pooled {pooled(2):.2f}x)")
        check(f"{kind} perfect: forced within 1.3x of refine, pooled over {len(v)} realisations", pooled(1) <= 1.3)
    print(f"{'':<14} rep_*: held-out reprojection RMS (px) of auto (default gauge: the drawing's scale), "
          "auto with --known-distance 0 18 (true), forced refinement (the prior's width from the data, at most the "
          "file's 0.05 mm), forced without any prior, refine with the drawing, refine with the true BBs; width: the "
          "prior's width forced refinement used (mm); bb_auto / bb_forc / bb_noprior: BBs vs the truth (orbit frame, "
          "mm RMS) of auto, forced refinement, forced without the prior; moved: forced refinement's BBs vs the drawing "
          "(mm RMS)")
    print()


def drawing_fits(det, nominal, drawing, truth_orbit):
    """The scan calibrated with the drawing four ways: ``--refine-phantom auto`` (and its time, s),
    forced refinement, forced refinement without any prior, and plain refine (whatever its chi2)."""
    kw = dict(view_ok=det.view_ok, truth_orbit=truth_orbit, phantom=drawing)
    args = (det.uv, det.sigma, det.labels, drawing.world_bbs(), nominal)
    t = time.perf_counter()
    auto = calibrate(*args, refine_phantom="auto", **kw)
    t_auto = time.perf_counter() - t
    forced = calibrate(*args, refine_phantom=True, **kw)
    loose = calibrate(*args, refine_phantom=True, fabrication_tolerance=np.inf, **kw)
    plain = calibrate(*args, max_rms_px=np.inf, max_chi2_dof=np.inf, **kw)
    return auto, t_auto, forced, loose, plain


def refine_and_joint(uv, det, nominal, drawing, truth_orbit, subpixel_bias: bool) -> tuple[float, float]:
    """Held-out reprojection RMS (px) of plain refine and of the joint fit without a prior on the
    centres ``uv`` (the scan's sigmas, labels and usable views)."""
    kw = dict(view_ok=det.view_ok, truth_orbit=truth_orbit, phantom=drawing, subpixel_bias=subpixel_bias)
    args = (uv, det.sigma, det.labels, drawing.world_bbs(), nominal)
    a = calibrate(*args, max_rms_px=np.inf, max_chi2_dof=np.inf, **kw)
    b = calibrate(*args, refine_phantom=True, fabrication_tolerance=np.inf, **kw)
    return a.accuracy.reprojection_px.rms, b.accuracy.reprojection_px.rms


def blurred_panel(cache: Path, drawing, n: int, seed: int = 41):
    """The perfect phantom's RTK scan with the intensity blurred (0.5 and 1 px, Gaussian): detection's
    systematic error grows (docs/DETECT.md, "Blur and the window's edge") beyond the drawing test's
    floor; what auto decides and what forced refinement costs."""
    for blur in (0.5, 1.0):
        path, tr = rtk_scan(cache, drawing, n, seed, blur)
        det, info = detect_scan(path, settings=DetectSettings(max_offset=2.5, max_moved=2.5))
        auto, _, forced, loose, plain = drawing_fits(det, info.nominal, drawing, tr.orbit)
        rp = lambda r: r.accuracy.reprojection_px.rms  # noqa: E731
        da, dfo = auto.details.phantom_refinement, forced.details.phantom_refinement
        err = np.sqrt(np.nanmean((det.uv - tr.bb_uv) ** 2, axis=(0, 1)))
        print(f"{'rtk blur ' + format(blur, 'g') + ' px':<14} {da.decision:<16} {da.drawing_test.chi2:>7.1f}/"
              f"{da.drawing_test.dof:<4} {da.drawing_test.p_value:>9.2g} {rp(auto):>8.4f} {'':>8} "
              f"{rp(forced):>8.4f} {rp(loose):>8.4f} {rp(plain):>8.4f} {'':>8} {dfo.prior_width_mm:>7.4f} {'':>8} "
              f"{'':>8} {dfo.bb_shift_rms_mm:>8.4f} {'':>10} {'':>6}   (centres {err[0]:.4f} / {err[1]:.4f} px "
              f"from the truth; no prior: BBs moved {loose.details.phantom_refinement.bb_shift_rms_mm:.4f} mm)")
        check(f"rtk blur {blur:g} px: forced within 1.3x of refine", rp(forced) <= 1.3 * rp(plain))


def amplify_section(tmp: Path, drawing, n: int, seed: int = 41):
    """Which part of the detected centres' error the joint fit (without a prior) amplifies: the
    perfect phantom scanned by the simulator twice with the same orbit and seed, with Poisson noise
    and noise-free; the centres replaced by the truth plus parts of their error ("noise": the noisy
    detection less the noise-free one, i.e. the detection's response to the noise with its
    deterministic error removed). Held-out reprojection RMS of refine and of the joint fit."""
    print(f"== which part of the centres' error the joint fit amplifies: perfect phantom, sim, {n} views, I0 1e5, "
          f"seed {seed}; refine and the joint fit without a prior (held-out reprojection RMS, px)")
    scans = {}
    for noise in (True, False):
        path = tmp / f"amplify_{noise}.h5"
        simulate_scan(path, drawing.with_pose(POSE), circular_orbit(n, DET), FlexModel.preset("linac"),
                      SimulationSettings(i0=1e5, seed=seed, noise=noise), force=True)
        scans[noise] = detect_scan(path, phantom=drawing, settings=DetectSettings(max_offset=2.5, max_moved=2.5))
        path.unlink()
    (det, info), (det0, _) = scans[True], scans[False]
    truth = info.truth
    noise = det.uv - det0.uv
    found = np.isfinite(noise[..., 0])
    uvt = np.where(found[..., None], truth.bb_uv, np.nan)
    means = np.nanmean(noise, axis=0)  # each BB's mean over the orbit (M, 2)
    rng = np.random.default_rng(5)

    def permuted(groups):
        p = noise.copy()
        for idx in groups:
            p[idx] = noise[idx][rng.permutation(len(idx[0]))]
        return p

    every = [np.nonzero(found)]
    per_bb = [(np.flatnonzero(found[:, b]), np.full(found[:, b].sum(), b)) for b in range(found.shape[1])]
    per_view = [(np.full(found[v].sum(), v), np.flatnonzero(found[v])) for v in range(found.shape[0])]
    only_u, only_v = means * [1, 0], means * [0, 1]
    gauss = np.random.default_rng(1).normal(0, 1, noise.shape) * np.nan_to_num(det.sigma)[..., None]
    cases = [("detected (phase correction on)", det.uv, True),
             ("truth + noise", uvt + noise, False),
             ("  permuted over all observations", uvt + permuted(every), False),
             ("  permuted within each BB over the views", uvt + permuted(per_bb), False),
             ("  permuted within each view over the BBs", uvt + permuted(per_view), False),
             ("  each observation's sign at random", uvt + noise * rng.choice([-1.0, 1.0], noise.shape), False),
             ("  less each BB's mean u", uvt + noise - only_u[None], False),
             ("  less each BB's mean v", uvt + noise - only_v[None], False),
             ("truth + each BB's mean u alone", uvt + only_u[None], False),
             ("truth + each BB's mean v alone", uvt + only_v[None], False),
             ("truth + Gaussian noise at the stated sigmas", uvt + gauss, False)]
    print(f"{'centres':<46} {'refine':>8} {'joint':>8} {'ratio':>7}")
    for label, uv, bias in cases:
        ra, rb = refine_and_joint(uv, det, info.nominal, drawing, truth.orbit, bias)
        print(f"{label:<46} {ra:>8.5f} {rb:>8.5f} {rb / ra:>7.2f}", flush=True)
    sem = np.sqrt(np.nanmean(noise ** 2, axis=(0, 1)) / found.sum(0).mean())
    print(f"{'':<46} each BB's mean noise over the orbit: {np.sqrt(np.mean(means ** 2, 0)).round(6).tolist()} px RMS "
          f"(u, v; from the noise's spread alone {sem.round(6).tolist()})")
    print()


def _bound_inputs(det, truth, nominal, true_world):
    """(observations at the true projections with the scan's masks and sigmas, true parameters, true
    BBs, usable views): the first arguments of the bounds."""
    uvt = np.where(np.isfinite(det.uv), truth.bb_uv, np.nan)
    obs = check_observations(uvt, det.sigma, det.labels, true_world, nominal, det.view_ok)
    return obs, truth.orbit.params, true_world, obs.usable


def forced_at_the_bound(det, truth, nominal, drawing, true_world, ratio_detected):
    """The joint fit *without* a prior on a perfect phantom against the Cramer-Rao bound of the score
    itself (held-out reprojection after the rigid alignment, :func:`cbctcal.calib.bundle.heldout_bound`),
    and that estimator on synthetic centres (the true projections plus Gaussian noise at detect's
    stated sigmas, same masks; no phase-bias correction, there is none to find): the price that the
    prior's width from the data avoids, and whether the estimator reaches its bound."""
    obs, params, _, usable = _bound_inputs(det, truth, nominal, true_world)
    hb = heldout_bound(obs, params, true_world, usable, Gauge.default(true_world, det.labels), fov_grid(nominal))
    uvt = np.where(np.isfinite(det.uv), truth.bb_uv, np.nan)
    syn = []
    for seed in (1, 2, 3):
        noise = np.random.default_rng(seed).normal(0, 1, det.uv.shape) * np.nan_to_num(det.sigma)[..., None]
        syn.append(refine_and_joint(uvt + noise, det, nominal, drawing, truth.orbit, False))
    syn = np.array(syn)
    pooled_ratio = np.sqrt(np.mean(syn[:, 1] ** 2) / np.mean(syn[:, 0] ** 2))
    print(f"{'':<14} joint fit without a prior vs refine: bound {hb['joint'] / hb['known']:.2f}x ({hb['joint']:.4f} / {hb['known']:.4f} px, "
          f"held-out after the rigid alignment; {hb['joint_unaligned'] / hb['known_unaligned']:.2f}x without it); "
          f"synthetic centres (3 seeds) {', '.join(f'{b / a:.2f}' for a, b in syn)}x, pooled {pooled_ratio:.2f}x "
          f"(refine {np.sqrt(np.mean(syn[:, 0] ** 2)):.4f} px); detected centres {ratio_detected:.2f}x")


def pooled(tmp, drawing, n, k_max, truth_ph, det, info, ref, d018, excess, weak):
    """The phantom measured from K other scans (each --refine-phantom with the known distance,
    pooled by ``phantom_measure.pool_measurements``), then used as --phantom to calibrate the test
    scan above (plain refine): its flexmap errors against the perfect phantom file's, K = 1 .. k_max.
    The bound predicts ratio^2 - 1 = excess / K.

    Each scan has the phantom set up again (offset +-2 mm, tilt +-0.5 deg about the first's), as on
    successive days: detection's own deterministic error (~0.004 px RMS noise-free, a function of
    each BB's sub-pixel position) repeats in scans with the very same placement (correlation 0.92
    between two such scans; -0.45 after a 0.3 mm shift), and pooling such scans would not average it.
    The same is repeated with synthetic centres (each scan's true projections plus Gaussian noise
    at detect's stated sigmas, same masks): what pooling gives when the centres have no error but
    their noise.
    """
    print("== the 0.2 mm phantom measured from K other scans (seeds 100.., set up again each time), pooled, "
          "then used for the scan above")
    ms, ms_syn = [], []
    t0 = time.perf_counter()
    kw = dict(phantom=drawing, refine_phantom=True, known_distance=(0, 18, d018))

    def synthetic(d, i, seed):
        noise = np.random.default_rng(seed).normal(0, 1, d.uv.shape) * np.nan_to_num(d.sigma)[..., None]
        return np.where(np.isfinite(d.uv), i.truth.bb_uv + noise, np.nan)

    for k in range(k_max):
        path = Path(tmp) / f"pool_{k}.h5"
        rng = np.random.default_rng(100 + k)
        pose = Pose(tuple(np.add(POSE.offset, rng.uniform(-2, 2, 3))), tuple(np.add(POSE.tilt_deg, rng.uniform(-0.5, 0.5, 3))))
        simulate_scan(path, truth_ph.with_pose(pose), circular_orbit(n, DET), FlexModel.preset("linac"),
                      SimulationSettings(i0=1e5, seed=100 + k))
        dk, ik = detect_scan(path, phantom=drawing, settings=DetectSettings(max_offset=2.5, max_moved=2.5))
        path.unlink()
        for uv, out in ((dk.uv, ms), (synthetic(dk, ik, 500 + k), ms_syn)):
            r = calibrate(uv, dk.sigma, dk.labels, drawing.world_bbs(), ik.nominal, view_ok=dk.view_ok, **kw)
            out.append(measurement(r.phantom_measured, drawing, f"scan {k}"))
    print(f"{'':<10} {k_max} scans simulated, detected and self-calibrated (twice: detected and synthetic centres) "
          f"in {time.perf_counter() - t0:.1f} s")
    uv_syn = synthetic(det, info, 499)
    ref_syn = calibrate(uv_syn, det.sigma, det.labels, truth_ph.world_bbs(), info.nominal, view_ok=det.view_ok,
                        phantom=truth_ph, truth_orbit=info.truth.orbit).accuracy.to_dict()
    print(" ".join([f"{'K':<10}"] + [f"{SHORT.get(c, c):>8}" for c in COLS] + [f"{'bb_sim':>8} {'predict':>8}"]))
    for label, meas, uv, rf in (("detected", ms, det.uv, ref), ("synthetic", ms_syn, uv_syn, ref_syn)):
        for k in sorted({1, 2, 4, k_max} & set(range(1, k_max + 1))):
            pts, _, _ = pool_measurements(meas[:k])
            r = calibrate(uv, det.sigma, det.labels, pts, info.nominal, view_ok=det.view_ok, phantom=drawing,
                          truth_orbit=info.truth.orbit)
            q = [r.accuracy.error(c).rms / rf[c]["rms"] for c in COLS]
            bb = phantom_accuracy(pts, truth_ph.bb_positions)["similarity"]["rms"]
            print(" ".join([f"{label[:3] + ' K=' + str(k):<10}"] + [f"{x:>8.3f}" for x in q] + [f"{bb:>8.4f}",
                           f"{np.sqrt(1 + excess / k):>8.3f}"]))
    print(f"{'':<10} (ratios to the perfect phantom file on the same scan's centres; predict: the bound's {weak} "
          f"ratio sqrt(1 + {excess:.2f}/K); bb_sim: pooled BBs vs truth after a similarity fit, mm)")
    print()


if __name__ == "__main__":
    sys.exit(main())
