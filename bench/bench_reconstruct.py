"""Benchmark: cbctcal FDK against RTK's CPU FDK (itk-rtk), same projections, geometry, volume, threads.

256^3 voxels from 360 projections of 512 x 512 (noise-free line integrals of the cho24 phantom,
ideal orbit), 2 threads. RTK is run with its best threader on this machine: the platform threader
and the TBB threader are both timed and the faster is the baseline. Prints the ratio, the
voxel-view update rate, the agreement and the peak memory of our streamed run.

Slab section (issue 14; ``--slabs`` runs it alone): 512^3 voxels from 360 x 1024^2 projections, each
run a fresh ``cbctcal reconstruct`` child process: peak RSS (VmHWM) in core and with ``--slab 32``
(target: the slab run under a quarter of the in-core peak), and the wall time in-process against
``--scheduler local:2`` (target: within 15 %: the overhead, with no more cores to gain here).
``--big`` (alone; a few GB of disk, minutes): 1024^3 voxels (4 GB of float32) from 36 views of 1024^2
with ``--slab 64``: peak RSS under 2 GB, and its centre slab against an in-core 1024 x 64 x 1024
reconstruction of the same region. ``BENCH_SLAB_VOXELS`` / ``BENCH_SLAB_PANEL`` / ``BENCH_SLAB_VIEWS``
shrink the slab section for a busy machine.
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

from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel
from cbctcal.phantom import load_phantom
from cbctcal.grid import Volume
from cbctcal.reconstruct import _backproject, reconstruct_scan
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
        _warm_kernel()  # compile (or load) the kernel outside the timing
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


# ------------------------------------------------------------------------------------------------
# Slabs, out of core, on Dask (issue 14)
# ------------------------------------------------------------------------------------------------

#: A child process: run the cbctcal CLI, then print its peak resident memory (VmHWM, kB) and wall time.
_CHILD = """
import sys, time
t = time.perf_counter()
from cbctcal.cli import main
try:
    main(sys.argv[1:], standalone_mode=False)
finally:
    hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1]
    print('BENCH', hwm, time.perf_counter() - t, flush=True)
"""


def run_child(args: list[str]) -> tuple[float, float, float]:
    """``cbctcal ARGS`` in a fresh process: (peak RSS in MB, wall seconds, imports included, CPU seconds
    of it and its children: a local cluster's workers too; steadier than wall time on a shared machine)."""
    import subprocess

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    r = subprocess.run([sys.executable, "-c", _CHILD, *args], capture_output=True, text=True)
    line = [x for x in r.stdout.splitlines() if x.startswith("BENCH ")]
    if r.returncode != 0 or not line:
        raise RuntimeError(f"cbctcal {' '.join(args)} failed ({r.returncode}): {r.stderr[-2000:]}")
    _, hwm_kb, wall = line[-1].split()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return float(hwm_kb) / 1024, float(wall), cpu


def _simulate(path: Path, n_views: int, n_panel: int, pitch: float) -> None:
    simulate_scan(path, load_phantom("cho24"), circular_orbit(n_views, Detector(n_panel, n_panel, pitch, pitch)),
                  FlexModel(name="none"), SimulationSettings(noise=False, kind="line_integral"), command="bench")


def _warm_kernel() -> None:
    """Compile (or load) the backprojection kernel with the signature both paths call, here, so
    that no measured child pays numba's compilation (its cache is stale after an edit of
    cbctcal/reconstruct.py): every child then loads it from the cache, as an installed cbctcal does."""
    _backproject(np.zeros((2, 2, 2), np.float32), np.zeros((1, 2, 2), np.float32), np.tile(np.eye(3, 4), (1, 1, 1)),
                 np.zeros(3), np.ones(3), 0, 2)


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def slabs() -> int:
    """512^3 from 360 x 1024^2: peak RSS in core vs --slab 32; wall time in-process vs local:2."""
    from cbctcal.io import read_volume

    n = int(os.environ.get("BENCH_SLAB_VOXELS", "512"))
    panel = int(os.environ.get("BENCH_SLAB_PANEL", "1024"))
    views = int(os.environ.get("BENCH_SLAB_VIEWS", "360"))
    pitch = 0.4 * 1024 / panel
    voxel = 0.26 * 512 / n  # the grid spans 133 mm, half the panel at the isocentre
    size = ["--size", str(n), str(n), str(n), "--voxel", f"{voxel:g}", "--quiet", "--force"]
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_DIR")) as d:
        d = Path(d)
        scan = d / "scan.h5"
        t = time.perf_counter()
        _simulate(scan, views, panel, pitch)
        print(f"slabs: {n}^3 voxels from {views} x {panel}^2 projections (simulated in {time.perf_counter() - t:.0f} s), "
              f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")
        _warm_kernel()
        runs = {
            "in core": ["reconstruct", str(scan), *size, "-o", str(d / "incore.h5")],
            "--slab 32": ["reconstruct", str(scan), *size, "--slab", "32", "-o", str(d / "slab.h5")],
            "--slab 32 --scheduler local:2": ["reconstruct", str(scan), *size, "--slab", "32", "--scheduler", "local:2",
                                              "-o", str(d / "dask.h5")],
        }
        res, load = {}, {}
        for k, a in runs.items():
            res[k], load[k] = run_child(a), os.getloadavg()[0]  # the machine is shared: the load after each run
        ref = read_volume(d / "incore.h5").data
        rel = {k: _rel(read_volume(d / f).data, ref) for k, f in (("--slab 32", "slab.h5"),
                                                                   ("--slab 32 --scheduler local:2", "dask.h5"))}
    for k, (rss, wall, cpu) in res.items():
        extra = f"   rel. RMS vs in core {rel[k]:.1e}" if k in rel else ""
        print(f"  {k:32s} peak RSS {rss:7.0f} MB   wall {wall:7.1f} s   CPU {cpu:7.1f} s (load {load[k]:.1f}){extra}")
    rss_ratio = res["--slab 32"][0] / res["in core"][0]
    overhead = res["--slab 32 --scheduler local:2"][1] / res["--slab 32"][1] - 1
    slab_vs_core = res["--slab 32"][1] / res["in core"][1] - 1
    cpu_overhead = res["--slab 32 --scheduler local:2"][2] / res["--slab 32"][2] - 1
    print(f"  slab peak / in-core peak: {rss_ratio:.2f}   target < 0.25")
    print(f"  local:2 vs in-process (both --slab 32): {100 * overhead:+.0f} %   target <= +15 %; "
          f"--slab 32 vs in core {100 * slab_vs_core:+.0f} %; CPU seconds local:2 vs in-process {100 * cpu_overhead:+.0f} %")
    ok = rss_ratio < 0.25 and overhead <= 0.15 and max(rel.values()) < 1e-6
    return 0 if ok else 1


def big() -> int:
    """1024^3 (4 GB of float32) from 36 views of 1024^2 with --slab 64: peak RSS < 2 GB; its centre
    slab against an in-core 1024 x 64 x 1024 reconstruction of the same region."""
    import h5py

    from cbctcal.io import read_volume

    n, slab, voxel = 1024, 64, 0.13
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_DIR")) as d:
        d = Path(d)
        scan = d / "scan.h5"
        _simulate(scan, 36, 1024, 0.4)
        _warm_kernel()
        rss, wall, _ = run_child(["reconstruct", str(scan), "--size", str(n), str(n), str(n), "--voxel", str(voxel),
                               "--slab", str(slab), "--quiet", "--force", "-o", str(d / "big.h5")])
        j0 = (n // slab // 2) * slab  # the slab holding the centre
        yc = (j0 + (slab - 1) / 2 - (n - 1) / 2) * voxel
        rss_c, wall_c, _ = run_child(["reconstruct", str(scan), "--size", str(n), str(slab), str(n), "--voxel", str(voxel),
                                   "--center", "0", f"{yc!r}", "0", "--quiet", "--force", "-o", str(d / "centre.h5")])
        with h5py.File(d / "big.h5") as f:
            part = f["volume"][:, j0:j0 + slab, :]
        rel = _rel(part, read_volume(d / "centre.h5").data)
        size_gb = (d / "big.h5").stat().st_size / 1e9
    print(f"big: {n}^3 voxels ({n ** 3 * 4 / 1e9:.1f} GB float32) from 36 x 1024^2, --slab {slab}: "
          f"peak RSS {rss:.0f} MB (target < 2048), {wall:.0f} s, file {size_gb:.2f} GB, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"  centre slab (rows {j0}..{j0 + slab - 1}) vs in-core {n} x {slab} x {n} of the same region "
          f"({rss_c:.0f} MB, {wall_c:.0f} s): rel. RMS {rel:.1e}")
    return 0 if rss < 2048 and rel < 1e-6 else 1


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="FDK speed and agreement against RTK, then the slab/Dask "
                                 "section (issue 14); see the module docstring.")
    only = ap.add_mutually_exclusive_group()
    only.add_argument("--slabs", action="store_true", help="the slab and Dask section alone")
    only.add_argument("--big", action="store_true", help="the 1024^3 slab run alone (a few GB of disk)")
    a = ap.parse_args()
    if a.big:
        sys.exit(big())
    if a.slabs:
        sys.exit(slabs())
    rc = main()
    sys.exit(max(rc, slabs()))
