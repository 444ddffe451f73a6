"""HDF5 files and the CLI: round trip, schema checks, atomic writes, no clobbering, clear errors."""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal import __version__
from cbctcal.cli import main
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel
from cbctcal.io import (
    SCAN_SCHEMA, FormatError, atomic_h5, iter_projections, read_scan_info,
)
from cbctcal.phantom import load_phantom
from cbctcal.simulate import SimulationSettings, line_integrals, simulate_scan

SMALL = ["--views", "6", "--cols", "96", "--rows", "80", "--pitch", "1.6"]


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    path = tmp_path_factory.mktemp("scan") / "scan.h5"
    det = Detector(96, 80, 1.6, 1.6)
    nominal = circular_orbit(6, det, lateral_offset=10.0)
    summary = simulate_scan(path, load_phantom("cho24"), nominal, FlexModel.preset("linac"),
                            SimulationSettings(i0=1e5, noise=False, kind="line_integral", seed=4), command="test")
    return path, nominal, summary


def test_scan_round_trip(scan):
    path, nominal, summary = scan
    info = read_scan_info(path)
    assert info.kind == "line_integral" and info.n_views == 6
    np.testing.assert_allclose(info.nominal.params, nominal.params, atol=1e-12)
    assert info.nominal.detector == nominal.detector
    assert info.phantom.name == "cho24" and info.phantom.n_bbs == 25
    np.testing.assert_allclose(info.phantom.world_bbs(), load_phantom("cho24").world_bbs())
    # the truth: perturbed orbit, whose projections of the BBs are the stored centres
    assert np.abs(info.truth.orbit.params - nominal.params).max() > 1e-3
    np.testing.assert_allclose(info.truth.orbit.project(info.phantom.world_bbs()), info.truth.bb_uv, atol=1e-9)
    with h5py.File(path) as f:
        np.testing.assert_allclose(f["truth/geometry/matrices"][()], info.truth.orbit.matrices(), atol=1e-12)
    # the projections are the noise-free line integrals of the true orbit
    blocks = np.concatenate([b for _, b in iter_projections(path, chunk=4)])
    np.testing.assert_allclose(blocks, line_integrals(info.truth.orbit, info.phantom), atol=1e-6)
    assert info.provenance["cbctcal_version"] == __version__
    assert info.provenance["command"] == "test"
    assert info.provenance["schema"] == SCAN_SCHEMA


def test_every_dataset_has_units(scan):
    path = scan[0]
    missing = []
    with h5py.File(path) as f:
        f.visititems(lambda name, obj: missing.append(name) if isinstance(obj, h5py.Dataset)
                     and "units" not in obj.attrs else None)
        for k in ("schema", "schema_version", "cbctcal_version", "command", "created"):
            assert k in f.attrs
    assert missing == []


def test_schema_checks(tmp_path, scan):
    with pytest.raises(FormatError, match="no such file"):
        read_scan_info(tmp_path / "nope.h5")
    txt = tmp_path / "not.h5"
    txt.write_text("hello")
    with pytest.raises(FormatError, match="not an HDF5 file"):
        read_scan_info(txt)
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = 1
    with pytest.raises(FormatError, match="not a cbctcal file"):
        read_scan_info(foreign)
    newer = tmp_path / "newer.h5"
    newer.write_bytes(scan[0].read_bytes())
    with h5py.File(newer, "a") as f:
        f.attrs["schema_version"] = 99
    with pytest.raises(FormatError, match="newer than this cbctcal"):
        read_scan_info(newer)
    other = tmp_path / "other.h5"
    other.write_bytes(scan[0].read_bytes())
    with h5py.File(other, "a") as f:
        f.attrs["schema"] = "cbctcal-volume"
    with pytest.raises(FormatError, match="cbctcal-volume file"):
        read_scan_info(other)


def test_nan_projection_is_reported(tmp_path, scan):
    bad = tmp_path / "nan.h5"
    bad.write_bytes(scan[0].read_bytes())
    with h5py.File(bad, "a") as f:
        f["projections"][3, 10, 10] = np.nan
    with pytest.raises(FormatError, match="projection 3 contains NaN"):
        list(iter_projections(bad))


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.h5"
    with pytest.raises(RuntimeError):
        with atomic_h5(target, SCAN_SCHEMA) as f:
            f["x"] = 1
            raise RuntimeError("crash mid-write")
    assert list(tmp_path.iterdir()) == []
    # an existing file survives a failed overwrite untouched
    target.write_bytes(b"precious")
    with pytest.raises(RuntimeError):
        with atomic_h5(target, SCAN_SCHEMA, force=True) as f:
            raise RuntimeError("crash")
    assert target.read_bytes() == b"precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.h5"]


def test_refuses_to_clobber_without_force(tmp_path):
    target = tmp_path / "out.h5"
    target.write_bytes(b"precious")
    with pytest.raises(FormatError, match="--force"):
        with atomic_h5(target, SCAN_SCHEMA):
            pass
    assert target.read_bytes() == b"precious"
    with atomic_h5(target, SCAN_SCHEMA, force=True) as f:
        f.attrs["x"] = 1
    with h5py.File(target) as f:
        assert f.attrs["schema"] == SCAN_SCHEMA


def test_write_scan_is_atomic_refuses_to_clobber_and_lays_out_the_import_group(tmp_path):
    from cbctcal.io import write_scan

    nominal = circular_orbit(3, Detector(8, 6, 1.0, 1.0))
    target = tmp_path / "imp.h5"
    with pytest.raises(RuntimeError):
        with write_scan(target, nominal, "intensity", 100.0) as w:
            w.write(0, np.ones((2, 6, 8), np.float32))
            raise RuntimeError("crash mid-write")
    assert list(tmp_path.iterdir()) == []
    target.write_bytes(b"precious")
    with pytest.raises(FormatError, match="--force"):
        with write_scan(target, nominal, "intensity", 100.0):
            pass
    assert target.read_bytes() == b"precious"
    with write_scan(target, nominal, "intensity", 100.0, force=True, command="test") as w:
        w.phantom(load_phantom("cho24"))
        w.write(0, np.full((3, 6, 8), 50.0, np.float32))
        w.import_settings({"kind": "intensity", "files": [tmp_path / "a.his"]})
    info = read_scan_info(target)
    assert info.kind == "intensity" and info.i0 == 100.0 and info.n_views == 3 and info.phantom is not None
    with h5py.File(target) as f:
        assert json.loads(f["import"].attrs["settings"]) == {"kind": "intensity", "files": [str(tmp_path / "a.his")]}
        assert f.attrs["command"] == "test" and f["projections"].attrs["units"] == "counts"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["imp.h5"]


def test_scan_writer_filters_chunks_as_hdf5_does(tmp_path):
    """ScanWriter compresses the views of a block on threads and writes the chunks directly: the file
    reads back exactly, every chunk went through both filters (mask 0) and decompresses to the same
    bytes as HDF5's own pipeline makes of the view; an incompressible view is left to HDF5."""
    from cbctcal.io import write_scan

    rng = np.random.default_rng(3)
    nominal = circular_orbit(5, Detector(40, 30, 1.0, 1.0))
    block = np.round(rng.normal(1000, 30, (4, 30, 40))).astype(np.float32)  # compressible (integer counts)
    noise = rng.random((1, 30, 40)).astype(np.float32)  # random mantissas: deflate does not shrink them
    path = tmp_path / "s.h5"
    with write_scan(path, nominal, "intensity", 1e3) as w:
        assert w._workers >= 1
        w._workers = 2  # the threaded path, whatever this machine's cores
        w.write(0, block)
        w.write(4, noise)
    ref = tmp_path / "ref.h5"
    with h5py.File(ref, "w") as f:  # HDF5's own pipeline, the same filters
        f.create_dataset("p", data=block, chunks=(1, 30, 40), compression="gzip", compression_opts=1, shuffle=True)
    with h5py.File(path) as f, h5py.File(ref) as g:
        ds = f["projections"]
        np.testing.assert_array_equal(ds[:4], block)
        np.testing.assert_array_equal(ds[4:], noise)
        plist = ds.id.get_create_plist()
        assert [plist.get_filter(k)[0] for k in range(plist.get_nfilters())] == \
            [h5py.h5z.FILTER_SHUFFLE, h5py.h5z.FILTER_DEFLATE]
        import zlib
        for k in range(4):
            mask, mine = ds.id.read_direct_chunk((k, 0, 0))
            gmask, theirs = g["p"].id.read_direct_chunk((k, 0, 0))
            assert mask == 0 and gmask == 0
            assert zlib.decompress(mine) == zlib.decompress(theirs)


# ---- CLI ----------------------------------------------------------------------------------

def test_cli_simulate_then_info_json(tmp_path):
    out = tmp_path / "s.h5"
    r = CliRunner().invoke(main, ["simulate", *SMALL, "--seed", "2", "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output)
    assert summary["views"] == 6 and summary["bbs"] == 25 and summary["cbctcal_version"] == __version__
    r = CliRunner().invoke(main, ["info", str(out), "--json"])
    assert r.exit_code == 0
    info = json.loads(r.output)
    assert info["schema"] == SCAN_SCHEMA and info["views"] == 6 and info["truth"] is True
    assert "simulate" in info["command"]


def test_cli_same_command_same_file(tmp_path):
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    for p in (a, b):
        assert CliRunner().invoke(main, ["simulate", *SMALL, "--i0", "1e4", "-o", str(p), "-q"]).exit_code == 0
    with h5py.File(a) as fa, h5py.File(b) as fb:
        np.testing.assert_array_equal(fa["projections"][()], fb["projections"][()])
        np.testing.assert_array_equal(fa["truth/bb_uv"][()], fb["truth/bb_uv"][()])


def _run(*args):
    """Run the installed console entry point as a user would (real process, real stderr)."""
    return subprocess.run([sys.executable, "-m", "cbctcal", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.slow
def test_cli_user_errors_are_one_line_exit_2(tmp_path):
    existing = tmp_path / "x.h5"
    existing.write_bytes(b"precious")
    cases = [
        ["info", str(tmp_path / "missing.h5")],
        ["info", str(existing)],  # not HDF5
        ["simulate", *SMALL, "-o", str(existing)],  # exists, no --force
        ["simulate", *SMALL, "--phantom", "no-such-phantom", "-o", str(tmp_path / "y.h5")],
        ["simulate", *SMALL, "--flexmap", "wobbly", "-o", str(tmp_path / "y.h5")],
        ["simulate", *SMALL, "-o", str(tmp_path / "no-dir" / "y.h5")],
    ]
    for args in cases:
        r = _run(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert "Traceback" not in r.stderr
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("cbctcal: error:"), (args, r.stderr)
    assert existing.read_bytes() == b"precious"
    assert not (tmp_path / "y.h5").exists()


def test_cli_info_reports_the_scans_true_flexmap(scan):
    """`info --json` on a simulated scan: the flexmap by name and each channel's peak |deviation|
    over the orbit, equal to the preset evaluated at the scan's gantry angles (mm and degrees)."""
    path, nominal, _ = scan
    r = CliRunner().invoke(main, ["info", str(path), "--json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.output)
    assert info["flexmap"] == "linac" and info["views"] == 6 and info["truth"] is True
    want = FlexModel.preset("linac").evaluate(nominal.param("gantry"), 4)
    assert set(info["flexmap_peak"]) == set(want)
    for c, v in want.items():
        peak = info["flexmap_peak"][c]
        assert peak["units"] == ("mm" if c.startswith(("source", "detector")) else "deg"), c
        assert peak["max_abs"] == pytest.approx(float(np.abs(v).max()), rel=1e-12, abs=1e-15), c
    assert max(p["max_abs"] for p in info["flexmap_peak"].values()) > 0.5  # the linac preset flexes


@pytest.mark.slow
def test_bad_phantom_file_is_a_clear_error(tmp_path):
    p = tmp_path / "p.json"
    p.write_text(json.dumps({"schema": "cbctcal-phantom", "schema_version": 1, "kind": "two-ring",
                             "rings": {"n_per_ring": 12}}))
    r = _run("simulate", *SMALL, "--phantom", str(p), "-o", str(tmp_path / "o.h5"))
    assert r.returncode == 2 and "ring_diameter" in r.stderr and "Traceback" not in r.stderr
    p.write_text("{not json")
    r = _run("simulate", *SMALL, "--phantom", str(p), "-o", str(tmp_path / "o.h5"))
    assert r.returncode == 2 and "cannot read phantom file" in r.stderr


def test_one_tiff_writer_gives_the_same_bytes_in_memory_and_slab_by_slab(tmp_path):
    """``write_tiff_stack``: an array written at once, the same read slab by slab from an HDF5
    dataset (``reconstruct --slab --tiff``) and the plain ``tifffile`` stack it always wrote are one file."""
    import tifffile

    from cbctcal.io import write_tiff_stack

    vol = np.random.default_rng(3).normal(size=(5, 7, 9)).astype(np.float32)
    spacing = (0.5, 0.7, 0.9)
    write_tiff_stack(tmp_path / "a.tif", vol, spacing)
    with h5py.File(tmp_path / "v.h5", "w") as f:
        ds = f.create_dataset("volume", data=vol, chunks=(5, 2, 9))
        write_tiff_stack(tmp_path / "b.tif", ds, spacing, slabs=[(0, 3), (3, 6), (6, 7)])
    tifffile.imwrite(tmp_path / "c.tif", np.ascontiguousarray(np.transpose(vol, (1, 0, 2))), imagej=True,
                     resolution=(1 / 0.5, 1 / 0.9), metadata={"spacing": 0.7, "unit": "mm", "axes": "ZYX"})
    a = (tmp_path / "a.tif").read_bytes()
    assert a == (tmp_path / "b.tif").read_bytes() == (tmp_path / "c.tif").read_bytes()
    np.testing.assert_array_equal(tifffile.imread(tmp_path / "a.tif"), np.transpose(vol, (1, 0, 2)))
    with pytest.raises(FormatError, match="exists"):
        write_tiff_stack(tmp_path / "a.tif", vol, spacing)


def test_scratch_file_of_filtered_projections(tmp_path):
    """The slab path's scratch file: made beside the output (or in ``--scratch``), written and read
    back as ``filtered``; a folder that is not one, and a file no worker can read, are one line."""
    from cbctcal.grid import ReconstructionError
    from cbctcal.io import create_filtered, open_filtered, scratch_file

    out = tmp_path / "vol.h5"
    path = scratch_file(out, None)
    assert path.parent == tmp_path and path.name.startswith(".vol.h5.filtered.") and path.stat().st_size == 0
    data = np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4)
    with create_filtered(path, data.shape) as ds:
        ds[:] = data
    with open_filtered(str(path)) as ds:
        assert ds.attrs["units"] == "mm" and ds.dtype == np.float32 and ds.chunks is None
        np.testing.assert_array_equal(ds[...], data)
    (tmp_path / "s").mkdir()
    assert scratch_file(out, tmp_path / "s").parent == tmp_path / "s"
    with pytest.raises(ReconstructionError, match="not a folder"):
        scratch_file(out, tmp_path / "nope")
    with pytest.raises(ReconstructionError, match="cannot read the filtered projections"):
        with open_filtered(tmp_path / "gone.h5"):
            pass


def test_io_imports_only_what_sits_below_it():
    """io stores the records of :mod:`cbctcal.measured`; it imports no step (no detect, calibrate,
    reconstruct ...), not even for type hints, so no step's import can come back to it."""
    import ast
    from pathlib import Path

    import cbctcal.io

    steps = {"calib", "calibrate", "cli", "compare", "detect", "experiment", "export", "history", "importers",
             "phantom_measure", "qa", "reconstruct", "report", "simulate", "summary"}
    seen = set()
    for path in Path(cbctcal.io.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level >= 2:
                seen.add((node.module or "").split(".")[0])
            elif isinstance(node, (ast.Import, ast.ImportFrom)) and not getattr(node, "level", 0):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                assert not any(n.startswith("cbctcal") for n in names), (path.name, names)
    assert "measured" in seen and not seen & steps, seen & steps
