"""Issue 24, hardening round 2: items 2, 3, 4, 8, 9, 11, 12, 13, 17 and 18. One test (or a few) per
item, each reproducing the case of the issue, then asserting the new behaviour: one
``cbctcal: error:`` line and exit 2 for a user error (an existing output kept), one
``cbctcal: warning:`` line and exit 1 for a result that disagrees with what it should be, a failed
verdict for what the consuming command refuses.

The Dask cases start their own loopback listeners (127.0.0.1, a free port, a bounded lifetime) and
stop them at the end of the test."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import resource
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from cbctcal.io import read_flexmap, read_volume

from .tiny_files import make_tiny_files, run


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The tiny files (a 12-view 128 px scan of line integrals, its BB file, flexmap and volume)."""
    return make_tiny_files(tmp_path_factory.mktemp("round2"))


def one_line(r, kind="error"):
    """The one ``cbctcal: KIND:`` line of stderr (and nothing else there); no traceback."""
    err = r.stderr if isinstance(r.stderr, str) else r.stderr.decode()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"cbctcal: {kind}:"), err
    return lines[0]


def _sha(p: Path) -> str:
    return hashlib.sha256(Path(p).read_bytes()).hexdigest()


def cli(*args, timeout=120, preexec_fn=None, env=None):
    """``python -m cbctcal ARGS`` in a subprocess: stderr as the user sees it (logging, warnings)."""
    return subprocess.run([sys.executable, "-m", "cbctcal", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, preexec_fn=preexec_fn, env={**os.environ, **(env or {})})


# -- 2, 3: a --scheduler address where no Dask scheduler answers -------------------------------

#: What a listener that is not a Dask scheduler may answer: a frame count of 2^63 (distributed's
#: protocol then allocates exabytes), an HTTP error page, bytes of nothing.
GARBAGE = {"frames": (2 ** 63 - 1).to_bytes(8, "little") + b"\xff" * 56,
           "http": b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n",
           "noise": bytes(range(256)) * 4}


@contextlib.contextmanager
def listener(mode: str, lifetime: float = 60.0):
    """A TCP listener on 127.0.0.1 (a free port) for at most ``lifetime`` s, stopped on exit.

    ``mode``: a key of :data:`GARBAGE` (each connection gets those bytes, then whatever it sends is
    read and dropped), ``"silent"`` (accepts and never speaks) or ``"close"`` (accepts and hangs up).
    Yields its ``tcp://`` address."""
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(("127.0.0.1", 0))
    srv.listen(16)
    srv.settimeout(0.1)
    stop = threading.Event()
    conns: list[socket.socket] = []

    def serve():
        end = time.monotonic() + lifetime
        while not stop.is_set() and time.monotonic() < end:
            try:
                c, _ = srv.accept()
            except (socket.timeout, OSError):
                continue
            if mode == "close":
                c.close()
                continue
            conns.append(c)
            if mode in GARBAGE:
                try:
                    c.sendall(GARBAGE[mode])
                except OSError:
                    pass
        srv.close()

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        yield f"tcp://127.0.0.1:{srv.getsockname()[1]}"
    finally:
        stop.set()
        t.join(5)
        for c in conns:
            c.close()


def _existing_output(tmp_path) -> Path:
    out = tmp_path / "vol.h5"
    out.write_bytes(b"an earlier volume\n")
    return out


@pytest.mark.parametrize("mode", sorted(GARBAGE) + ["close"])
def test_2_a_listener_that_answers_garbage_is_one_line(files, tmp_path, mode):
    """Before: ``_ArrayMemoryError: Unable to allocate 3.01 EiB`` (or ValueError) from inside
    distributed's protocol, a traceback. Now one line, exit 2, the earlier output kept."""
    pytest.importorskip("distributed")
    out = _existing_output(tmp_path)
    before = _sha(out)
    with listener(mode) as addr:
        t = time.monotonic()
        r = cli("reconstruct", files["scan"], "--size", 8, 8, 8, "--scheduler", addr, "-o", out, "--force")
        took = time.monotonic() - t
    line = one_line(r)
    assert r.returncode == 2 and addr in line and "Dask scheduler" in line, line
    assert took < 30 and _sha(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["vol.h5"]  # no temporary left


def test_3_a_listener_that_never_speaks_is_one_line_within_the_timeout(files, tmp_path, monkeypatch):
    """Before: a hang (the 10 s ``Client`` timeout does not bound distributed's handshake). Now the
    whole conversation is bounded by the timeout (here shortened to 2 s): one line, exit 2."""
    pytest.importorskip("distributed")
    import cbctcal.distributed as cd

    monkeypatch.setattr(cd, "CONNECT_TIMEOUT_S", 2.0)
    out = _existing_output(tmp_path)
    before = _sha(out)
    with listener("silent") as addr:
        done = {}

        def go():
            done["r"] = run("reconstruct", files["scan"], "--size", 8, 8, 8, "--scheduler", addr, "-o", out,
                            "--force")

        th = threading.Thread(target=go, daemon=True)
        t = time.monotonic()
        th.start()
        th.join(20)
        took = time.monotonic() - t
    assert "r" in done, "reconstruct --scheduler to a silent listener hangs"
    r = done["r"]
    line = one_line(r)
    assert r.exit_code == 2 and "no answer within 2 s" in line and addr in line, line
    assert took < 8 and _sha(out) == before


@pytest.mark.slow
def test_3_the_silent_listener_in_a_process_of_its_own(files, tmp_path):
    """As the user runs it: the real 10 s limit, stderr holding the one line and nothing else."""
    pytest.importorskip("distributed")
    out = _existing_output(tmp_path)
    before = _sha(out)
    with listener("silent") as addr:
        t = time.monotonic()
        r = cli("reconstruct", files["scan"], "--size", 8, 8, 8, "--scheduler", addr, "-o", out, "--force",
                timeout=60)
        took = time.monotonic() - t
    line = one_line(r)
    assert r.returncode == 2 and "no answer within 10 s" in line, line
    assert took < 25 and _sha(out) == before


def test_2_a_real_scheduler_still_passes_the_handshake():
    """The handshake that refuses the listeners accepts a Dask scheduler (and names a worker's address)."""
    distributed = pytest.importorskip("distributed")
    from cbctcal.distributed import SchedulerError, probe_scheduler

    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                                   dashboard_address=None) as c:
        probe_scheduler(c.scheduler_address)
        worker = next(iter(c.scheduler_info["workers"]))
        with pytest.raises(SchedulerError, match="a Dask worker, not a scheduler"):
            probe_scheduler(worker)


# -- 4: simulate's up-front checks: the address-space limit and the disk --------------------------

def _limit_address_space():
    resource.setrlimit(resource.RLIMIT_AS, (6_000_000 * 1024, resource.RLIM_INFINITY))


def test_4_simulate_honours_the_address_space_limit(tmp_path):
    """``ulimit -v 6000000; cbctcal simulate --views 100000 --cols 8192 --rows 8192``: before, the
    memory check passed (it read the free RAM only) and the run died after ~45 s with a MemoryError
    traceback. Now it is refused up front, naming the limit."""
    out = tmp_path / "s.h5"
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard != resource.RLIM_INFINITY and hard < 6_000_000 * 1024:
        pytest.skip("the hard address-space limit is already below the case's")
    t = time.monotonic()
    try:
        r = cli("simulate", "--views", 100000, "--cols", 8192, "--rows", 8192, "-o", out, timeout=90,
                preexec_fn=_limit_address_space)
    except subprocess.TimeoutExpired:
        pytest.fail("simulate under ulimit -v started rendering instead of refusing")
    line = one_line(r)
    assert r.returncode == 2 and "address-space limit" in line and "ulimit -v" in line, line
    assert time.monotonic() - t < 60 and not out.exists()


def test_4_simulate_checks_the_output_against_the_free_disk(tmp_path, monkeypatch):
    """Before: nothing compared the output's size with the disk (the issue's case: 26.8 TB of
    projections). Now a scan that cannot fit even compressed several times is refused up front; here
    100 views of 256 x 256 px (26.2 MB as float32) against a disk with 1 MB free."""
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=10 ** 6))
    out = tmp_path / "s.h5"
    r = run("simulate", "--views", 100, "--cols", 256, "--rows", 256, "--pitch", 1.6, "-o", out)
    line = one_line(r)
    assert r.exit_code == 2 and "on disk" in line and "1 MB free" in line and "26.2 MB" in line, line
    assert not out.exists()
    # a simulation that fits is not refused
    r = run("simulate", "--views", 2, "--cols", 16, "--rows", 16, "--pitch", 8, "-o", out, "-q")
    assert r.exit_code == 0, r.output


# -- 8: calibrate checks the measured orbit against the nominal one ------------------------------

def _same_view_everywhere(src: Path, dst: Path) -> None:
    """A BB file of one view (view 0) repeated over the scan's 12 nominal angles (0..330 deg): a
    gantry that never moved."""
    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as f:
        for k in ("uv", "sigma", "status", "view_ok", "view_matrix"):
            if k in f["bbs"]:
                ds = f["bbs"][k]
                ds[...] = np.repeat(ds[0:1], ds.shape[0], axis=0)


def test_8_a_gantry_that_never_moved_is_not_a_complete_calibration(files, tmp_path):
    """Before: "complete", 0.02 px, exit 0, while the true gantry is ~105 deg RMS off. Now one warning
    naming the views and the disagreement, exit 1; the flexmap is written with the verdict in its
    details, and the headline is not complete."""
    bbs = tmp_path / "still.h5"
    _same_view_everywhere(files["bbs"], bbs)
    out = tmp_path / "fm.h5"
    r = run("calibrate", bbs, "-o", out, "-q")
    line = one_line(r, "warning")
    assert r.exit_code == 1, r.output
    assert "disagrees with the nominal orbit" in line and "views 1-11" in line and "gantry" in line, line
    fm = read_flexmap(out)
    oc = fm.details.orbit_check
    assert oc.agrees is False and oc.views == list(range(1, 12)) and oc.max_gantry_deg > 170
    r = run("calibrate", bbs, "-o", out, "--force", "--json")
    head = json.loads(r.stdout)
    assert r.exit_code == 1 and head["complete"] is False and head["orbit_check"]["agrees"] is False
    # the report of that flexmap fails on it too
    r = run("report", out, "-o", tmp_path / "r.html", "--json")
    assert r.exit_code == 0 and "calibrate:measured orbit against the nominal one" in json.loads(r.stdout)["failed"]
    # and the tiny scan's own BB file (a normal 12-view scan) agrees
    r = run("calibrate", files["bbs"], "-o", tmp_path / "ok.h5", "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["orbit_check"]["agrees"] is True, r.output


def test_8_normal_short_and_flexing_orbits_agree():
    """No false alarm: a full linac scan, a 200 deg C-arm short scan flexing 1.5x the C-arm preset
    (4.3 deg, 12 mm: Daly's magnitudes and more), a 12-view C-arm scan; each calibrated from BB
    projections with 0.05 px and with 0.4 px of noise (along the beam a view's SDD is then ~200 mm
    off: the standard errors, and the median over views, keep that from reading as a disagreement)."""
    from cbctcal.calib.common import BAD_FLAGS
    from cbctcal.calibrate import calibrate, orbit_agreement
    from cbctcal.geometry import Detector, circular_orbit
    from cbctcal.flex import FlexModel, perturb_orbit
    from cbctcal.phantom import load_phantom

    ph = load_phantom("cho24")
    det = Detector(160, 160, 1.6, 1.6)
    for nominal, flex in ((circular_orbit(36, det), FlexModel.preset("linac")),
                          (circular_orbit(24, det, arc_deg=200.0), FlexModel.preset("carm").scaled(1.5)),
                          (circular_orbit(12, det), FlexModel.preset("carm"))):
        true = perturb_orbit(nominal, flex, 1)
        for noise in (0.05, 0.4):
            uv = true.project(ph.world_bbs()) + np.random.default_rng(0).normal(0, noise, (len(true), ph.n_bbs, 2))
            res = calibrate(uv, np.full(uv.shape[:2], noise), ph.bb_labels, ph.world_bbs(), nominal)
            oc = orbit_agreement(res.orbit, nominal, (res.fits.flags & BAD_FLAGS) == 0, res.fits.std)
            assert oc["agrees"], oc["why"]
            assert oc["checked"] == ["gantry turns", "source-to-panel distance", "source-to-axis distance",
                                     "axis-to-panel distance"]
        assert orbit_agreement(true, nominal, np.ones(len(nominal), bool))["max_gantry_deg"] < 6  # the flex itself
    # a nominal that is off: an SDD 200 mm short of the true one is named (the median is off)
    true = perturb_orbit(circular_orbit(36, det), FlexModel.preset("linac"), 1)
    wrong = circular_orbit(36, det, sdd=1336.0)
    res = calibrate(true.project(ph.world_bbs()), None, ph.bb_labels, ph.world_bbs(), wrong, method="dlt")
    oc = orbit_agreement(res.orbit, wrong, np.ones(36, bool))
    assert not oc["agrees"] and "source-to-panel" in oc["why"] and "views 0-35" in oc["why"], oc["why"]
    # views in reverse order: the turns are the nominal's, about the other way
    rev = Detector(160, 160, 1.6, 1.6)
    nominal = circular_orbit(24, rev)
    back = perturb_orbit(circular_orbit(24, rev, direction=-1), FlexModel.preset("linac"), 1)
    res = calibrate(back.project(ph.world_bbs()), None, ph.bb_labels, ph.world_bbs(), nominal, method="dlt")
    oc = orbit_agreement(res.orbit, nominal, np.ones(24, bool))
    assert not oc["agrees"] and "turned" in oc["why"] and oc["max_gantry_deg"] > 170, oc


# -- 9: report applies the checks of the command that reads the file ------------------------------

def _edit(src: Path, dst: Path, name: str, fn) -> Path:
    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as f:
        f[name][...] = fn(f[name][...])
    return dst


def test_9_report_fails_a_bb_file_calibrate_refuses(files, tmp_path):
    """Before: PASS for a BB file whose every position is NaN, and for one with sigma -1. Now the
    report says what calibrate says, and fails."""
    for name, ds, fn, needle in (("nan.h5", "bbs/uv", lambda a: a * np.nan, "no view has enough BBs"),
                                 ("neg.h5", "bbs/sigma", lambda a: a * 0 - 1, "positive finite uncertainty")):
        bbs = _edit(files["bbs"], tmp_path / name, ds, fn)
        assert run("calibrate", bbs, "-o", tmp_path / "fm.h5").exit_code == 2
        out = tmp_path / f"{name}.html"
        r = run("report", "--bbs", bbs, "--scan", files["scan"], "-o", out, "--json")
        assert r.exit_code == 0, r.output
        s = json.loads(r.stdout)
        assert s["passed"] is False and any(f.startswith("calibrate:") for f in s["failed"]), s["failed"]
        assert needle in out.read_text()
    r = run("report", "--bbs", files["bbs"], "-o", tmp_path / "ok.html", "--json")  # the file as detect wrote it
    assert r.exit_code == 0 and json.loads(r.stdout)["passed"] is True


def test_9_report_fails_a_volume_qa_refuses(files, tmp_path):
    vol = _edit(files["volume"], tmp_path / "nanvol.h5", "volume", lambda a: a * np.nan)
    assert run("qa", vol).exit_code == 2
    out = tmp_path / "v.html"
    r = run("report", files["flexmap"], "--volume", vol, "-o", out, "--json")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["passed"] is False and "qa:volume" in s["failed"], s["failed"]
    assert "NaN or infinity" in out.read_text()
    r = run("report", files["flexmap"], "--volume", files["volume"], "-o", tmp_path / "ok.html", "--json")
    assert r.exit_code == 0 and "qa:volume" not in json.loads(r.stdout)["failed"]


# -- 11: reconstruct of intensities no scan can hold ----------------------------------------------

def _as_intensities(src: Path, dst: Path, fn, kind="intensity") -> Path:
    with h5py.File(src) as a, h5py.File(dst, "w") as b:
        for k, v in a.attrs.items():
            b.attrs[k] = v
        for k in a:
            a.copy(k, b)
        ds = b["projections"]
        ds[...] = fn(ds[...])
        ds.attrs["kind"] = kind
        if kind == "intensity":
            ds.attrs["i0"] = 1e5
    return dst


def test_11_intensities_above_i0_are_refused_or_warned(files, tmp_path):
    """Before: intensities x 1e30 (every line integral -69) reconstructed at exit 0, a volume of
    negative attenuation. Now: every intensity above I0 (or every line integral negative) is refused;
    most of them above I0 (here x 3: a wrong I0) is a warning."""
    out = tmp_path / "v.h5"
    big = _as_intensities(files["scan"], tmp_path / "big.h5", lambda li: 1e5 * np.exp(-li) * 1e30)
    for extra in ([], ["--slab", 4]):
        r = run("reconstruct", big, "--size", 8, 8, 8, "--voxel", 8, "-o", out, *extra)
        line = one_line(r)
        assert r.exit_code == 2 and "above I0" in line and "every line integral" in line, line
        assert not out.exists()
    neg = _as_intensities(files["scan"], tmp_path / "neg.h5", lambda li: li - 100, kind="line_integral")
    r = run("reconstruct", neg, "--size", 8, 8, 8, "--voxel", 8, "-o", out)
    assert r.exit_code == 2 and "every line integral is negative" in one_line(r)
    x3 = _as_intensities(files["scan"], tmp_path / "x3.h5", lambda li: 1e5 * np.exp(-li) * 3)
    r = run("reconstruct", x3, "--size", 8, 8, 8, "--voxel", 8, "-o", out)
    line = one_line(r, "warning")
    assert r.exit_code == 0 and "above I0" in line and "wrong I0" in line, line
    ok = _as_intensities(files["scan"], tmp_path / "ok.h5", lambda li: 1e5 * np.exp(-li))
    r = run("reconstruct", ok, "--size", 8, 8, 8, "--voxel", 8, "-o", tmp_path / "ok_v.h5")
    assert r.exit_code == 0 and r.stderr.strip() == "", r.stderr


# -- 12: one scan pooled as two; tolerance JSON with a duplicate key ------------------------------

def test_12_a_copy_of_a_flexmap_is_not_pooled_as_a_second_scan(files, tmp_path):
    copy = tmp_path / "copy_of_flexmap.h5"
    shutil.copyfile(files["flexmap"], copy)
    out = tmp_path / "ph.json"
    r = run("phantom", "measure", files["flexmap"], copy, "-o", out)
    line = one_line(r)
    assert r.exit_code == 2 and "the same content as" in line and "pooled once" in line, line
    assert not out.exists()


def _bb_volume(path: Path) -> Path:
    """A 64^3 volume at 2 mm with a BB-like voxel at every BB of cho24 (qa measures it)."""
    from cbctcal.geometry import Detector, circular_orbit
    from cbctcal.io import VolumeFile, write_volume
    from cbctcal.phantom import load_phantom

    ph = load_phantom("cho24")
    sp = np.array([2.0, 2.0, 2.0])
    org = -sp * 63 / 2
    data = np.zeros((64, 64, 64), np.float32)
    for c in ph.world_bbs():
        i, j, k = np.rint((c - org) / sp).astype(int)
        if 0 <= i < 64 and 0 <= j < 64 and 0 <= k < 64:
            data[k, j, i] = 0.4
    write_volume(path, VolumeFile(data, sp, org, circular_orbit(12, Detector(64, 64, 4.0, 4.0)), "test", {}, ph),
                 command="test")
    return path


def test_12_a_tolerance_file_with_a_duplicate_key_is_refused(tmp_path):
    """Before: ``{"bb_error_max": 5.0, "bb_error_max": 0.1}`` was read as 0.1 (the last one), silently.
    Now refused, as every other JSON file cbctcal reads (and NaN with it)."""
    vol = _bb_volume(tmp_path / "bbvol.h5")
    tol = tmp_path / "tol.json"
    tol.write_text('{"bb_error_max": 5.0}')
    assert run("qa", vol, "--tolerances", tol, "-q").exit_code == 0
    tol.write_text('{"bb_error_max": 5.0, "bb_error_max": 0.1}')
    r = run("qa", vol, "--tolerances", tol)
    line = one_line(r)
    assert r.exit_code == 2 and "duplicate key 'bb_error_max'" in line and "tol.json" in line, line
    tol.write_text('{"bb_error_max": NaN}')
    assert "NaN" in one_line(run("qa", vol, "--tolerances", tol))


# -- 13: --scratch without --slab -------------------------------------------------------------

def test_13_scratch_implies_slabs(files, tmp_path):
    """Before: --scratch without --slab was ignored silently (in core). Now it implies the slab path
    (slabs of DEFAULT_SLAB), whose filtered projections go to the scratch folder; same volume."""
    from cbctcal.reconstruct import DEFAULT_SLAB

    scratch = tmp_path / "scratch"
    scratch.mkdir()
    r = run("reconstruct", files["scan"], "--size", 16, 40, 16, "--voxel", 4, "--scratch", scratch,
            "-o", tmp_path / "s.h5", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["slab"] == DEFAULT_SLAB
    r = run("reconstruct", files["scan"], "--size", 16, 40, 16, "--voxel", 4, "-o", tmp_path / "c.h5", "--json")
    assert json.loads(r.stdout)["slab"] is None
    a, b = read_volume(tmp_path / "s.h5").data, read_volume(tmp_path / "c.h5").data
    assert np.linalg.norm(a - b) <= 1e-6 * np.linalg.norm(b)
    assert list(scratch.iterdir()) == []


# -- 17: the calibrate summary's reprojection_mm_iso max ------------------------------------------

def test_17_the_calibrate_table_has_no_nan(files, tmp_path):
    r = run("calibrate", files["bbs"], "-o", tmp_path / "fm.h5")
    assert r.exit_code == 0, r.output
    row = next(ln for ln in r.stdout.splitlines() if "reprojection_mm_iso" in ln)
    assert "nan" not in r.stdout, row
    px = next(ln for ln in r.stdout.splitlines() if "reprojection_px" in ln)
    acc = read_flexmap(tmp_path / "fm.h5").accuracy
    mm, p = acc.reprojection_mm_iso, acc.reprojection_px
    assert mm.max == pytest.approx(p.max * mm.rms / p.rms) and mm.max >= mm.rms, (row, px)


# -- 18: compare across two small calibrations of one machine -------------------------------------

@pytest.mark.slow
def test_18_compare_two_small_calibrations_of_one_machine(tmp_path):
    """Two 12-view 160 px scans of one machine (the linac preset; only its 0.01-0.05 jitter differs),
    each detected and calibrated, then compared. What compare said when this test was written (the
    committed compare of issue 24): DRIFT, exit 1, on the two panel tilts (theta, phi) only - at 12
    views of 160 px their per-view calibration noise (~0.15 deg RMS against the truth) is above the
    0.1 deg tolerance. That is calibration noise, not drift: the reprojection shift (what matters for
    the image) and the positions pass. The fix, a compare that weighs the drift against the
    calibrations' uncertainty, is the nightly-QA issue's: it says PASS or INCONCLUSIVE here (never a
    drift). This test accepts exactly those two states and nothing else: a DRIFT on anything but the
    tilts, or a failed reprojection shift, fails it. Not an xfail: it asserts what compare does."""
    from cbctcal.io import read_scan_info

    geo = ["--views", 12, "--cols", 160, "--rows", 160, "--pitch", 1.6, "-q"]
    for s in (1, 2):
        assert run("simulate", *geo, "--seed", s, "-o", tmp_path / f"s{s}.h5").exit_code == 0
        assert run("detect", tmp_path / f"s{s}.h5", "-o", tmp_path / f"b{s}.h5", "-q").exit_code == 0
        assert run("calibrate", tmp_path / f"b{s}.h5", "-o", tmp_path / f"f{s}.h5", "-q").exit_code == 0
    t1, t2 = (read_scan_info(tmp_path / f"s{s}.h5").truth.orbit.params for s in (1, 2))
    assert np.degrees(np.abs(t1[:, 5:7] - t2[:, 5:7]).max()) < 0.05  # one machine: the tilts agree to 0.05 deg
    r = run("compare", tmp_path / "f1.h5", tmp_path / "f2.h5", "--json")
    assert r.exit_code in (0, 1), r.output
    s = json.loads(r.stdout)
    checks = {c["name"]: c for c in s["checks"]}
    assert checks["reprojection_shift"]["passed"] is True and checks["reprojection_shift"]["value"] < 0.25
    for name in ("reprojection_shift", "source_u", "source_v", "detector_u", "detector_v", "eta",
                 "filled_views_tonight", "largest_gap_tonight"):
        assert name not in s["failed"], (name, checks[name])
    if s["verdict"] == "drift":  # the committed compare: the noise of the tilts reads as drift
        assert r.exit_code == 1 and s["failed"] and set(s["failed"]) <= {"theta", "phi"}, s["failed"]
    else:  # a compare that weighs the calibrations' noise
        assert s["verdict"] in ("pass", "inconclusive") and s["failed"] == [], (s["verdict"], s["failed"])
