"""Benchmark: `cbctcal simulate` for 360 views of 512 x 512 with the default phantom and wire.

Baseline, measured in the same run: RTK's analytic ray-ellipsoid projector
(``RayEllipsoidIntersectionImageFilter``, itk-rtk) drawing only the 25 BBs, full frame, one ray per
pixel (no supersampling, no tube, no wire), on a subset of the views and scaled to 360. Ours renders
more (BBs 8x8-supersampled, tube, wire finely supersampled at its edges, Poisson noise, gzip writing).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path


from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.phantom import load_phantom
from cbctcal.simulate import SimulationSettings, line_integrals, simulate_scan

N_VIEWS = 360
RTK_VIEWS = int(os.environ.get("BENCH_RTK_VIEWS", "36"))


sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from tests.conftest import rtk_bb_projections, rtk_geometry  # noqa: E402  (the suite's RTK reference)


def ours(tmp: Path) -> float:
    det = Detector(512, 512, 0.8, 0.8)
    nominal = circular_orbit(N_VIEWS, det)
    ph = load_phantom("cho24")
    line_integrals(nominal[:1], ph)  # compile / load the kernel cache outside the timing
    t = time.perf_counter()
    simulate_scan(tmp / "bench.h5", ph, nominal, FlexModel.preset("linac"), SimulationSettings(), command="bench")
    return time.perf_counter() - t


def rtk_baseline() -> float:
    import itk
    from itk import RTK as rtk

    det = Detector(512, 512, 0.8, 0.8)
    orbit = perturb_orbit(circular_orbit(RTK_VIEWS, det), FlexModel.preset("linac"))
    ph = load_phantom("cho24")
    g = rtk_geometry(rtk, orbit)
    t = time.perf_counter()
    rtk_bb_projections(rtk, itk, orbit, ph, g)
    return (time.perf_counter() - t) * N_VIEWS / RTK_VIEWS


def main() -> int:
    with tempfile.TemporaryDirectory() as d:
        t_ours = ours(Path(d))
        size = (Path(d) / "bench.h5").stat().st_size
    t_rtk = rtk_baseline()
    print(f"simulate, {N_VIEWS} views of 512x512, cho24 with tube and wire, I0 1e5, linac flexmap ({os.cpu_count()} cores)")
    print(f"  cbctcal simulate (render + noise + write, {size / 1e6:.0f} MB): {t_ours:7.1f} s   target < 20 s: "
          f"{'PASS' if t_ours < 20 else 'FAIL'}")
    print(f"  baseline RTK RayEllipsoidIntersection, BBs only, 1 ray/px ({RTK_VIEWS} views, scaled): {t_rtk:7.1f} s")
    print(f"  ratio cbctcal / RTK baseline: {t_ours / t_rtk:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
