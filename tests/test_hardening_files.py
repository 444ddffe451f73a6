"""Issue 17, part A: never a lost file, never a traceback - how outputs are written.

One test (or a few) per item: outputs onto devices, FIFOs and symbolic links (1), an output that
is an input (2), a full disk (11), click's usage errors (12), SIGTERM/SIGHUP (14), `info` of
every file kind, locked files, warnings, long and non-UTF-8 names, --raw-shape with TIFF (16).
Each asserts the exit code, exactly one ``cbctcal: error:`` line, no traceback, the input
unchanged (hashed), no temporary file left and the device, FIFO or link intact.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import os
import shutil
import signal
import stat
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal.cli import main

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--views", "6", "--cols", "64", "--rows", "64", "--pitch", "6", "--no-noise"]


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def errors(r) -> list[str]:
    return [ln for ln in r.stderr.splitlines() if ln.startswith("cbctcal: error:")]


def assert_one_error(r, *words):
    """Exit 2, exactly one error line (the first line of stderr), no traceback; words in it."""
    assert r.exit_code == 2, (r.exit_code, r.output, r.exception)
    errs = errors(r)
    assert len(errs) == 1 and r.stderr.splitlines()[0] == errs[0], r.stderr
    assert "Traceback" not in r.output and (r.exception is None or isinstance(r.exception, SystemExit)), r.exception
    for w in words:
        assert w in errs[0], (w, errs[0])


def sha(p) -> str:
    return hashlib.sha256(Path(p).read_bytes()).hexdigest()


def temporaries(*folders) -> list[Path]:
    return [q for d in folders for q in Path(d).iterdir() if q.name.endswith(".tmp")]


def chardev(path: Path, minor: int) -> Path:
    """A memory character device (1, 3) null or (1, 7) full of our own in tmp; the real one (never
    replaced: the writer only opens it O_WRONLY) where mknod is not allowed."""
    try:
        os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, minor))
        return path
    except (PermissionError, OSError):
        real = Path({3: "/dev/null", 7: "/dev/full"}[minor])
        if not real.is_char_device():
            pytest.skip(f"no {real} here")
        return real


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A scan, its BB file, flexmap and a small volume (a real pipeline, about 5 s)."""
    d = tmp_path_factory.mktemp("pipeline")
    out = {k: d / f"{k}.h5" for k in ("scan", "bbs", "flexmap", "volume")}
    for args in (["simulate", "--views", "36", "--cols", "192", "--rows", "192", "--pitch", "2", "--no-noise",
                  "-o", out["scan"]],
                 ["detect", out["scan"], "-o", out["bbs"]],
                 ["calibrate", out["bbs"], "-o", out["flexmap"]],
                 ["reconstruct", out["scan"], "--size", "16", "16", "16", "--voxel", "6", "-o", out["volume"]]):
        r = run(*args, "-q")
        assert r.exit_code == 0, (args, r.output)
    return out


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny")
    p = d / "scan.h5"
    assert run("simulate", *TINY, "-q", "-o", p).exit_code == 0
    return p


# -- 1. outputs onto devices, FIFOs and symbolic links ---------------------------------------

def test_device_output_is_written_through_never_replaced(tmp_path, tiny):
    null = chardev(tmp_path / "null", 3)
    link = tmp_path / "to-null.h5"
    link.symlink_to(null)
    for target in (null, link):
        r = run("simulate", *TINY, "-q", "-o", target)  # nothing is replaced: no --force needed
        assert r.exit_code == 0, r.output
        r = run("export", tiny, "--format", "rtk", "-o", target, "--force", "-q")
        assert r.exit_code == 0, r.output
    assert null.is_char_device() and link.is_symlink() and os.readlink(link) == str(null)
    assert not temporaries(tmp_path)


def test_full_device_is_one_line_no_space(tmp_path, tiny):
    full = chardev(tmp_path / "full.xml", 7)
    before = sorted(os.listdir(tmp_path))
    for args in (["export", tiny, "--format", "rtk", "-o", full, "--force"],
                 ["simulate", *TINY, "-o", full, "--force"]):
        r = run(*args)
        assert_one_error(r, str(full), "no space left on device")
        assert full.is_char_device()
    assert sorted(os.listdir(tmp_path)) == before  # nothing new, no temporary left


def test_fifo_output_is_written_through(tmp_path, tiny):
    fifo = tmp_path / "geometry.xml"
    os.mkfifo(fifo)
    got = {}

    def reader():
        with open(fifo, "rb") as f:
            got["data"] = f.read()

    t = threading.Thread(target=reader)
    t.start()
    r = run("export", tiny, "--format", "rtk", "-o", fifo, "-q")
    t.join(20)
    assert r.exit_code == 0, r.output
    assert got["data"].startswith(b"<?xml") and b"<Projection>" in got["data"]
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and not temporaries(tmp_path)


def test_symlink_output_replaces_its_target_and_keeps_the_link(tmp_path, tiny):
    real_dir = tmp_path / "real"
    real_dir.mkdir()
    target = real_dir / "geometry.xml"
    target.write_text("old")
    link = tmp_path / "geometry.xml"
    link.symlink_to(target)
    r = run("export", tiny, "--format", "rtk", "-o", link, "-q")
    assert_one_error(r, "exists", "--force")
    assert target.read_text() == "old"
    r = run("export", tiny, "--format", "rtk", "-o", link, "--force", "-q")
    assert r.exit_code == 0, r.output
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert target.read_text().startswith("<?xml")
    assert not temporaries(tmp_path, real_dir)
    # the same for an HDF5 output: the volume lands on the link's target
    vlink = tmp_path / "vol.h5"
    vtarget = real_dir / "vol.h5"
    vlink.symlink_to(vtarget)
    vtarget.write_bytes(b"old")
    r = run("reconstruct", tiny, "--size", "8", "8", "8", "--voxel", "8", "-o", vlink, "--force", "-q")
    assert r.exit_code == 0, r.output
    assert vlink.is_symlink() and h5py.File(vtarget, "r").attrs["schema"] == "cbctcal-volume"


def test_dangling_symlink_needs_force(tmp_path, tiny):
    link = tmp_path / "out.csv"
    link.symlink_to(tmp_path / "missing.csv")
    r = run("export", tiny, "--format", "csv", "-o", link)
    assert_one_error(r, "symbolic link", "--force")
    assert link.is_symlink() and not (tmp_path / "missing.csv").exists()
    r = run("export", tiny, "--format", "csv", "-o", link, "--force", "-q")
    assert r.exit_code == 0 and link.is_symlink() and (tmp_path / "missing.csv").read_text().startswith("view,")


def test_block_device_and_directory_are_refused(tmp_path, tiny):
    (tmp_path / "sub.xml").mkdir()
    assert_one_error(run("export", tiny, "--format", "rtk", "-o", tmp_path / "sub.xml", "--force"), "directory")
    blk = tmp_path / "disk.xml"
    try:
        os.mknod(blk, stat.S_IFBLK | 0o600, os.makedev(7, 0))
    except (PermissionError, OSError):
        pytest.skip("mknod not allowed")
    r = run("export", tiny, "--format", "rtk", "-o", blk, "--force")
    assert_one_error(r, "block device")
    assert stat.S_ISBLK(os.lstat(blk).st_mode)


# -- 2. an output that is an input --------------------------------------------------------------

@pytest.fixture()
def inputs(tmp_path, tiny):
    d = tmp_path / "in"
    d.mkdir()
    scan = d / "scan.h5"
    shutil.copy(tiny, scan)
    (d / "sym.h5").symlink_to(scan)
    os.link(scan, d / "hard.h5")
    import tifffile

    tif = d / "p0.tif"
    tifffile.imwrite(tif, np.full((64, 64), 900, np.uint16))
    return d


SAME_FILE = [
    ("detect", ["detect", "{in}", "-o", "{out}"]),
    ("calibrate", ["calibrate", "{in}", "-o", "{out}"]),
    ("reconstruct scan", ["reconstruct", "{in}", "-o", "{out}"]),
    ("reconstruct geometry", ["reconstruct", "{other}", "--geometry", "{in}", "-o", "{out}"]),
    ("reconstruct tiff", ["reconstruct", "{other}", "-o", "{other2}", "--tiff", "{out}"]),
    ("export", ["export", "{in}", "--format", "csv", "-o", "{out}"]),
    ("qa", ["qa", "{in}", "-o", "{out}"]),
    ("phantom measure", ["phantom", "measure", "{in}", "-o", "{out}"]),
    ("report", ["report", "{in}", "-o", "{out}"]),
    ("compare --table", ["compare", "{in}", "{other}", "--table", "{out}"]),
    ("simulate --phantom", ["simulate", *TINY, "--phantom", "{in}", "-o", "{out}"]),
]


@pytest.mark.parametrize("name,args", SAME_FILE, ids=[s[0] for s in SAME_FILE])
@pytest.mark.parametrize("alias", ["scan.h5", "sym.h5", "hard.h5"])
def test_output_that_is_an_input_is_refused(inputs, tmp_path, tiny, name, args, alias):
    scan = inputs / "scan.h5"
    before = sha(scan)
    # "reconstruct tiff": the TIFF is the volume output (two outputs the same file)
    fill = {"in": scan, "out": inputs / alias, "other": tiny, "other2": scan}
    r = run(*[a.format(**{k: str(v) for k, v in fill.items()}) for a in args], "--force")
    assert_one_error(r, "same file" if name == "reconstruct tiff" else "is the input")
    assert sha(scan) == before and (inputs / "sym.h5").is_symlink()
    assert not temporaries(inputs)


def test_import_output_onto_one_of_its_frames_is_refused(inputs):
    tif = inputs / "p0.tif"
    before = sha(tif)
    r = run("import", inputs, "--phantom", "cho24", "--pitch", "6", "--sid", "1000", "--sdd", "1536",
            "--i0", "1000", "-o", tif, "--force")
    assert_one_error(r, "is the input")
    assert sha(tif) == before


def test_two_outputs_the_same_file(tmp_path, tiny):
    vol = tmp_path / "v.h5"
    (tmp_path / "v-link.tif").symlink_to(vol)
    for tiff in (vol, tmp_path / "v-link.tif"):
        vol.write_bytes(b"keep")
        r = run("reconstruct", tiny, "--size", "8", "8", "8", "--voxel", "8", "-o", vol, "--tiff", tiff, "--force")
        assert_one_error(r, "same file")
        assert vol.read_bytes() == b"keep"


# -- 11. a full disk ---------------------------------------------------------------------------

_ENOSPC_SCRIPT = r"""
import errno, os, sys
real = os.pwrite
budget = [int(sys.argv[1])]
def pwrite(fd, data, offset):  # the file system fills up after `budget` bytes
    n = len(data)
    if n > budget[0]:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    budget[0] -= n
    return real(fd, data, offset)
os.pwrite = pwrite
from cbctcal.cli import main
main(sys.argv[2:])
"""


@pytest.mark.slow
@pytest.mark.parametrize("cmd", ["simulate", "reconstruct"])
def test_full_disk_is_one_line_and_no_crash(tmp_path, tiny, cmd):
    """The file system fills up mid-write (os.pwrite raising ENOSPC under HDF5): one line naming
    the output, exit 2 (before: h5py tracebacks, then a segfault), no temporary file left."""
    out = tmp_path / "out.h5"
    args = (["simulate", "--views", "12", "--cols", "96", "--rows", "96", "--pitch", "4"] if cmd == "simulate" else
            ["reconstruct", str(tiny), "--size", "48", "48", "48", "--voxel", "2"]) + ["-o", str(out)]
    r = subprocess.run([sys.executable, "-c", _ENOSPC_SCRIPT, "60000", *args], capture_output=True, text=True,
                       cwd=ROOT, timeout=120)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert r.stderr.splitlines() == [f"cbctcal: error: {out}: no space left on device"], r.stderr
    assert not out.exists() and not temporaries(tmp_path)


@pytest.mark.slow
def test_full_tmpfs(tmp_path, tiny):
    """A real full file system (a 256 KiB tmpfs, where this runs as root and may mount one)."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)],
                                           capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        for args in (["simulate", "--views", "20", "--cols", "96", "--rows", "96", "--pitch", "4"],
                     ["reconstruct", str(tiny), "--size", "8", "8", "8", "--voxel", "8", "--tiff"]):
            out = mnt / "out.h5"
            big = mnt / "big.tif"
            argv = args + ([str(big), "-o", str(tmp_path / "v.h5"), "--force"] if args[0] == "reconstruct"
                           else ["-o", str(out)])
            if args[0] == "reconstruct":  # fill the disk first, so that even a small TIFF does not fit
                fd = os.open(mnt / "filler", os.O_WRONLY | os.O_CREAT)
                try:
                    while True:
                        os.write(fd, b"\0" * 65536)
                except OSError:
                    pass
                finally:
                    os.close(fd)
            r = subprocess.run([sys.executable, "-m", "cbctcal", *argv], capture_output=True, text=True, cwd=ROOT,
                               timeout=120)
            assert r.returncode == 2, (r.returncode, r.stderr)
            assert len(r.stderr.splitlines()) == 1 and "no space left on device" in r.stderr, r.stderr
            assert not temporaries(mnt) and not out.exists() and not big.exists()
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


# -- 12 (last sentence). click's usage errors -----------------------------------------------------

@pytest.mark.parametrize("args,words", [
    (["simulate", "--bogus"], "--bogus"),
    (["detect"], "Missing argument"),
    (["simulate", "--views", "many"], "--views"),
    (["frobnicate"], "frobnicate"),
    (["export", "x.h5", "--format", "png", "-o", "y"], "--format"),
])
@pytest.mark.slow
def test_usage_errors_are_one_line(args, words):
    r = subprocess.run([sys.executable, "-m", "cbctcal", *args], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.splitlines()
    assert lines[0].startswith("cbctcal: error: ") and words in lines[0], lines
    assert len(errors_of(lines)) == 1 and len(lines) <= 2 and "Traceback" not in r.stderr
    if len(lines) == 2:
        assert lines[1].startswith("Try 'cbctcal")


def errors_of(lines):
    return [ln for ln in lines if ln.startswith("cbctcal: error:")]


# -- 14. SIGTERM and SIGHUP remove the temporary files --------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_signal_removes_temporary_files(tmp_path, sig):
    out = tmp_path / "scan.h5"
    out.write_bytes(b"previous")
    p = subprocess.Popen([sys.executable, "-m", "cbctcal", "simulate", "--views", "2000", "--cols", "96", "--rows",
                          "96", "--pitch", "4", "-q", "-o", str(out), "--force"], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not temporaries(tmp_path) and time.time() - t0 < 60 and p.poll() is None:
        time.sleep(0.05)
    assert temporaries(tmp_path), "the temporary file never appeared"
    time.sleep(0.3)  # mid-write
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 128 + sig, (p.returncode, err)
    assert err.splitlines() == [f"cbctcal: terminated by {signal.Signals(sig).name}"], err
    assert not temporaries(tmp_path) and out.read_bytes() == b"previous"


# -- 16. info, locks, warnings, names, --raw-shape -------------------------------------------------

def test_info_reads_every_kind(files):
    want = {"scan": ("cbctcal-scan", "i0"), "bbs": ("cbctcal-bbs", "views_ok"),
            "flexmap": ("cbctcal-flexmap", "residual_rms_px_median"), "volume": ("cbctcal-volume", "voxel_mm")}
    import json

    for k, (schema, key) in want.items():
        r = run("info", files[k], "--json")
        assert r.exit_code == 0, r.output
        d = json.loads(r.stdout)
        assert d["schema"] == schema and key in d and d["views"] == 36
        assert run("info", files[k]).exit_code == 0
    d = json.loads(run("info", files["volume"], "--json").stdout)
    assert d["size_xyz"] == [16, 16, 16] and d["voxel_mm"] == [6.0, 6.0, 6.0]
    d = json.loads(run("info", files["flexmap"], "--json").stdout)
    assert d["method"] == "refine" and d["residual_rms_px_median"] < 0.5
    d = json.loads(run("info", ROOT / "phantoms" / "cho24.json", "--json").stdout)
    assert d["schema"] == "cbctcal-phantom" and d["bbs"] == 25 and d["rings"] == 2 and d["marker_bbs"] == 1


def test_info_refuses_foreign_files(tmp_path):
    (tmp_path / "x.json").write_text('{"a": 1}')
    assert_one_error(run("info", tmp_path / "x.json"), "not a cbctcal file")
    with h5py.File(tmp_path / "y.h5", "w") as f:
        f.attrs["schema"] = "someone-else"
    assert_one_error(run("info", tmp_path / "y.h5"), "someone-else")


def test_locked_file_is_reported_as_locked(files):
    fd = os.open(files["scan"], os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # as HDF5 does for a writer
        for args in (["info", files["scan"]], ["detect", files["scan"], "-o", files["scan"].with_name("x.h5")],
                     ["export", files["scan"], "--format", "rtk", "-o", files["scan"].with_name("x.xml")]):
            assert_one_error(run(*args), "open for writing in another process")
    finally:
        os.close(fd)
    assert run("info", files["scan"], "-q").exit_code == 0


def test_info_prints_no_numpy_warnings(files, tmp_path):
    vol = tmp_path / "nan.h5"
    shutil.copy(files["volume"], vol)
    with h5py.File(vol, "a") as f:
        f["volume"][...] = np.nan
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for p in (*files.values(), vol):
            r = run("info", p)
            assert r.exit_code == 0 and "Warning" not in r.stderr, r.stderr
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)], [str(w.message) for w in caught]


def test_long_output_names(tmp_path, tiny):
    limit = os.pathconf(tmp_path, "PC_NAME_MAX")
    name = "a" * (limit - 4) + ".xml"  # exactly the limit: the temporary name must be shortened
    r = run("export", tiny, "--format", "rtk", "-o", tmp_path / name, "-q")
    assert r.exit_code == 0, r.output
    assert (tmp_path / name).read_text().startswith("<?xml") and not temporaries(tmp_path)
    r = run("export", tiny, "--format", "rtk", "-o", tmp_path / ("b" * (limit - 3) + ".xml"))
    assert_one_error(r)
    assert os.listdir(tmp_path) == [name]


@pytest.mark.slow
def test_non_utf8_output_name(tmp_path, tiny):
    bad = os.fsdecode(bytes(tmp_path / "x") + b"\xff.xml")
    r = subprocess.run([sys.executable, "-m", "cbctcal", "export", str(tiny), "--format", "rtk", "-o", bad],
                       capture_output=True, cwd=ROOT, timeout=60)
    err = r.stderr.decode("utf-8", "replace").splitlines()
    assert r.returncode == 2 and len(err) == 1 and err[0].startswith("cbctcal: error: ") and "UTF-8" in err[0]
    assert "\\xff" in err[0] and os.listdir(tmp_path) == []


def test_raw_shape_with_tiff_input_is_an_error(inputs, tmp_path):
    r = run("import", inputs / "p0.tif", "--phantom", "cho24", "--pitch", "6", "--sid", "1000", "--sdd", "1536",
            "--i0", "1000", "--raw-shape", "64", "64", "-o", tmp_path / "s.h5")
    assert_one_error(r, "--raw-shape", "TIFF")
    assert not (tmp_path / "s.h5").exists()
    r = run("import", inputs / "p0.tif", "--phantom", "cho24", "--pitch", "6", "--sid", "1000", "--sdd", "1536",
            "--i0", "1000", "-o", tmp_path / "s.h5", "-q")
    assert r.exit_code == 0, r.output


def test_check_outputs_library(tmp_path):
    """The one helper: None outputs skipped, missing inputs skipped, aliases of an input found."""
    from cbctcal.io import FormatError, check_outputs

    a = tmp_path / "a.h5"
    a.write_bytes(b"x")
    (tmp_path / "l.h5").symlink_to(a)
    assert check_outputs([tmp_path / "new.h5", None], [a, tmp_path / "missing.h5", None]) == [tmp_path / "new.h5"]
    with pytest.raises(FormatError, match="is the input"):
        check_outputs([tmp_path / "l.h5"], [a], force=True)
    with pytest.raises(FormatError, match="same file"):
        check_outputs([tmp_path / "n.h5", tmp_path / "." / "n.h5"])
    with pytest.raises(FormatError, match="does not exist"):
        check_outputs([tmp_path / "nope" / "n.h5"])
    assert errno.ENOSPC  # the module's own constant, used above by the fake pwrite


def test_phantom_by_name_is_an_input_too(tmp_path, monkeypatch):
    """--phantom NAME reads phantoms/NAME.json: writing over that file is refused like any input."""
    import cbctcal.phantom as phantom

    pdir = tmp_path / "phantoms"
    pdir.mkdir()
    shutil.copy(phantom.PHANTOM_DIR / "cho24.json", pdir / "cho24.json")
    monkeypatch.setattr(phantom, "PHANTOM_DIR", pdir)
    before = sha(pdir / "cho24.json")
    r = run("simulate", *TINY, "--phantom", "cho24", "-o", pdir / "cho24.json", "--force")
    assert_one_error(r, "is the input")
    assert sha(pdir / "cho24.json") == before


def test_unwritable_folder_names_the_output_not_the_temporary(tmp_path, monkeypatch):
    import tempfile

    from cbctcal.io import FormatError, write_json

    def refuse(*a, **kw):
        raise PermissionError(errno.EACCES, "Permission denied", str(tmp_path / ".out.json.abcdefgh.tmp"))

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    with pytest.raises(FormatError, match=r"out\.json: cannot create a file in .*Permission denied") as e:
        write_json(tmp_path / "out.json", {"a": 1})
    assert ".tmp" not in str(e.value) and os.listdir(tmp_path) == []


def test_reconstruct_writes_volume_and_tiff_together(tmp_path, tiny):
    """The TIFF cannot be written (a full device): the volume is not left behind either."""
    full = chardev(tmp_path / "full.tif", 7)
    vol = tmp_path / "v.h5"
    r = run("reconstruct", tiny, "--size", "8", "8", "8", "--voxel", "8", "-o", vol, "--tiff", full)
    assert_one_error(r, "no space left on device")
    assert not vol.exists() and not temporaries(tmp_path) and full.is_char_device()
    r = run("reconstruct", tiny, "--size", "8", "8", "8", "--voxel", "8", "-o", vol, "--tiff", tmp_path / "v.tif", "-q")
    assert r.exit_code == 0 and vol.exists() and (tmp_path / "v.tif").stat().st_size > 8 * 8 * 8 * 4
