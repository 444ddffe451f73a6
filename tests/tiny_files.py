"""Small valid files of every kind cbctcal reads, made by its own commands (for the hardening and
fuzz tests): a scan, its BB file, a flexmap, a volume, an RTK XML export, a TIFF and a HIS frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from click.testing import CliRunner

from cbctcal.cli import main

#: A 12-view 128 x 128 scan of cho24 at 1.6 mm: big enough to detect and calibrate, fast to make.
TINY = ["--views", "12", "--cols", "128", "--rows", "128", "--pitch", "1.6", "--seed", "1", "--quiet"]


def run(*args: str):
    """The CLI in-process (click's runner; stderr apart from stdout)."""
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=True)


def make_tiny_files(d: Path) -> dict[str, Path]:
    d = Path(d)
    f = {k: d / n for k, n in [("scan", "scan.h5"), ("bbs", "bbs.h5"), ("flexmap", "flexmap.h5"),
                                ("volume", "vol.h5"), ("rtk", "geometry.xml"), ("tiff", "proj.tif"),
                                ("his", "proj.his")]}
    steps = [
        ["simulate", *TINY, "--kind", "line-integral", "-o", f["scan"]],
        ["detect", f["scan"], "-o", f["bbs"], "--quiet"],
        ["calibrate", f["bbs"], "-o", f["flexmap"], "--quiet"],
        ["reconstruct", f["scan"], "--size", "16", "8", "16", "--voxel", "4", "-o", f["volume"], "--quiet"],
        ["export", f["flexmap"], "--format", "rtk", "-o", f["rtk"], "--quiet"],
    ]
    for s in steps:
        r = run(*s)
        assert r.exit_code in (0, 1), (s, r.output, r.exception)
        assert Path(s[s.index("-o") + 1]).is_file(), s
    import tifffile

    # 12 frames of the scan's 128 x 128 panel (matches the RTK export), as counts
    frames = (np.arange(12 * 128 * 128).reshape(12, 128, 128) % 4000 + 1000).astype(np.uint16)
    tifffile.imwrite(f["tiff"], frames)
    f["his"].write_bytes(his_bytes(frames[:2]))
    return f


def his_bytes(frames: np.ndarray) -> bytes:
    """A HIS file (docs/INTEROP.md): 68-byte file header, a 32-byte image header, uint16 frames."""
    n, rows, cols = frames.shape
    body = frames.astype("<u2").tobytes()
    h = bytearray(68)
    for off, v in ((0, 0x7000), (2, 68), (4, 100), (10, 32), (12, 1), (14, 1), (16, rows), (18, cols), (20, n),
                   (22, 0), (32, 4)):
        h[off:off + 2] = int(v).to_bytes(2, "little")
    h[6:10] = (68 + 32 + len(body)).to_bytes(4, "little")
    h[24:32] = np.float64(66666.0).tobytes()
    return bytes(h) + b"\0" * 32 + body
