"""Benchmark of `cbctcal calibrate`: accuracy of every method against the simulated truth, the
Cramer-Rao bound, the step scenario and the timing. Run: .venv/bin/python bench/bench_calibrate.py

BB centres are the exact projections plus Gaussian noise (no image rendering): this isolates the
calibration from detection. The truth has the phantom placed with an offset and tilt that the
calibration does not know (it works in the phantom's frame); every result is aligned to the truth
by a 6-DOF rigid fit over all views before scoring, and the recovered pose is printed.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from cbctcal.calib.orbit import PHYS_NAMES, cramer_rao
from cbctcal.calibrate import calibrate
from cbctcal.geometry import Detector, FlexModel, Orbit, circular_orbit, perturb_orbit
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
        cells.append(f"{acc[c]['rms']:>8.4g}")
    if t is not None:
        cells.append(f"{t:>6.2f}")
    return " ".join(cells)


def header(extra="time_s"):
    return " ".join([f"{'':<10}"] + [f"{SHORT.get(c, c):>8}" for c in COLS] + [f"{extra:>6}"])


def main():
    t_all = time.perf_counter()
    print("RMS error over 360 views vs truth after 6-DOF alignment: positions mm in the view's frame "
          "(u lateral, v axial, w along the beam), eta/theta/phi/gantry deg, held-out FOV-grid reprojection "
          "px and mm at the isocentre.\n")
    for preset in ("linac", "carm"):
        ph, placed, nom, true, uv, sig = setup(preset, 0.1)
        print(f"== preset {preset!r}, BB noise 0.1 px, {N} views ==")
        print(header())
        crb = cramer_rao(true, placed.world_bbs(), 0.1, nom)
        print(" ".join([f"{'CRB/view':<10}"] + [f"{crb[c]:>8.4g}" for c in PHYS_NAMES] + [f"{'':>8}"] * 2))
        for m in ("single-bb", "cho", "dlt", "refine", "smooth"):
            t = time.perf_counter()
            r = calibrate(uv, sig, ph.bb_labels, ph.world_bbs(), nom, method=m, phantom=ph, truth_orbit=true)
            dt = time.perf_counter() - t
            print(row(m, r.accuracy, dt) + (f"   (order {r.details['order']})" if m == "smooth" else "")
                  + (f"   ({int(np.sum(r.fits.flags & 8 != 0))} views flagged)" if m == "cho" else ""))
            if m == "refine":
                rp = r.accuracy["recovered_pose"]
                print(f"{'':<10} recovered phantom offset {np.round(rp['offset_mm'], 3).tolist()} mm "
                      f"(simulated {list(POSE.offset)}), axis {np.round(rp['axis'], 5).tolist()} "
                      f"(simulated {np.round(POSE.apply_dir([0, 1, 0]), 5).tolist()})")
                s = r.summary
                print(f"{'':<10} orbit: isocentre {np.round(s['isocentre_mm'], 3).tolist()} mm, axis "
                      f"{np.round(s['rotation_axis_direction'], 5).tolist()}, mean SID {s['mean_sid_mm']:.2f}, "
                      f"SDD {s['mean_sdd_mm']:.2f}; phantom axis tilt to rotation axis "
                      f"{s['phantom_pose']['axis_tilt_to_rotation_axis_deg']:.3f} deg")
        print()

    print("== refine vs the Cramer-Rao bound (linac), ratio RMS error / CRB per parameter ==")
    print(" ".join([f"{'sigma_px':<10}"] + [f"{SHORT.get(c, c):>8}" for c in PHYS_NAMES] + [f"{'rep_px':>8}"]))
    for s in (0.0, 0.02, 0.05, 0.1, 0.2):
        ph, placed, nom, true, uv, sig = setup("linac", s)
        r = calibrate(uv, sig, ph.bb_labels, ph.world_bbs(), nom, method="refine", phantom=ph, truth_orbit=true)
        if s == 0:
            print(" ".join([f"{'0 (abs)':<10}"] + [f"{r.accuracy[c]['max']:>8.1e}" for c in PHYS_NAMES]
                           + [f"{r.accuracy['reprojection_px']['rms']:>8.1e}"]) + "   (max abs error, mm/deg)")
            continue
        crb = cramer_rao(true, placed.world_bbs(), s, nom)
        print(" ".join([f"{s:<10g}"] + [f"{r.accuracy[c]['rms'] / crb[c]:>8.3f}" for c in PHYS_NAMES]
                       + [f"{r.accuracy['reprojection_px']['rms']:>8.4f}"]))
    print()

    print("== 1 mm step of the panel along u from gantry 180 deg (linac, 0.1 px) ==")
    print(header())

    def step(p):
        p[N // 2:, 3] += 1.0
        return p

    ph, placed, nom, true, uv, sig = setup("linac", 0.1, seed=2, true_params_edit=step)
    for m in ("refine", "smooth"):
        t = time.perf_counter()
        r = calibrate(uv, sig, ph.bb_labels, ph.world_bbs(), nom, method=m, phantom=ph, truth_orbit=true)
        dt = time.perf_counter() - t
        extra = f"   (steps found at views {r.details['steps_at_views']})" if m == "smooth" else ""
        print(row(m, r.accuracy, dt) + extra)
    print()

    ph, placed, nom, true, uv, sig = setup("linac", 0.1)
    t = time.perf_counter()
    calibrate(uv, sig, ph.bb_labels, ph.world_bbs(), nom, method="refine")
    dt = time.perf_counter() - t
    print(f"timing: refine, {N} views: {dt:.2f} s (target < 10 s) -> {'PASS' if dt < 10 else 'FAIL'}")
    print(f"bench_calibrate total {time.perf_counter() - t_all:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
