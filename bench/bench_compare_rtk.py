"""`cbctcal compare` on scans it did not make (issue 23): itk-rtk renders, brought in as a user would.

Every scan: the linac flexmap with its per-view jitter (a real machine jitters: two scans of one
machine never have the very same geometry), rendered by itk-rtk (3 x 3 rays per pixel, Poisson
counts at I0, ``tests/rtk_render.py``) with cho24 placed anew (a few mm and tenths of a degree
apart, turned about its axis), then the command line a user runs: ``cbctcal import`` (the
nominal geometry as an RTK XML), ``cbctcal detect --phantom cho24`` (the layout only: detect finds
the placement), ``cbctcal calibrate --method refine`` and ``--method smooth``, and ``cbctcal
compare BASELINE TONIGHT --json`` with the default tolerances (0.5 mm, 0.1 deg). The truth is read
only by this scorer.

Pairs, each against the same baseline scan, for refine and smooth:

* ``same machine``: another scan of the unchanged machine. Expected: not DRIFT (PASS, or
  INCONCLUSIVE where the noise cannot judge a tolerance).
* ``panel slip u``: the panel moved 0.8 mm laterally (1.6 x the tolerance). Expected: DRIFT naming
  detector_u and nothing else (the reprojection shift aside).
* ``panel slip v``: 0.8 mm along the axis. Expected: DRIFT naming detector_v only.
* ``panel tilt``: theta +0.16 deg. Expected: DRIFT naming theta only.

Run: .venv/bin/python bench/bench_compare_rtk.py [--views 180] [--i0 3e4] [--keep DIR]
Exit status 1 if a pair's verdict is not the expected one. Needs itk-rtk (the ``[dev]`` extra).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # tests/rtk_render.py

from click.testing import CliRunner  # noqa: E402

from cbctcal.cli import main  # noqa: E402
from cbctcal.compare import DEFAULT_TOL_DEG, DEFAULT_TOL_MM  # noqa: E402
from cbctcal.geometry import Detector, circular_orbit  # noqa: E402
from cbctcal.flex import FlexModel, perturb_orbit  # noqa: E402
from cbctcal.phantom import load_phantom  # noqa: E402

DET = Detector(512, 512, 0.8, 0.8)
#: name -> (flexmap channel, offset added, the quantities expected named; None: no drift expected)
PAIRS = {"same machine": (None, 0.0, None),
         "panel slip u": ("detector_u", 1.6 * DEFAULT_TOL_MM, {"detector_u"}),
         "panel slip v": ("detector_v", 1.6 * DEFAULT_TOL_MM, {"detector_v"}),
         "panel tilt": ("theta", 1.6 * DEFAULT_TOL_DEG, {"theta"})}
#: scan -> (placement offset mm, tilt about x deg, turn about the axis deg)
PLACEMENTS = {"baseline": ((1.0, -1.5, 2.0), 0.3, 10.0), "same machine": ((-1.0, 0.5, 0.0), -0.2, 12.0),
              "panel slip u": ((0.5, 1.5, -1.5), 0.1, 8.5), "panel slip v": ((2.0, 0.0, 1.0), -0.4, 11.0),
              "panel tilt": ((-0.5, -1.0, -2.0), 0.2, 9.0)}


def _run(args: list[str]) -> tuple[int, str]:
    r = CliRunner().invoke(main, args)
    return r.exit_code, r.output


def scan_flexmaps(tmp: Path, name: str, change, n_views: int, i0: float, seed: int) -> dict:
    """Render, import, detect, calibrate refine and smooth: the two flexmap paths."""
    from tests.rtk_render import pose_about_axis, render_rtk_scan

    nominal = circular_orbit(n_views, DET)
    flex = FlexModel.preset("linac")
    if change is not None:
        ch, add = change
        flex = flex.set(ch, offset=flex.channels[ch].offset + add)
    true = perturb_orbit(nominal, flex, seed)  # with the per-view jitter
    off, tilt, turn = PLACEMENTS[name]
    placed = load_phantom("cho24").with_pose(pose_about_axis(off, tilt, 0.0, turn))
    work = tmp / name.replace(" ", "_")
    scan = render_rtk_scan(work, true, nominal, placed, rays=3, i0=i0, seed=seed, phantom_arg="cho24")
    bbs = work / "bbs.h5"
    rc, out = _run(["detect", str(scan), "--phantom", "cho24", "-o", str(bbs), "--quiet", "--force"])
    if rc != 0:
        raise SystemExit(f"{name}: detect exit {rc}: {out.strip()}")
    out_paths = {}
    for m in ("refine", "smooth"):
        fm = work / f"{m}.h5"
        rc, out = _run(["calibrate", str(bbs), "--method", m, "-o", str(fm), "--quiet", "--force"])
        if rc != 0:
            raise SystemExit(f"{name}: calibrate {m} exit {rc}: {out.strip()}")
        out_paths[m] = fm
    return out_paths


def main_(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=180)
    ap.add_argument("--i0", type=float, default=3e4)
    ap.add_argument("--keep", type=Path, help="keep the scans and flexmaps here")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    ok = True
    with tempfile.TemporaryDirectory() as td:
        tmp = args.keep or Path(td)
        tmp.mkdir(parents=True, exist_ok=True)
        print(f"== compare on itk-rtk renders through cbctcal import: {args.views} views of 512^2 at 0.8 mm, "
              f"I0 {args.i0:g}, linac flexmap with jitter, cho24 placed anew per scan; tolerances "
              f"{DEFAULT_TOL_MM} mm / {DEFAULT_TOL_DEG} deg ==")
        fms = {"baseline": scan_flexmaps(tmp, "baseline", None, args.views, args.i0, 1)}
        for k, (name, (ch, add, _)) in enumerate(PAIRS.items()):
            fms[name] = scan_flexmaps(tmp, name, None if ch is None else (ch, add), args.views, args.i0, 2 + k)
        print(f"(5 scans rendered, imported, detected and calibrated twice in {time.perf_counter() - t0:.0f} s)")
        print(f"{'pair':<14} {'method':<7} {'exit':>4} {'verdict':<13} {'named':<28} expected   "
              "the changed quantity: orbit mean +/- error (decided by) | worst other gating check")
        for name, (ch, add, expect) in PAIRS.items():
            for m in ("refine", "smooth"):
                rc, out = _run(["compare", str(fms["baseline"][m]), str(fms[name][m]), "--json"])
                s = json.loads(out)
                named = set(s["failed"]) - {"reprojection_shift"}
                good = (s["verdict"] != "drift" and rc == (0 if s["verdict"] == "pass" else 1)) if expect is None \
                    else (s["verdict"] == "drift" and rc == 1 and named == expect)
                ok &= good
                by = {c["name"]: c for c in s["checks"]}
                q = by[ch] if ch else None
                others = [c for c in s["checks"] if c.get("gating") and c["name"] != ch and "lower" in c
                          and c["name"] != "reprojection_shift"]
                worst = max(others, key=lambda c: c["upper"] / c["tolerance"])
                print(f"{name:<14} {m:<7} {rc:>4} {s['verdict'].upper():<13} {', '.join(sorted(named)) or '-':<28} "
                      f"{'no drift' if expect is None else ', '.join(sorted(expect)):<10} "
                      + (f"{q['orbit_mean']:+.3f} +/- {q['orbit_mean_error']:.3f} {q['units']} ({q['decided_by']})"
                         if q else "-")
                      + f" | {worst['name']} {worst['value']:.3g} +/- {worst['error']:.2g} {worst['units']}"
                      + ("" if good else "   <- not the expected verdict"))
    print(f"\nwall time {time.perf_counter() - t0:.0f} s")
    print("all pairs as expected" if ok else "a pair's verdict is not the expected one")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main_())
