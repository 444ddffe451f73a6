"""Benchmark: cbctcal FDK against RTK's CPU FDK (itk-rtk), same projections, geometry, volume, threads.

256^3 voxels from 360 projections of 512 x 512 (noise-free line integrals of the cho24 phantom,
ideal orbit), 2 threads. RTK is run with its best threader on this machine: the platform threader
and the TBB threader are both timed and the faster is the baseline. Prints the ratio, the
voxel-view update rate, the agreement and the peak memory of our streamed run.
"""

from __future__ import annotations

import os
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from cbctcal.geometry import Detector, FlexModel, circular_orbit
from cbctcal.phantom import load_phantom
from cbctcal.reconstruct import Volume, _backproject, reconstruct_scan
from cbctcal.simulate import SimulationSettings, simulate_scan
from cbctcal.io import iter_projections

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from tests.conftest import rtk_fdk as rtk_fdk_ref, rtk_geometry  # noqa: E402  (the suite's RTK reference)

N_VIEWS = int(os.environ.get("BENCH_VIEWS", "360"))
N_VOX = int(os.environ.get("BENCH_VOXELS", "256"))
THREADS = int(os.environ.get("BENCH_THREADS", str(os.cpu_count() or 2)))


def rtk_fdk(projections: np.ndarray, orbit, vol: Volume, threader: str) -> tuple[float, np.ndarray]:
    """RTK's CPU FDK (the test suite's reference call) with the given threader; (seconds, volume)."""
    import itk
    from itk import RTK as rtk

    itk.MultiThreaderBase.SetGlobalDefaultThreader(getattr(itk.MultiThreaderBaseEnums, f"Threader_{threader}"))
    itk.MultiThreaderBase.SetGlobalDefaultNumberOfThreads(THREADS)
    g = rtk_geometry(rtk, orbit)
    t = time.perf_counter()
    out = rtk_fdk_ref(rtk, itk, projections, orbit.detector, vol, g)
    return time.perf_counter() - t, out


def main() -> int:
    import numba

    numba.set_num_threads(THREADS)
    det = Detector(512, 512, 0.8, 0.8)
    orbit = circular_orbit(N_VIEWS, det)
    vol = Volume.centred((N_VOX,) * 3, 0.5)
    with tempfile.TemporaryDirectory() as d:
        scan = Path(d) / "scan.h5"
        simulate_scan(scan, load_phantom("cho24"), orbit, FlexModel(name="none"),
                      SimulationSettings(noise=False, kind="line_integral"), command="bench")
        projections = np.concatenate([b for _, b in iter_projections(scan, chunk=32)])
        # compile (or load) the kernel outside the timing
        _backproject(np.zeros((2, 2, 2), np.float32), projections[:1], np.tile(np.eye(3, 4), (1, 1, 1)),
                     np.zeros(3), np.ones(3))
        base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        tracemalloc.start()
        t = time.perf_counter()
        ours, _ = reconstruct_scan(scan, orbit, vol, chunk=16)
        t_ours = time.perf_counter() - t
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    results = {}
    for threader in ("Platform", "TBB"):
        results[threader] = rtk_fdk(projections, orbit, vol, threader)
    best = min(results, key=lambda k: results[k][0])
    t_rtk, ref = results[best]
    c = slice(int(0.1 * N_VOX), int(0.9 * N_VOX))
    rel = float(np.linalg.norm(ours[c, c, c] - ref[c, c, c]) / np.linalg.norm(ref[c, c, c]))
    updates = vol.n_voxels * N_VIEWS / 1e6
    vol_mb = vol.n_voxels * 4 / 1e6
    chunk_mb = 16 * det.n_u * det.n_v * 4 / 1e6
    print(f"FDK {N_VOX}^3 voxels from {N_VIEWS} x 512x512 projections, {THREADS} threads")
    for k, (tk, _) in results.items():
        print(f"  RTK FDKConeBeamReconstructionFilter, {k:8s} threader: {tk:6.1f} s  ({updates / tk:7.0f} Mvoxel-view/s)")
    print(f"  cbctcal reconstruct (streamed, chunks of 16 views):  {t_ours:6.1f} s  ({updates / t_ours:7.0f} Mvoxel-view/s)")
    print(f"  ratio cbctcal / RTK ({best}, the faster): {t_ours / t_rtk:.2f}   target <= 1.0, aim 0.5")
    print(f"  agreement ||ours - rtk|| / ||rtk|| over the central 80 %: {rel:.2e}")
    print(f"  peak traced memory {peak / 1e6:.0f} MB vs 2 x (volume {vol_mb:.0f} MB + chunk {chunk_mb:.0f} MB) = "
          f"{2 * (vol_mb + chunk_mb):.0f} MB; RSS grew {max(0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base_rss) / 1e3:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
