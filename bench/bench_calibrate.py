"""Benchmark of `cbctcal calibrate` (issue 4): accuracy of every method against the simulated truth,
the Cramer-Rao bound, the step scenario, end to end from rendered scans, and the timing.

Run: .venv/bin/python bench/bench_calibrate.py [--views 360] [--no-e2e]
Exit status 1 if a requirement of the issue is not met.

Sections 1-4: BB centres are the exact projections plus Gaussian noise (no image rendering), which
isolates the calibration from detection. Section 5 (end to end): scans rendered by `simulate` at
the default dose (I0 1e5, Poisson noise), BBs found by `detect`, then `calibrate`. In every case
the truth has the phantom placed with an offset and tilt that the calibration does not know (it
works in the phantom's frame, from the drawing); every result is aligned to the truth by a 6-DOF
rigid fit over all views before scoring, and the recovered pose is printed.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cbctcal.calib.orbit import PHYS_NAMES, cramer_rao
from cbctcal.calibrate import calibrate
from cbctcal.geometry import Detector, Orbit, circular_orbit
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.phantom import Pose, load_phantom

N = 360
DET = Detector(512, 512, 0.8, 0.8)
POSE = Pose((1.5, -2.0, 3.0), (0.4, 0.0, -0.3))
COLS = PHYS_NAMES + ("reprojection_px", "reprojection_mm_iso")
SHORT = {"source_u": "src_u", "source_v": "src_v", "source_w": "src_w", "detector_u": "det_u",
         "detector_v": "det_v", "detector_w": "det_w", "reprojection_px": "rep_px", "reprojection_mm_iso": "rep_mm"}


def setup(preset, sigma, seed=0, flex=None, true_params_edit=None):
    ph = load_phantom("cho24")
    placed = ph.with_pose(POSE)
    nom = circular_orbit(N, DET)
    true = perturb_orbit(nom, flex or FlexModel.preset(preset), seed)
    if true_params_edit is not None:
        true = Orbit(true_params_edit(true.params.copy()), DET)
    uv = true.project(placed.world_bbs())
    if sigma > 0:
        uv = uv + np.random.default_rng(seed + 1).normal(0, sigma, uv.shape)
    sig = np.full(uv.shape[:2], max(sigma, 1e-3))
    return ph, placed, nom, true, uv, sig


def row(name, acc, t=None):
    cells = [f"{name:<10}"]
    for c in COLS:
        cells.append(f"{acc.error(c).rms:>8.4g}")
    if t is not None:
        cells.append(f"{t:>6.2f}")
    return " ".join(cells)


def header(extra="time_s"):
    return " ".join([f"{'':<10}"] + [f"{SHORT.get(c, c):>8}" for c in COLS] + [f"{extra:>6}"])


#: Issue 4's end-to-end targets: one third of Cho et al.'s reported sensitivities (deg, mm, px).
TARGETS = {"eta": 0.003, "theta": 0.1, "phi": 0.1, "gantry": 0.1,
           "source_u": 0.07, "source_v": 0.07, "detector_u": 0.07, "detector_v": 0.07,
           "source_w": 1.6, "detector_w": 1.6, "reprojection_px": 0.05}
CHECKS: list[tuple[str, bool]] = []


def check(what: str, ok: bool) -> str:
    CHECKS.append((what, bool(ok)))
    return "PASS" if ok else "FAIL"


def finish(name: str, t_all: float) -> int:
    """Print the total time and the requirements not met (every :func:`check`); the exit status."""
    failed = [w for w, ok in CHECKS if not ok]
    print(f"{name} total {time.perf_counter() - t_all:.1f} s; "
          + ("all requirements met" if not failed else "NOT MET: " + "; ".join(failed)))
    return 0 if not failed else 1


def no_jitter(model: FlexModel) -> FlexModel:
    return FlexModel({k: type(c)(c.offset, c.cos, c.sin, 0.0) for k, c in model.channels.items()},
                     name=model.name + "-smooth")


def smooth_gain(res) -> tuple[float, str]:
    """RMS error ratio refine / smooth (``res`` by method) of the quantities smoothing should improve:
    (the smallest ratio, the ratios as text)."""
    ratio = {k: res["refine"].accuracy.error(k).rms / res["smooth"].accuracy.error(k).rms
             for k in ("source_w", "detector_w", "theta", "phi")}
    return min(ratio.values()), ", ".join(f"{k} {v:.1f}" for k, v in ratio.items())


def crb_row(crb, label="CRB/view"):
    return " ".join([f"{label:<10}"] + [f"{crb[c]:>8.4g}" for c in PHYS_NAMES] + [f"{'':>8}"] * 2)


def section_methods():
    print("== 1. every method, BB noise 0.1 px, 360 views (RMS error vs truth after 6-DOF alignment) ==")
    for preset in ("linac", "carm"):
        ph, placed, nom, true, uv, sig = setup(preset, 0.1)
        print(f"-- preset {preset!r}")
        print(header())
        crb = cramer_rao(true, placed.world_bbs(), 0.1, nom)
        print(crb_row(crb))
        res = {}
        for m in ("single-bb", "cho", "dlt", "refine", "smooth"):
            t = time.perf_counter()
            r = calibrate(uv, sig, ph.bb_labels, ph.world_bbs(), nom, method=m, phantom=ph, truth_orbit=true)
            dt = time.perf_counter() - t
            res[m] = r
            extra = f"   (order {r.details.smooth['order']})" if m == "smooth" else ""
            if m == "refine":
                extra = f"   (starts {r.details.refine_starts})"
            print(row(m, r.accuracy, dt) + extra)
            if m == "refine":
                rp = r.accuracy.recovered_pose
                print(f"{'':<10} recovered phantom offset {np.round(rp.offset_mm, 3).tolist()} mm "
                      f"(simulated {list(POSE.offset)}), axis {np.round(rp.axis, 5).tolist()} "
                      f"(simulated {np.round(POSE.apply_dir([0, 1, 0]), 5).tolist()})")
                s = r.summary
                print(f"{'':<10} orbit: isocentre {np.round(s['isocentre_mm'], 3).tolist()} mm, axis "
                      f"{np.round(s['rotation_axis_direction'], 5).tolist()}, mean SID {s['mean_sid_mm']:.2f}, "
                      f"SDD {s['mean_sdd_mm']:.2f}; phantom axis tilt to rotation axis "
                      f"{s['phantom_pose']['axis_tilt_to_rotation_axis_deg']:.3f} deg")
        if preset == "linac":
            gain, text = smooth_gain(res)
            print(f"{'':<10} refine/smooth RMS ratio (target >= 3): "
                  + text + f"  -> {check('smooth 3x (linac, 0.1 px)', gain >= 3)}")
        print()


def section_crb():
    print("== 2. refine vs the Cramer-Rao bound (linac, 360 views): RMS error / CRB per parameter "
          "(target 0.85-1.15) ==")
    print(" ".join([f"{'sigma_px':<10}"] + [f"{SHORT.get(c, c):>8}" for c in PHYS_NAMES] + [f"{'rep_px':>8}"]))
    for s in (0.0, 0.02, 0.05, 0.1, 0.2):
        ph, placed, nom, true, uv, sig = setup("linac", s)
        r = calibrate(uv, sig, ph.bb_labels, ph.world_bbs(), nom, method="refine", phantom=ph, truth_orbit=true)
        if s == 0:
            worst = max(r.accuracy.error(c).max for c in PHYS_NAMES)
            print(" ".join([f"{'0 (abs)':<10}"] + [f"{r.accuracy.error(c).max:>8.1e}" for c in PHYS_NAMES]
                           + [f"{r.accuracy.reprojection_px.rms:>8.1e}"])
                  + f"   max abs error mm/deg -> {check('exact at sigma 0', worst < 1e-6)}")
            continue
        crb = cramer_rao(true, placed.world_bbs(), s, nom)
        q = [r.accuracy.error(c).rms / crb[c] for c in PHYS_NAMES]
        ok = all(0.85 <= x <= 1.15 for x in q)
        print(" ".join([f"{s:<10g}"] + [f"{x:>8.3f}" for x in q]
                       + [f"{r.accuracy.reprojection_px.rms:>8.4f}"]) + f"   {check(f'CRB 15 % at {s} px', ok)}")
    print()


def section_smooth_flexmap():
    print("== 3. smooth vs refine on the jitter-free ('smooth') linac flexmap, 0.1 px ==")
    print(header())
    ph, placed, nom, true, uv, sig = setup("linac", 0.1, flex=no_jitter(FlexModel.preset("linac")), seed=4)
    res = {}
    for m in ("refine", "smooth"):
        t = time.perf_counter()
        res[m] = calibrate(uv, sig, ph.bb_labels, ph.world_bbs(), nom, method=m, phantom=ph, truth_orbit=true)
        print(row(m, res[m].accuracy, time.perf_counter() - t)
              + (f"   (order {res[m].details.smooth['order']})" if m == "smooth" else ""))
    gain, text = smooth_gain(res)
    print(f"{'':<10} refine/smooth RMS ratio (target >= 3): " + text
          + f"  -> {check('smooth 3x (jitter-free linac)', gain >= 3)}")
    print()


def section_step():
    print("== 4. 1 mm step of the panel along u from gantry 180 deg (linac, 0.1 px) ==")
    print(header())

    def step(p):
        p[N // 2:, 3] += 1.0
        return p

    ph, placed, nom, true, uv, sig = setup("linac", 0.1, seed=2, true_params_edit=step)
    res = {}
    for m in ("refine", "smooth"):
        t = time.perf_counter()
        r = calibrate(uv, sig, ph.bb_labels, ph.world_bbs(), nom, method=m, phantom=ph, truth_orbit=true)
        dt = time.perf_counter() - t
        res[m] = r
        extra = f"   (steps found at views {r.details.smooth['steps_at_views']})" if m == "smooth" else ""
        print(row(m, r.accuracy, dt) + extra)
    worse = [c for c in COLS if res["smooth"].accuracy.error(c).rms > 1.02 * res["refine"].accuracy.error(c).rms]
    print(f"{'':<10} smooth no worse than refine on every column (2 % slack): "
          f"{'yes' if not worse else 'worse on ' + ', '.join(worse)} -> {check('step: smooth <= refine', not worse)}")
    print()


def e2e_scan(tmp: Path, name: str, flex: FlexModel, seed: int):
    from cbctcal.detect import detect_scan
    from cbctcal.simulate import SimulationSettings, simulate_scan

    path = tmp / f"{name}.h5"
    t0 = time.perf_counter()
    simulate_scan(path, load_phantom("cho24").with_pose(POSE), circular_orbit(N, DET), flex,
                  SimulationSettings(i0=1e5, seed=seed))
    t1 = time.perf_counter()
    det, info = detect_scan(path)
    t2 = time.perf_counter()
    path.unlink()
    return det, info, t1 - t0, t2 - t1


def section_e2e():
    print(f"== 5. end to end: simulate ({N} views, 512^2, I0 1e5, Poisson) -> detect -> calibrate; "
          "phantom pose unknown to the calibration ==")
    with tempfile.TemporaryDirectory() as tmp:
        for preset in ("linac", "carm"):
            det, info, ts, td = e2e_scan(Path(tmp), preset, FlexModel.preset(preset), seed=21)
            truth = info.truth
            f = np.all(np.isfinite(det.uv), -1)
            e = (det.uv - truth.bb_uv)[f]
            print(f"-- preset {preset!r}: simulate {ts:.1f} s, detect {td:.1f} s; {int(f.sum())} BBs found "
                  f"({f.sum(1).mean():.1f} per view, merged/outside dropped), views ok {int(det.view_ok.sum())}/{N}; "
                  f"centre error RMS {np.sqrt(np.mean(e ** 2)):.4f} px, median sigma {np.median(det.sigma[f]):.4f} px")
            print(header())
            crb = cramer_rao(truth.orbit, info.phantom.world_bbs(), np.where(f, det.sigma, 1.0), info.nominal, mask=f)
            print(crb_row(crb, "CRB/view"))
            print(" ".join([f"{'target':<10}"] + [f"{TARGETS.get(c, float('nan')):>8.4g}" for c in COLS[:-1]]
                           + [f"{'':>8}"]))
            drawing = load_phantom("cho24")  # the calibration knows the drawing, not the placement
            res = {}
            for m in ("single-bb", "dlt", "cho", "refine", "smooth"):
                t = time.perf_counter()
                r = calibrate(det.uv, det.sigma, det.labels, drawing.world_bbs(), info.nominal, method=m,
                              view_ok=det.view_ok, phantom=drawing, truth_orbit=truth.orbit)
                res[m] = r
                print(row(m, r.accuracy, time.perf_counter() - t)
                      + (f"   (order {r.details.smooth['order']})" if m == "smooth" else ""))
            r = res["refine"]
            sb = r.details.subpixel_bias
            if sb is not None and sb.applied:
                # the bound for the centres refine actually fits: phase bias removed, sigmas reduced by it
                from cbctcal.calib.phase import PhaseBias, corrected

                _, sig_c = corrected(det.uv, det.sigma, f, det.labels, PhaseBias.from_report(sb))
                crb = cramer_rao(truth.orbit, info.phantom.world_bbs(), np.where(f, sig_c, 1.0), info.nominal, mask=f)
                print(crb_row(crb, "CRB corr") + f"   (sub-pixel bias removed: {sb.correction_rms_px:.4f} px RMS; "
                      f"median sigma {sb.sigma_median_before_px:.4f} -> {sb.sigma_median_after_px:.4f} px)")
            q = {c: r.accuracy.error(c).rms / crb[c] for c in PHYS_NAMES}
            print(" ".join([f"{'ref/CRB':<10}"] + [f"{q[c]:>8.3f}" for c in PHYS_NAMES]))
            print(" ".join([f"{'ref max':<10}"] + [f"{r.accuracy.error(c).max:>8.4g}" for c in COLS[:-1]]))
            miss = [c for c, lim in TARGETS.items() if not r.accuracy.error(c).rms <= lim]
            print(f"{'':<10} refine vs targets (RMS): {'all met' if not miss else 'missed ' + ', '.join(miss)} -> "
                  f"{check(f'e2e targets ({preset})', not miss)}; flags {r.headline().flag_counts}, "
                  f"starts {r.details.refine_starts}, median chi2/dof {np.median(r.fits.chi2 / r.fits.dof):.2f}")
            rp = r.accuracy.recovered_pose
            print(f"{'':<10} recovered phantom offset {np.round(rp.offset_mm, 3).tolist()} mm (simulated "
                  f"{list(POSE.offset)}), axis {np.round(rp.axis, 5).tolist()} "
                  f"(simulated {np.round(POSE.apply_dir([0, 1, 0]), 5).tolist()})")
            print(f"{'':<10} refine/smooth RMS ratio (the flexmap has per-view jitter, which smoothing must keep): "
                  + smooth_gain(res)[1])
    print()


def section_timing():
    ph, placed, nom, true, uv, sig = setup("linac", 0.1)
    calibrate(uv[:4], sig[:4], ph.bb_labels, ph.world_bbs(), nom[:4], method="refine")  # compile / warm up
    for m in ("refine", "smooth"):
        t = time.perf_counter()
        calibrate(uv, sig, ph.bb_labels, ph.world_bbs(), nom, method=m)
        dt = time.perf_counter() - t
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        lim = f" (target < 10 s) -> {check('refine < 10 s', dt < 10)}" if m == "refine" else ""
        print(f"timing: {m}, {N} views: {dt:.2f} s wall, load average {load:.1f}{lim}")


def main():
    global N
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=N)
    ap.add_argument("--no-e2e", action="store_true", help="skip section 5 (renders and detects two scans)")
    a = ap.parse_args()
    N = a.views
    t_all = time.perf_counter()
    print("Positions mm in the view's frame (u lateral, v axial, w along the beam), eta/theta/phi/gantry deg, "
          "held-out FOV-grid reprojection px and mm at the isocentre; RMS over views unless said.\n")
    section_methods()
    section_crb()
    section_smooth_flexmap()
    section_step()
    if not a.no_e2e:
        section_e2e()
    section_timing()
    return finish("bench_calibrate", t_all)


if __name__ == "__main__":
    sys.exit(main())
