"""Benchmark of `cbctcal compare`'s verdicts with uncertainty (issue 23): false alarms and power.

Run: .venv/bin/python bench/bench_compare.py [--views 36] [--size 256] [--pitch 1.6] [--scans 21]
     [--changed 5] [--i0 5e3 1e4 3e4 1e5]
Exit status 1 if a target of the issue is not met.

End to end, every scan: `simulate_scan` (cho24 placed off-centre and tilted, the linac flexmap
without its per-view jitter, so that every scan of one machine has the very same geometry and only
the Poisson noise differs: its seed) -> `detect_scan` with the drawing -> `calibrate` refine and
smooth from the same detections -> `compare_orbits` with both flexmaps' covariances, as
`cbctcal compare` runs it (default tolerances 0.5 mm / 0.1 deg, 15 deg smoothing, rigid alignment).

* **False alarms**: at each I0, ``--scans`` N scans of one machine (independent noise); every
  pair (i < j; baseline i, tonight j) is compared: N(N-1)/2 pairs (210 for N = 21). The pairs share
  scans, so they are not independent (disjoint pairs would need 400 scans per I0); each is a valid
  same-machine pair, so the rate is unbiased, its spread is larger than binomial. Target: DRIFT in
  <= 1 % of the pairs; INCONCLUSIVE is counted and reported apart. Also printed: the calibration of
  the stated errors over every pair, gating quantity and view (the RMS of smoothed drift / its
  standard error, <= 1 when the errors are not understated, and the share beyond 2.576), and
  "old DRIFT": the pairs the compare before issue 23 called DRIFT (a gating value over its
  tolerance, errors ignored).
* **Power**: at I0 >= 1e4, for each of detector u / v, source u / v, theta, phi, eta, SID
  (source_w) and SDD (detector_w), ``--changed`` m scans of the machine with that FlexModel
  offset moved by 1.6 x the tolerance (0.8 mm, 0.16 deg), each compared against the N baselines:
  N m pairs. Target: DRIFT in >= 99 % of them, naming that quantity and no other (the reprojection
  shift, a composite, is not counted as another; SID / SDD are along the beam and decide only with
  ``strict``, which they are compared with, accepting ``rtk_sid`` / ``rtk_sdd`` as their names) in
  >= 95 %. The alignment that takes out the phantom's placement also takes out the part of a
  constant offset that a rigid motion mimics (a lateral source offset is mostly a gantry-angle
  offset; axial offsets of source and panel partly an axial shift): the power is therefore also
  printed for a phantom in a fixed mount (``align=False``; every scan here has the same pose) for
  those three (for the others it reads as with the alignment: measured once, 2026-12-24).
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
from cbctcal.compare import DEFAULT_TOL_DEG, DEFAULT_TOL_MM, compare_orbits, covariances
from cbctcal.detect import detect_scan
from cbctcal.geometry import Detector, FlexModel, circular_orbit
from cbctcal.phantom import Pose, load_phantom
from cbctcal.simulate import SimulationSettings, simulate_scan

POSE = Pose((1.5, -2.0, 3.0), (0.4, 0.0, -0.3))
METHODS = ("refine", "smooth")
#: the changes that the rigid alignment partly takes out (power also shown with align=False)
FIXED_MOUNT = ("detector_v", "source_u", "source_v")
#: channel changed -> (compare's name, the names accepted as "that quantity", strict)
POWER = {"detector_u": ("detector_u", {"detector_u"}, False), "detector_v": ("detector_v", {"detector_v"}, False),
         "source_u": ("source_u", {"source_u"}, False), "source_v": ("source_v", {"source_v"}, False),
         "theta": ("theta", {"theta"}, False), "phi": ("phi", {"phi"}, False), "eta": ("eta", {"eta"}, False),
         "source_w": ("SID", {"source_w", "rtk_sid"}, True), "detector_w": ("SDD", {"detector_w", "rtk_sdd"}, True)}


def machine(change: str | None = None) -> FlexModel:
    """The linac flexmap without jitter (one fixed geometry), optionally with one offset moved by 1.6 x tol."""
    base = FlexModel.preset("linac")
    fm = FlexModel({k: type(c)(**{**c.to_dict(), "jitter": 0.0}) for k, c in base.channels.items()}, name="linac")
    if change is not None:
        tol = DEFAULT_TOL_DEG if change in ("eta", "theta", "phi") else DEFAULT_TOL_MM
        fm = fm.set(change, offset=fm.channels[change].offset + 1.6 * tol)
    return fm


def scan(tmp: Path, det: Detector, n: int, flex: FlexModel, i0: float, seed: int) -> dict:
    """One scan end to end: its refine and smooth calibrations (orbit, nominal, measured views, covariances)."""
    path = tmp / f"s{seed}.h5"
    simulate_scan(path, load_phantom("cho24").with_pose(POSE), circular_orbit(n, det), flex,
                  SimulationSettings(i0=i0, seed=seed), force=True)
    d, info = detect_scan(path, phantom=load_phantom("cho24"))
    path.unlink()
    drawing = load_phantom("cho24")
    out = {}
    for m in METHODS:
        r = calibrate(d.uv, d.sigma, d.labels, drawing.world_bbs(), info.nominal, method=m, view_ok=d.view_ok,
                      phantom=drawing)
        out[m] = {"orbit": r.orbit, "nominal": r.nominal, "good": (np.asarray(r.fits.flags) & BAD_FLAGS) == 0,
                  "cov": covariances(r.fits.std, r.fits.corr), "correlated": m == "smooth"}
    return out


def compare(a: dict, b: dict, strict: bool = False, align: bool = True):
    return compare_orbits(a["orbit"], a["nominal"], b["orbit"], b["nominal"], base_good=a["good"],
                          tonight_good=b["good"], base_cov=a["cov"], tonight_cov=b["cov"],
                          base_correlated=a["correlated"], tonight_correlated=b["correlated"], strict=strict,
                          align=align)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=36)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--pitch", type=float, default=1.6)
    ap.add_argument("--scans", type=int, default=21, help="scans of the unchanged machine per I0")
    ap.add_argument("--changed", type=int, default=5, help="scans per changed quantity and I0")
    ap.add_argument("--i0", type=float, nargs="+", default=[5e3, 1e4, 3e4, 1e5])
    ap.add_argument("--no-power", action="store_true", help="the false alarms only")
    args = ap.parse_args(argv)
    det = Detector(args.size, args.size, args.pitch, args.pitch)
    t_start = time.perf_counter()
    ok = True
    print(f"== compare with uncertainty: {args.views} views of {args.size}^2 at {args.pitch} mm, cho24, linac "
          f"flexmap without jitter; tolerances {DEFAULT_TOL_MM} mm / {DEFAULT_TOL_DEG} deg, 99 % one-sided, "
          "Sidak-corrected ==")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base = {}
        print("\n-- false alarms: every pair of scans of one machine (independent Poisson noise)")
        print(f"{'I0':>8} {'method':<7} {'pairs':>5} {'DRIFT':>6} {'rate':>6} {'INCONCL':>7} {'rate':>6} {'PASS':>5} "
              f"{'other':>5} {'old DRIFT':>9} {'z-RMS':>6} {'>2.58':>6} {'z':>5}   noisiest (median error / tol)")
        for i0 in args.i0:
            t0 = time.perf_counter()
            base[i0] = [scan(tmp, det, args.views, machine(), i0, 1000 + k) for k in range(args.scans)]
            t_scan = time.perf_counter() - t0
            for m in METHODS:
                counts = {"drift": 0, "inconclusive": 0, "pass": 0, "other": 0}
                old = 0  # what the compare before issue 23 said: DRIFT when a gating value is over its tolerance
                zs, ratios = [], {}
                z = float("nan")
                for i in range(args.scans):
                    for j in range(i + 1, args.scans):
                        c = compare(base[i0][i][m], base[i0][j][m])
                        s = c.summary
                        counts[s.verdict if s.verdict in counts else "other"] += 1
                        old += any(ch.decides_verdict and "verdict" in ch.details and ch.value > ch.tolerance
                                   for ch in s.checks)
                        z = s.confidence["z"]
                        for ch in s.checks:
                            if ch.decides_verdict and ch.name in c.smoothed:
                                zs.append(c.smoothed[ch.name] / np.maximum(c.smoothed_err[ch.name], 1e-12))
                                ratios.setdefault(ch.name, []).append(ch.details["error"] / ch.tolerance)
                n = sum(counts.values())
                zz = np.concatenate(zs)
                worst = sorted(((float(np.median(v)), k) for k, v in ratios.items()), reverse=True)[:3]
                rate = counts["drift"] / n
                ok &= rate <= 0.01
                print(f"{i0:>8.0e} {m:<7} {n:>5} {counts['drift']:>6} {100 * rate:>5.1f}% {counts['inconclusive']:>7} "
                      f"{100 * counts['inconclusive'] / n:>5.1f}% {counts['pass']:>5} {counts['other']:>5} {old:>9} "
                      f"{np.sqrt(np.mean(zz ** 2)):>6.2f} {100 * np.mean(np.abs(zz) > 2.576):>5.2f}% {z:>5.2f}   "
                      + ", ".join(f"{k} {r:.2f}" for r, k in worst)
                      + ("" if rate <= 0.01 else "   <- target DRIFT <= 1 % missed"))
            print(f"         ({args.scans} scans in {t_scan:.0f} s)")
        if not args.no_power:
            print("\n-- power: one FlexModel offset moved by 1.6 x the tolerance, against each baseline scan")
            print(f"{'I0':>8} {'method':<7} {'change':<10} {'pairs':>5} {'DRIFT':>6} {'named only it':>13} "
                  f"{'INCONCL':>7} {'PASS':>5}   median value +/- error of the quantity | fixed mount (--no-align): "
                  "DRIFT, named only it")
        for i0 in [x for x in args.i0 if x >= 1e4 and not args.no_power]:
            for ch, (label, names, strict) in POWER.items():
                tonight = [scan(tmp, det, args.views, machine(ch), i0, 5000 + k) for k in range(args.changed)]
                for m in METHODS:
                    n = drift = only = inc = pas = 0
                    vals, errs = [], []
                    na_drift = na_only = 0
                    for b in base[i0]:
                        for t in tonight:
                            c = compare(b[m], t[m], strict=strict)
                            s = c.summary
                            n += 1
                            drift += s.verdict == "drift"
                            inc += s.verdict == "inconclusive"
                            pas += s.verdict == "pass"
                            named = set(s.failed) - {"reprojection_shift"}
                            only += s.verdict == "drift" and bool(named) and named <= names
                            q = next(x for x in s.checks if x.name == sorted(names)[-1 if strict else 0])
                            vals.append(q.value)
                            errs.append(q.details["error"])
                            if ch in FIXED_MOUNT:
                                s2 = compare(b[m], t[m], strict=strict, align=False).summary
                                named2 = set(s2.failed) - {"reprojection_shift"}
                                na_drift += s2.verdict == "drift"
                                na_only += s2.verdict == "drift" and bool(named2) and named2 <= names
                    good = drift / n >= 0.99 and only / n >= 0.95
                    ok &= good
                    print(f"{i0:>8.0e} {m:<7} {label:<10} {n:>5} {100 * drift / n:>5.0f}% {100 * only / n:>12.0f}% "
                          f"{inc:>7} {pas:>5}   {np.median(vals):.3g} +/- {np.median(errs):.2g}"
                          + (f" | {100 * na_drift / n:.0f}%, {100 * na_only / n:.0f}%" if ch in FIXED_MOUNT else "")
                          + ("" if good else "   <- target missed"))
    print(f"\nwall time {time.perf_counter() - t_start:.0f} s")
    print("all targets met" if ok else "a target of issue 23 is not met")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
