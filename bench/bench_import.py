"""Benchmark of `cbctcal import` on what a Varian TrueBeam writes (issue 12, item 5).

360 compressed ``.xim`` frames of 1024 x 768 (written by tests/imager_files.py's writer from the
published layout: counts around 20000 with noise, so the differences take 1 and 2 bytes, as a
panel's do) and their ``Scan.xml`` go through ``cbctcal import --scan-xml`` (the command line, in a
subprocess: start-up, decoding, geometry, the scan file written). Beside it, on the same files:
RTK's ``XimImageIO`` reading every frame (``itk.imread``), and cbctcal's decoder alone
(``cbctcal.importers.varian.read_xim``). Target: the import in under 30 s on the 2-core machine.

Run: .venv/bin/python bench/bench_import.py [--frames 360] [--keep DIR]
Exit status 1 if the import misses the target.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import tests.imager_files as imager_files  # noqa: E402
from tests.imager_files import write_xim  # noqa: E402

TARGET_S = 30.0
ROWS, COLS = 768, 1024

SCAN_XML = """<?xml version="1.0"?>
<Scan><Acquisitions><Acquisition><SAD>1000</SAD><SID>1500</SID><Fan>FullFan</Fan>
<StartAngle>{start}</StartAngle><StopAngle>{stop}</StopAngle><Velocity>6</Velocity><FrameRate>{rate}</FrameRate>
</Acquisition></Acquisitions></Scan>"""


def load() -> str:
    try:
        return ", ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "?"


def write_scan(folder: Path, n: int, distinct: int = 12) -> list[Path]:
    """``n`` frames (``distinct`` different noise images, reused in turn) and Scan.xml."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[:ROWS, :COLS]
    base = 20000 + 3000 * np.exp(-((x - COLS / 2) ** 2 + (y - ROWS / 2) ** 2) / (2 * 300.0 ** 2))
    images = [np.clip(base + rng.normal(0, 40, base.shape), 0, 65535).astype(np.int64) for _ in range(distinct)]
    acq = folder / "Acquisitions"
    acq.mkdir(parents=True)
    coded = {}
    compress = imager_files.compress

    def compress_once(img):  # the writer's own coding, once per distinct image
        if id(img) not in coded:
            coded[id(img)] = compress(img)
        return coded[id(img)]

    imager_files.compress = compress_once
    files = []
    for k in range(n):
        g = -180.0 + 360.0 * k / n  # gantry angle (ccw); KVSourceRtn = 180 - gantry (RTK's reader)
        props = {"KVSourceRtn": 180.0 - g, "KVDetectorLat": 0.0, "KVDetectorLng": 0.0, "KVDetectorVrt": -50.0,
                 "PixelWidth": 0.0388, "PixelHeight": 0.0388, "KVNormChamber": 1000.0}
        files.append(write_xim(acq / f"Proj_{k:05d}.xim", images[k % distinct], properties=props))
    imager_files.compress = compress
    (folder / "Scan.xml").write_text(SCAN_XML.format(start=-180, stop=180, rate=6.0 * n / 360.0))
    return files


def time_rtk(files) -> float:
    import itk
    from itk import RTK  # noqa: F401  (registers XimImageIO)

    itk.imread(str(files[0]))  # load the wrapping before timing
    t = time.perf_counter()
    total = 0
    for f in files:
        total += itk.array_view_from_image(itk.imread(str(f))).shape[0]
    return time.perf_counter() - t


def time_h5_write(scan: Path, n: int) -> tuple[float, float, str, float, float]:
    """Writing ``n`` frames of the scan's projections again with the scan file's own dataset
    settings (chunks, filters): the share of the import that is the HDF5 writer's. Twice: through
    HDF5's own filter pipeline (one thread), and through cbctcal's ``io.ScanWriter`` (the import's
    writer: the views of a block filtered on threads, written as chunks)."""
    import h5py

    from cbctcal.io import read_scan_info, write_scan

    with h5py.File(scan) as f:
        ds = f["projections"]
        block = ds[:8]
        kw = {"chunks": ds.chunks, "compression": ds.compression, "compression_opts": ds.compression_opts,
              "shuffle": ds.shuffle}
    path = scan.with_name("rewrite.h5")
    c = time.process_time()
    t = time.perf_counter()
    with h5py.File(path, "w") as f:
        out = f.create_dataset("p", shape=(n, *block.shape[1:]), dtype=block.dtype, **kw)
        for s in range(0, n, 8):
            e = min(n, s + 8)
            out[s:e] = block[:e - s]
    dt, cpu = time.perf_counter() - t, time.process_time() - c
    path.unlink()
    info = read_scan_info(scan)
    nominal = info.nominal
    c = time.process_time()
    t = time.perf_counter()
    with write_scan(path, nominal, info.kind, info.i0) as w:
        for s in range(0, n, 8):
            e = min(n, s + 8)
            w.write(s, block[:e - s])
    dt_w, cpu_w = time.perf_counter() - t, time.process_time() - c
    path.unlink()
    return dt, cpu, f"{kw['compression']} {kw['compression_opts']}" + (" + shuffle" if kw["shuffle"] else ""), dt_w, cpu_w


def time_decode(files) -> float:
    from cbctcal.importers.varian import read_xim

    read_xim(files[0])  # numba's compiled loop from its cache
    t = time.perf_counter()
    for f in files:
        read_xim(f)
    return time.perf_counter() - t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=360)
    ap.add_argument("--keep", type=Path, default=None, help="write the files here and keep them")
    args = ap.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="cbctcal-bench-import-"))
    try:
        t0 = time.perf_counter()
        files = write_scan(work, args.frames)
        mb = sum(f.stat().st_size for f in files) / 1e6
        print(f"wrote {len(files)} compressed .xim frames of {COLS} x {ROWS} ({mb:.0f} MB) in "
              f"{time.perf_counter() - t0:.1f} s; load average before: {load()}")
        out = work / "scan.h5"
        cli = Path(sys.executable).with_name("cbctcal")
        cmd = [str(cli) if cli.exists() else sys.executable, *([] if cli.exists() else ["-m", "cbctcal"]),
               "import", str(work / "Acquisitions"), "--scan-xml", str(work / "Scan.xml"), "--phantom", "cho24",
               "--i0", "1e6", "-o", str(out), "--force", "--quiet"]
        ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True)
        t_import = time.perf_counter() - t
        ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
        if r.returncode != 0:
            print(f"cbctcal import failed (exit {r.returncode}): {(r.stdout + r.stderr).strip()}")
            return 1
        load_import = load()
        t_rtk = time_rtk(files)
        t_dec = time_decode(files)
        t_h5, cpu_h5, filters, t_w, cpu_w = time_h5_write(out, len(files))
        print(f"cbctcal import ({len(files)} x {COLS} x {ROWS} .xim, --scan-xml, scan file "
              f"{out.stat().st_size / 1e6:.0f} MB): {t_import:.1f} s (target < {TARGET_S:g} s); load average after "
              f"it: {load_import}")
        print(f"  its CPU time (user + sys): {cpu:.1f} s")
        print(f"RTK XimImageIO reading the same files: {t_rtk:.1f} s; cbctcal's decoder alone: {t_dec:.1f} s")
        print(f"writing the {len(files)} float32 frames again with the scan file's filters ({filters}) alone: "
              f"{t_h5:.1f} s ({cpu_h5:.1f} s CPU) through HDF5's own pipeline (one thread), {t_w:.1f} s "
              f"({cpu_w:.1f} s CPU) through cbctcal's writer (io.ScanWriter: {t_h5 / t_w:.2f}x)")
        print(f"ratio import / RTK read: {t_import / t_rtk:.2f}; decoder / RTK read: {t_dec / t_rtk:.2f}")
        ok = t_import < TARGET_S
        print("import speed: " + ("PASS" if ok else f"FAIL ({t_import:.1f} s >= {TARGET_S:g} s)"))
        return 0 if ok else 1
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
