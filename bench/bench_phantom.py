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
  * refined:  the drawing with --refine-phantom (default gauge: the drawing's ring separation);
  * refined+d: the same with --known-distance 0 18 D, D the true distance of BBs 0 and 18 (as
    measured with calipers).
Errors are RMS over views after the 6-DOF alignment of each orbit to the truth (as bench_calibrate).
BB errors: 3-D RMS over BBs, in the frame of the orbit's alignment ("orbit frame"; the phantom moves
with its orbit) and after a rigid fit of the BBs alone.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cbctcal.calib.orbit import PHYS_NAMES, PHYS_UNITS, physical_jacobian
from cbctcal.calibrate import calibrate, phantom_accuracy
from cbctcal.detect import DetectSettings, detect_scan
from cbctcal.geometry import FlexModel, circular_orbit
from cbctcal.phantom import load_phantom, phantom_from_dict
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


def stated(r, nominal) -> dict:
    """RMS over good views of each physical quantity's stated standard error (mm, deg)."""
    cov = r.fits.corr * r.fits.std[:, :, None] * r.fits.std[:, None, :]
    g = physical_jacobian(r.orbit.params, nominal)
    cp = np.einsum("nai,nij,nbj->nab", g, cov, g)
    ok = np.all(np.isfinite(cp.reshape(len(cp), -1)), 1)
    sd = np.sqrt(np.mean(np.diagonal(cp[ok], axis1=1, axis2=2), 0))
    return {n: float(sd[i] * (180 / np.pi if PHYS_UNITS[i] == "rad" else 1.0)) for i, n in enumerate(PHYS_NAMES)}


def header():
    return " ".join([f"{'':<10}"] + [f"{SHORT.get(c, c):>8}" for c in COLS] + [f"{'bb_orb':>8} {'bb_rig':>8} {'time_s':>6}"])


def row(name, r, t, bb=None):
    cells = [f"{name:<10}"] + [f"{r.accuracy[c]['rms']:>8.4g}" for c in COLS]
    cells += [f"{bb['orbit_frame']['rms']:>8.4f}" if bb else f"{'':>8}", f"{bb['rigid']['rms']:>8.4f}" if bb else f"{'':>8}"]
    return " ".join(cells) + f" {t:>6.1f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=360)
    a = ap.parse_args()
    n = a.views
    t_all = time.perf_counter()
    drawing = load_phantom("cho24")
    with tempfile.TemporaryDirectory() as tmp:
        for rms, seed in ((0.2, 31), (0.5, 32)):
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
                    al = r.accuracy["alignment"]
                    bb = phantom_accuracy(r.phantom_measured["points"], true_world, al["matrix"], al["translation_mm"])
                res[name] = (r, bb, dt)
                print(row(name, r, dt, bb))
            ref = res["perfect"][0].accuracy
            for name in ("refined", "refined+d"):
                r, bb, dt = res[name]
                q = {c: r.accuracy[c]["rms"] / ref[c]["rms"] for c in COLS}
                print(" ".join([f"{name + '/p':<10}"] + [f"{q[c]:>8.3f}" for c in COLS]))
            sb_p, sb_r = stated(res["perfect"][0], info.nominal), stated(res["refined+d"][0], info.nominal)
            print(" ".join([f"{'bound r/p':<10}"] + [f"{sb_r[c] / sb_p[c]:>8.3f}" for c in PHYS_NAMES])
                  + "   (stated std, refined+d / perfect: the price of not knowing the BBs)")
            r, bb, dt = res["refined+d"]
            rep = r.details["phantom_refinement"]
            worst = max(res["refined+d"][0].accuracy[c]["rms"] / ref[c]["rms"] for c in COLS)
            print(f"{'':<10} BB positions (refined+d): {bb['orbit_frame']['rms']:.4f} mm RMS in the orbit frame, "
                  f"{bb['rigid']['rms']:.4f} rigid, {bb['similarity']['rms']:.4f} similarity (target 0.02) -> "
                  f"{check(f'BBs 0.02 mm ({rms:g} mm)', bb['orbit_frame']['rms'] <= 0.02)}; stated std median "
                  f"{rep['bb_std_median_mm']:.4f} mm")
            print(f"{'':<10} flexmap vs perfect phantom (refined+d), worst ratio {worst:.2f} (target <= 1.10) -> "
                  f"{check(f'flexmap within 10 % ({rms:g} mm)', worst <= 1.10)}")
            rr = res["refined"][1]
            print(f"{'':<10} default gauge (ring separation as drawn): BBs {rr['orbit_frame']['rms']:.4f} mm orbit frame, "
                  f"{rr['similarity']['rms']:.4f} similarity; the true ring separation is "
                  f"{np.linalg.norm(truth_ph.bb_positions[12:24].mean(0) - truth_ph.bb_positions[:12].mean(0)):.4f} mm")
            print(f"{'':<10} refine-phantom: excluded {rep['excluded_observations']} observations, BBs not fitting "
                  f"{rep['bbs_not_fitting']}, views not fitting {rep['views_not_fitting'][:10]}; "
                  f"time {dt:.1f} s for {n} views x 25 BBs (target < 60 s) -> {check(f'speed ({rms:g} mm)', dt < 60)}")
            print()
    return finish("bench_phantom", t_all)


if __name__ == "__main__":
    sys.exit(main())
