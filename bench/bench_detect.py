"""Benchmark of `cbctcal detect` against the simulator's truth (issue 3).

1. Accuracy of isolated BBs: bias and RMS (px) of the detected centres against /truth/bb_uv, for
   I0 in {1e4, 1e5, 1e6, noise-free}, default geometry (512^2 at 0.8 mm, SID 1000, SDD 1536),
   linac flexmap, 36 views.
2. Labels over full 360-view scans: "linac", "carm", and the phantom 10 mm off the isocentre and
   tilted 2 deg; wrong labels must be 0. Also merged/dropped counts and the detection time
   (issue: 360 projections of 512^2 in under 20 s).

Run: .venv/bin/python bench/bench_detect.py [--views-labels 360] [--views-accuracy 36]
Exit status 1 if a requirement is not met.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cbctcal.detect import detect_scan
from cbctcal.geometry import Detector, FlexModel, circular_orbit
from cbctcal.io import BB_FOUND, BB_MERGED, BB_MISSING, BB_OUTSIDE, BB_REJECTED
from cbctcal.phantom import Pose, load_phantom
from cbctcal.simulate import SimulationSettings, simulate_scan

DET = Detector(512, 512, 0.8, 0.8)


def wrong_labels(uv, status, truth) -> int:
    found = status == BB_FOUND
    d = np.linalg.norm(uv[:, :, None] - truth[:, None], axis=-1)
    own = np.einsum("njj->nj", d)
    other = np.where(np.eye(truth.shape[1], dtype=bool)[None], np.inf, d).min(2)
    return int(np.sum(found & ((own > 1.0) | (other < own))))


def simulate(path, n, flex="linac", i0=1e5, noise=True, pose=None, seed=0):
    ph = load_phantom("cho24")
    if pose is not None:
        ph = ph.with_pose(pose)
    simulate_scan(path, ph, circular_orbit(n, DET), FlexModel.preset(flex),
                  SimulationSettings(i0=i0, noise=noise, seed=seed))
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views-accuracy", type=int, default=36)
    ap.add_argument("--views-labels", type=int, default=360)
    a = ap.parse_args()
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        print(f"1. Accuracy of isolated BBs (default geometry, linac, {a.views_accuracy} views; px)")
        hdr = f"{'I0':>10} {'found':>6} {'bias u':>8} {'bias v':>8} {'RMS u':>7} {'RMS v':>7} {'max':>6} " \
              f"{'sigma':>7} {'z std':>6} {'wrong':>5}  limit"
        print(hdr)
        for i0, noise in ((1e4, True), (1e5, True), (1e6, True), (1e5, False)):
            p = simulate(tmp / f"acc_{i0:g}_{noise}.h5", a.views_accuracy, i0=i0, noise=noise, seed=11)
            det, info = detect_scan(p)
            f = det.status == BB_FOUND
            e = (det.uv - info.truth.bb_uv)[f]
            bias, rms = e.mean(0), np.sqrt((e ** 2).mean(0))
            z = (e / det.sigma[f][:, None]).std()
            w = wrong_labels(det.uv, det.status, info.truth.bb_uv)
            lim_rms = 0.1 if i0 < 5e4 else 0.03
            lim_bias = 0.02
            passed = np.all(np.abs(bias) <= lim_bias) and np.all(rms <= lim_rms) and w == 0
            ok &= bool(passed)
            name = f"{i0:.0e}" if noise else "noise-free"
            print(f"{name:>10} {f.sum():>6} {bias[0]:>8.4f} {bias[1]:>8.4f} {rms[0]:>7.4f} {rms[1]:>7.4f} "
                  f"{np.abs(e).max():>6.3f} {np.median(det.sigma[f]):>7.4f} {z:>6.2f} {w:>5}  "
                  f"|bias|<={lim_bias} RMS<={lim_rms} {'ok' if passed else 'FAIL'}")
        print(f"\n2. Labels over {a.views_labels}-view scans (512^2, I0 = 1e5)")
        print(f"{'scan':>22} {'found':>6} {'merged':>6} {'missing':>7} {'outside':>7} {'rejected':>8} "
              f"{'views ok':>8} {'labelling':>22} {'wrong':>5} {'RMS':>6} {'detect s':>8}")
        cases = (("linac", "linac", None), ("carm", "carm", None),
                 ("offset 10mm + tilt 2deg", "linac", Pose((10.0, 0.0, 0.0), (2.0, 0.0, 0.0))))
        for name, flex, pose in cases:
            p = simulate(tmp / f"lab_{flex}_{pose is not None}.h5", a.views_labels, flex=flex, pose=pose, seed=12)
            t0, c0 = time.perf_counter(), time.process_time()
            det, info = detect_scan(p)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            st = det.status
            w = wrong_labels(det.uv, st, info.truth.bb_uv)
            f = st == BB_FOUND
            rms = float(np.sqrt(np.mean((det.uv - info.truth.bb_uv)[f] ** 2)))
            ok &= w == 0
            print(f"{name:>22} {f.sum():>6} {np.sum(st == BB_MERGED):>6} {np.sum(st == BB_MISSING):>7} "
                  f"{np.sum(st == BB_OUTSIDE):>7} {np.sum(st == BB_REJECTED):>8} "
                  f"{int(det.view_ok.sum()):>4}/{len(st):<3} {det.labelling:>22} {w:>5} {rms:>6.4f} {dt:>8.1f}")
            if det.notes["rejections"]:
                print(f"{'':>22} rejections/fallbacks: {det.notes['rejections']}")
            if a.views_labels >= 300 and flex == "linac" and pose is None:
                speed_ok = dt < 20.0
                load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
                print(f"{'':>22} speed: {len(st)} projections of 512^2 in {dt:.1f} s wall, {dc:.1f} s CPU "
                      f"(one thread; load average {load:.1f}) - {'ok' if speed_ok else 'SLOW'} (limit 20 s wall)")
    print("\nall requirements met" if ok else "\nSOME REQUIREMENTS NOT MET")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
