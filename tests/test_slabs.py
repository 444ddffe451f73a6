"""reconstruct --slab / --scheduler (issue 14): slab by slab out of core, and on a Dask LocalCluster
with a worker killed mid-run; every answer against the in-core FDK of the same scan."""

from __future__ import annotations

import signal
import sys

import h5py
import numpy as np
import pytest
import tifffile
from click.testing import CliRunner

from cbctcal.cli import main
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.io import read_volume
from cbctcal.phantom import load_phantom
from cbctcal.grid import Volume
from cbctcal.reconstruct import ReconstructionError, reconstruct_to_file, rows_needed, slab_volume
from cbctcal.simulate import SimulationSettings, simulate_scan

DET = Detector(64, 48, 3.2, 3.2)
SIZE = ["--size", "40", "30", "36", "--voxel", "3"]


def _rel_rms(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    """40 noise-free views of cho24 on a C-arm-flexed orbit (64 x 48 panel), its in-core FDK."""
    d = tmp_path_factory.mktemp("slabs")
    orbit = perturb_orbit(circular_orbit(40, DET), FlexModel.preset("carm"), seed=1)
    path = d / "scan.h5"
    simulate_scan(path, load_phantom("cho24"), orbit, FlexModel(name="none"),
                  SimulationSettings(noise=False, kind="intensity", i0=1e5), command="test")
    r = CliRunner().invoke(main, ["reconstruct", str(path), *SIZE, "-o", str(d / "incore.h5"), "--quiet"])
    assert r.exit_code == 0, r.output
    return path, read_volume(d / "incore.h5").data


def _leftovers(folder, keep):
    return sorted(p.name for p in folder.iterdir() if p.name not in keep)


def test_slabs_equal_in_core_and_write_a_chunked_volume(scan, tmp_path):
    path, ref = scan
    out, tif = tmp_path / "vol.h5", tmp_path / "vol.tif"
    r = CliRunner().invoke(main, ["reconstruct", str(path), *SIZE, "--slab", "7", "--tiff", str(tif), "-o", str(out),
                                  "--json"])
    assert r.exit_code == 0, r.output
    data = read_volume(out).data
    assert data.shape == ref.shape == (36, 30, 40)
    assert _rel_rms(data, ref) < 1e-6
    np.testing.assert_array_equal(tifffile.imread(tif), np.transpose(data, (1, 0, 2)))
    with h5py.File(out) as f:
        assert f["volume"].attrs["units"] == "1/mm" and 7 % f["volume"].chunks[1] == 0  # a chunk in one slab
        assert '"slab": 7' in f.attrs["settings"]
    assert _leftovers(tmp_path, {"vol.h5", "vol.tif"}) == []  # the filtered projections are gone


def test_rows_needed_hold_every_voxel_of_the_slab():
    orbit = perturb_orbit(circular_orbit(12, DET), FlexModel.preset("carm"), seed=3)
    m = orbit.matrices()
    m = m / np.linalg.norm(m[:, 2, :3], axis=1)[:, None, None]
    m *= np.where(m[:, 2, 3] < 0, 1.0, -1.0)[:, None, None]
    sub = slab_volume(Volume.centred((20, 30, 18), 3.0), 11, 17)
    rows = rows_needed(m, sub, DET.n_v)
    g = np.stack(np.meshgrid(sub.axis(0), sub.axis(1), sub.axis(2), indexing="ij"), -1).reshape(-1, 3)
    h = np.einsum("nij,pj->npi", m[:, :, :3], g) + m[:, None, :, 3]
    v = h[..., 1] / h[..., 2]
    on = (v >= 0) & (v <= DET.n_v - 1)
    assert on.any()
    seen = on.any(1)
    lo = np.where(on, v, np.inf).min(1)[seen]
    hi = np.where(on, v, -np.inf).max(1)[seen]
    assert np.all(rows[seen, 0] <= np.floor(lo))  # bilinear reads rows floor(v) and floor(v) + 1
    assert np.all(rows[seen, 1] >= np.minimum(np.floor(hi) + 1, DET.n_v - 1))
    assert np.all(rows[:, 1] - rows[:, 0] < DET.n_v - 1)  # a slab needs fewer rows than the panel


def test_a_failed_slab_run_leaves_no_output_and_no_temporary(scan, tmp_path):
    path, _ = scan
    out = tmp_path / "vol.h5"

    def boom(n, total=None):
        if total is None:
            raise RuntimeError("stop")

    with pytest.raises(RuntimeError):
        reconstruct_to_file(path, out, size=(40, 30, 36), voxel=3.0, slab=4, progress=boom)
    assert _leftovers(tmp_path, set()) == []


@pytest.mark.slow
def test_dask_local_cluster_with_a_killed_worker_gives_the_same_volume(scan, tmp_path):
    pytest.importorskip("distributed")
    psutil = pytest.importorskip("psutil")
    path, ref = scan
    r = CliRunner().invoke(main, ["reconstruct", str(path), *SIZE, "--slab", "2", "-o", str(tmp_path / "inproc.h5"),
                                  "--quiet"])
    assert r.exit_code == 0, r.output
    inproc = read_volume(tmp_path / "inproc.h5").data
    counts, killed = [], []

    def kill_a_worker(n, total=None):
        counts.append((n, total))
        if n == 1 and not killed:  # the first slab is back: the others are queued or running
            me = psutil.Process()
            workers = [c for c in me.children() if "spawn_main" in " ".join(c.cmdline())]
            assert len(workers) == 2
            workers[0].send_signal(signal.SIGKILL)
            killed.append(workers[0].pid)

    s = reconstruct_to_file(path, tmp_path / "dask.h5", size=(40, 30, 36), voxel=3.0, slab=2, scheduler="local:2",
                            progress=kill_a_worker)
    assert killed  # one worker died mid-run; Dask reran its slab elsewhere
    assert counts[0] == (0, 15) and counts[1:] == [(1, None)] * 15  # the bar counts slabs
    data = read_volume(tmp_path / "dask.h5").data
    np.testing.assert_array_equal(data, inproc)  # the same slabs, wherever they ran
    assert _rel_rms(data, ref) < 1e-6
    assert s.scheduler == "local:2" and s.slab == 2
    assert _leftovers(tmp_path, {"inproc.h5", "dask.h5"}) == []


def test_scheduler_errors_are_one_line(scan, tmp_path, monkeypatch):
    path, _ = scan
    out = tmp_path / "vol.h5"
    for args, msg in ((["--scheduler", "cluster"], "expected local:N"),
                      (["--scheduler", "local:0"], "between 1 and 1024"),
                      (["--slab", "4", "--scratch", str(tmp_path / "nope")], "not a folder")):
        r = CliRunner().invoke(main, ["reconstruct", str(path), *SIZE, *args, "-o", str(out)])
        assert r.exit_code == 2 and msg in r.output, r.output
        assert r.output.strip().count("\n") == 0 and r.output.startswith("cbctcal: error:")
    monkeypatch.setitem(sys.modules, "distributed", None)  # dask not installed
    r = CliRunner().invoke(main, ["reconstruct", str(path), *SIZE, "--scheduler", "local:2", "-o", str(out)])
    assert r.exit_code == 2 and "pip install 'cbctcal[dask]'" in r.output, r.output
    assert r.output.strip().count("\n") == 0
    assert _leftovers(tmp_path, set()) == []
    with pytest.raises(ReconstructionError):
        reconstruct_to_file(path, out, size=(40, 30, 36), voxel=3.0, slab=0)


def test_a_running_scheduler_by_its_tcp_address(scan, tmp_path):
    distributed = pytest.importorskip("distributed")
    path, ref = scan
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                                   dashboard_address=None) as c:
        assert c.scheduler_address.startswith("tcp://")
        s = reconstruct_to_file(path, tmp_path / "vol.h5", size=(40, 30, 36), voxel=3.0, scheduler=c.scheduler_address)
    assert s.slab == 30  # the default slab (32) capped at the volume's 30 rows
    assert _rel_rms(read_volume(tmp_path / "vol.h5").data, ref) < 1e-6


def test_a_slab_is_the_same_whatever_the_chunk_of_views_it_reads(scan, tmp_path):
    """backproject_slab reads each chunk of views into one buffer sized for the largest (views x the rows
    they need differ from chunk to chunk): chunks of 1, 7 (a short last one) and every view agree, and
    equal the in-core volume's rows; the filtered projections are one contiguous float32 dataset."""
    from cbctcal.io import read_scan_info
    from cbctcal.reconstruct import FDK, backproject_slab, filter_to_file, release_free_memory

    path, ref = scan
    info = read_scan_info(path)
    volume = Volume.centred((40, 30, 36), 3.0)
    fdk = FDK(info.nominal, volume, kind=info.kind, i0=info.i0, slab=8)
    filtered = tmp_path / "filtered.h5"
    filter_to_file(path, fdk, filtered, chunk=3)
    release_free_memory()  # harmless wherever it runs
    with h5py.File(filtered) as f:
        ds = f["filtered"]
        assert ds.shape == (40, DET.n_v, DET.n_u) and ds.dtype == np.float32 and ds.chunks is None
        assert ds.attrs["units"] == "mm"
    args = (str(filtered), fdk.mats, volume.shape, volume.spacing, volume.origin, 11, 19)
    slabs = [backproject_slab(*args, chunk=c) for c in (1, 7, 40)]
    assert all(j0 == 11 and s.shape == (36, 8, 40) for j0, s in slabs)
    np.testing.assert_array_equal(slabs[0][1], slabs[1][1])
    np.testing.assert_array_equal(slabs[0][1], slabs[2][1])
    assert _rel_rms(slabs[0][1], ref[:, 11:19, :]) < 1e-6
