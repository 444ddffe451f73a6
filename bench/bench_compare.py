"""Benchmark of `cbctcal compare`'s verdicts with uncertainty (issue 23): false alarms and power.

Run: .venv/bin/python bench/bench_compare.py [--views 180] [--size 512] [--pitch 0.8] [--scans 21]
     [--changed 4] [--against 10] [--i0 5e3 1e4 3e4 1e5] [--power-i0 1e4 1e5] [--jobs 2]
Exit status 1 if a target of the issue is not met.

End to end, every scan: `simulate_scan` (cho24 placed anew for every scan, off-centre and tilted:
+/- 2 mm and +/- 0.5 deg about a placement, as a phantom set up again each night; the linac
flexmap without its per-view jitter, so that every scan of one machine has the very same geometry
and only the placement and the Poisson noise differ) -> `detect_scan` with the drawing (it finds
the placement) -> `calibrate` refine and smooth from the same detections -> `compare_orbits` with
both flexmaps' covariances, as `cbctcal compare` runs it (default tolerances 0.5 mm / 0.1 deg,
15 deg smoothing, the rigid alignment). The scan: 180 views of 512^2 at 0.8 mm (a kV panel read
out 2 x 2 binned, half the views of a clinical linac CBCT).

* **False alarms**: at each I0, ``--scans`` N scans of one machine; every pair (i < j; baseline i,
  tonight j) is compared: N(N-1)/2 pairs (210 for N = 21). The pairs share scans, so they are not
  independent; each is a valid same-machine pair, so the rate is unbiased, its spread larger than
  binomial. Target: DRIFT in <= 1 % of the pairs; INCONCLUSIVE counted and reported apart. Also
  printed: the calibration of the stated errors over every pair and gating quantity, per view
  (smoothed drift / its error: RMS <= 1 when the errors are not understated, share beyond 2.576)
  and of the orbit means (the second look for a drift), and "old DRIFT": the pairs the compare
  before issue 23 called DRIFT (a gating value over its tolerance, errors ignored).
* **Power**: at each ``--power-i0``, for each of detector u / v, theta, phi, eta, SID (source_w)
  and SDD (detector_w), ``--changed`` m scans of the machine with that FlexModel offset moved by
  1.6 x the tolerance (0.8 mm, 0.16 deg), each compared against ``--against`` baselines. Target:
  DRIFT in >= 99 % of them, naming that quantity and no other (the reprojection shift, a composite,
  is not counted as another; SID / SDD are the positions along the beam, source_w / detector_w,
  judged for a drift by default) in >= 95 %.
  The source's lateral and axial positions: a constant offset of them *is* the frame the parts are
  compared in (between two scans of a placed phantom it cannot be told from the panel moving the
  other way: cbctcal.compare._align_parts), so the source's change is a second harmonic of
  amplitude 1.6 x the tolerance (a bearing run-out or arm torsion), and the constant offsets are
  printed too, with what they read as (not a target).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cbctcal.calib.common import BAD_FLAGS
from cbctcal.calibrate import calibrate
from cbctcal.compare import DEFAULT_TOL_DEG, DEFAULT_TOL_MM, DriftDetails, compare_orbits, covariances
from cbctcal.detect import detect_scan
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel
from cbctcal.phantom import Pose, load_phantom
from cbctcal.simulate import SimulationSettings, simulate_scan

POSE = Pose((1.5, -2.0, 3.0), (0.4, 0.0, -0.3))
METHODS = ("refine", "smooth")
#: change -> (compare's name, the names accepted as "that quantity", strict, a target)
POWER = {"detector_u": ("detector_u", {"detector_u"}, False, True),
         "detector_v": ("detector_v", {"detector_v"}, False, True),
         "source_u~2": ("source_u", {"source_u"}, False, True), "source_v~2": ("source_v", {"source_v"}, False, True),
         "theta": ("theta", {"theta"}, False, True), "phi": ("phi", {"phi"}, False, True),
         "eta": ("eta", {"eta"}, False, True),
         "source_w": ("SID", {"source_w"}, False, True),
         "detector_w": ("SDD", {"detector_w"}, False, True),
         "source_u": ("source_u=", {"source_u"}, False, False), "source_v": ("source_v=", {"source_v"}, False, False)}


def machine(change: str | None = None) -> FlexModel:
    """The linac flexmap without jitter (one fixed geometry), optionally with one channel moved by
    1.6 x tol: its offset, or (``name~2``) its second cosine harmonic."""
    base = FlexModel.preset("linac")
    fm = FlexModel({k: type(c)(**{**c.to_dict(), "jitter": 0.0}) for k, c in base.channels.items()}, name="linac")
    if change is not None:
        ch = change.split("~")[0]
        tol = DEFAULT_TOL_DEG if ch in ("eta", "theta", "phi") else DEFAULT_TOL_MM
        c = fm.channels[ch]
        if change.endswith("~2"):
            cos = list(c.cos) + [0.0] * max(0, 2 - len(c.cos))
            cos[1] += 1.6 * tol
            fm = fm.set(ch, cos=cos)
        else:
            fm = fm.set(ch, offset=c.offset + 1.6 * tol)
    return fm


def placement(seed: int) -> Pose:
    """The phantom set up again: +/- 2 mm and +/- 0.5 deg (uniform) about :data:`POSE`."""
    r = np.random.default_rng(seed + 77_000)
    return Pose(tuple(np.add(POSE.offset, r.uniform(-2, 2, 3))), tuple(np.add(POSE.tilt_deg, r.uniform(-0.5, 0.5, 3))))


def scan(job) -> dict:
    """One scan end to end: its refine and smooth calibrations (orbit, nominal, measured views, covariances)."""
    tmp, size, pitch, n, change, i0, seed = job
    det = Detector(size, size, pitch, pitch)
    path = Path(tmp) / f"s{seed}_{change}_{i0:g}.h5"
    simulate_scan(path, load_phantom("cho24").with_pose(placement(seed)), circular_orbit(n, det), machine(change),
                  SimulationSettings(i0=i0, seed=seed), force=True)
    d, info = detect_scan(path, phantom=load_phantom("cho24"))
    path.unlink()
    drawing = load_phantom("cho24")
    out = {}
    for m in METHODS:
        r = calibrate(d.uv, d.sigma, d.labels, drawing.world_bbs(), info.nominal, method=m, view_ok=d.view_ok,
                      phantom=drawing)
        out[m] = {"orbit": r.orbit, "nominal": r.nominal, "good": (np.asarray(r.fits.flags) & BAD_FLAGS) == 0,
                  "cov": covariances(r.fits.std, r.fits.corr), "correlated": m == "smooth", "shared": r.fits.shared}
    return out


def compare(a: dict, b: dict, strict: bool = False, align: bool = True):
    return compare_orbits(a["orbit"], a["nominal"], b["orbit"], b["nominal"], base_good=a["good"],
                          tonight_good=b["good"], base_cov=a["cov"], tonight_cov=b["cov"],
                          base_correlated=a["correlated"], tonight_correlated=b["correlated"], strict=strict,
                          align=align, base_shared=a["shared"], tonight_shared=b["shared"])


def _pair(job) -> dict:
    """One comparison, reduced to what the tables need."""
    a, b, strict, names = job
    c = compare(a, b, strict=strict)
    s = c.summary
    gating = [ch for ch in s.checks if ch.decides_verdict and ch.name in c.smoothed]
    out = {"verdict": s.verdict, "failed": set(s.failed) - {"reprojection_shift"},
           "old": any(ch.decides_verdict and isinstance(ch.details, DriftDetails) and ch.value > ch.tolerance
                      for ch in s.checks),
           "z": np.concatenate([c.smoothed[ch.name] / np.maximum(c.smoothed_err[ch.name], 1e-12) for ch in gating]),
           "zm": np.array([ch.details.orbit_mean / max(ch.details.orbit_mean_error, 1e-12) for ch in gating]),
           "ratio": {ch.name: ch.details.error / ch.tolerance for ch in gating}}
    if names:
        by = {ch.name: ch for ch in s.checks}
        q = by[sorted(names)[-1 if strict else 0]]
        out["value"], out["error"] = q.details.orbit_mean, q.details.orbit_mean_error
        out["by"] = q.details.decided_by
        mean = {k: by[k].details.orbit_mean for k in ("detector_u", "detector_v", "phi", "theta")}
        out["reads"] = mean
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=180)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--pitch", type=float, default=0.8)
    ap.add_argument("--scans", type=int, default=21, help="scans of the unchanged machine per I0")
    ap.add_argument("--changed", type=int, default=4, help="scans per changed quantity and I0")
    ap.add_argument("--against", type=int, default=10, help="baselines each changed scan is compared with")
    ap.add_argument("--i0", type=float, nargs="+", default=[5e3, 1e4, 3e4, 1e5])
    ap.add_argument("--power-i0", type=float, nargs="+", default=[1e4, 1e5])
    ap.add_argument("--no-power", action="store_true", help="the false alarms only")
    ap.add_argument("--no-false-alarms", action="store_true", help="the power only")
    ap.add_argument("--only", nargs="+", choices=sorted(POWER), help="these changes only (power)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes")
    args = ap.parse_args(argv)
    from concurrent.futures import ProcessPoolExecutor

    t_start = time.perf_counter()
    ok = True
    print(f"== compare with uncertainty: {args.views} views of {args.size}^2 at {args.pitch} mm, cho24 placed anew "
          f"each scan, linac flexmap without jitter; tolerances {DEFAULT_TOL_MM} mm / {DEFAULT_TOL_DEG} deg, 99 % "
          "one-sided, Sidak-corrected ==")
    with tempfile.TemporaryDirectory() as tmp, ProcessPoolExecutor(args.jobs) as pool:
        geo = (tmp, args.size, args.pitch, args.views)
        base = {}
        print("\n-- false alarms: every pair of scans of one machine (placement and Poisson noise independent)")
        print(f"{'I0':>8} {'method':<7} {'pairs':>5} {'DRIFT':>6} {'rate':>6} {'INCONCL':>7} {'rate':>6} {'PASS':>5} "
              f"{'other':>5} {'old DRIFT':>9} {'z-RMS':>6} {'>2.58':>6} {'mean z-RMS':>10} {'>2.58':>6}   "
              "noisiest (median error / tol)")
        for i0 in [] if args.no_false_alarms else args.i0:
            t0 = time.perf_counter()
            base[i0] = list(pool.map(scan, [(*geo, None, i0, 1000 + k) for k in range(args.scans)]))
            t_scan = time.perf_counter() - t0
            for m in METHODS:
                jobs = [(base[i0][i][m], base[i0][j][m], False, None)
                        for i in range(args.scans) for j in range(i + 1, args.scans)]
                res = list(pool.map(_pair, jobs, chunksize=8))
                counts = {"drift": 0, "inconclusive": 0, "pass": 0, "other": 0}
                for r in res:
                    counts[r["verdict"] if r["verdict"] in counts else "other"] += 1
                old = sum(r["old"] for r in res)
                zz = np.concatenate([r["z"] for r in res])
                zm = np.concatenate([r["zm"] for r in res])
                ratios: dict = {}
                for r in res:
                    for k, v in r["ratio"].items():
                        ratios.setdefault(k, []).append(v)
                n = len(res)
                worst = sorted(((float(np.median(v)), k) for k, v in ratios.items()), reverse=True)[:3]
                rate = counts["drift"] / n
                ok &= rate <= 0.01
                print(f"{i0:>8.0e} {m:<7} {n:>5} {counts['drift']:>6} {100 * rate:>5.1f}% {counts['inconclusive']:>7} "
                      f"{100 * counts['inconclusive'] / n:>5.1f}% {counts['pass']:>5} {counts['other']:>5} {old:>9} "
                      f"{np.sqrt(np.mean(zz ** 2)):>6.2f} {100 * np.mean(np.abs(zz) > 2.576):>5.2f}% "
                      f"{np.sqrt(np.mean(zm ** 2)):>10.2f} {100 * np.mean(np.abs(zm) > 2.576):>5.2f}%   "
                      + ", ".join(f"{k} {r:.2f}" for r, k in worst)
                      + ("" if rate <= 0.01 else "   <- target DRIFT <= 1 % missed"))
            print(f"         ({args.scans} scans in {t_scan:.0f} s)", flush=True)
        if not args.no_power:
            print(f"\n-- power: one quantity moved by 1.6 x the tolerance; {args.changed} scans, each against "
                  f"{args.against} baselines")
            print(f"{'I0':>8} {'method':<7} {'change':<10} {'pairs':>5} {'DRIFT':>6} {'named only it':>13} "
                  f"{'INCONCL':>7} {'PASS':>5}  by mean  orbit mean +/- error | what else it was named")
        for i0 in [x for x in args.power_i0 if not args.no_power]:
            if i0 not in base:
                base[i0] = list(pool.map(scan, [(*geo, None, i0, 1000 + k) for k in range(args.against)]))
            for ch, (label, names, strict, target) in POWER.items():
                if args.only and ch not in args.only:
                    continue
                tonight = list(pool.map(scan, [(*geo, ch, i0, 5000 + k) for k in range(args.changed)]))
                for m in METHODS:
                    jobs = [(b[m], t[m], strict, names) for b in base[i0][:args.against] for t in tonight]
                    res = list(pool.map(_pair, jobs, chunksize=4))
                    n = len(res)
                    drift = sum(r["verdict"] == "drift" for r in res)
                    only = sum(r["verdict"] == "drift" and bool(r["failed"]) and r["failed"] <= names for r in res)
                    inc = sum(r["verdict"] == "inconclusive" for r in res)
                    pas = sum(r["verdict"] == "pass" for r in res)
                    by_mean = sum(r["by"] == "orbit mean" for r in res if r["verdict"] == "drift")
                    others: dict = {}
                    for r in res:
                        for k in r["failed"] - names:
                            others[k] = others.get(k, 0) + 1
                    good = drift / n >= 0.99 and only / n >= 0.95
                    if target:
                        ok &= good
                    reads = "" if target else " reads as " + ", ".join(
                        f"{k} {np.median([r['reads'][k] for r in res]):+.3f}" for k in ("detector_u", "detector_v", "phi"))
                    print(f"{i0:>8.0e} {m:<7} {label:<10} {n:>5} {100 * drift / n:>5.0f}% {100 * only / n:>12.0f}% "
                          f"{inc:>7} {pas:>5}  {by_mean:>7}  {np.median([r['value'] for r in res]):+.3g} +/- "
                          f"{np.median([r['error'] for r in res]):.2g} | "
                          + (", ".join(f"{k} {v}" for k, v in sorted(others.items(), key=lambda x: -x[1])[:3]) or "-")
                          + reads + ("" if good or not target else "   <- target missed")
                          + ("" if target else "   (not a target: the frame)"), flush=True)
    print(f"\nwall time {time.perf_counter() - t_start:.0f} s")
    print("all targets met" if ok else "a target of issue 23 is not met")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
