"""Issue 17, items 8, 10, 11, 12 and 13: every number and every file checked before it is used.

Each test reproduces the issue's cases and asserts one ``cbctcal: error:`` line and exit 2 (or,
for a library user, one exception naming the value)."""

from __future__ import annotations

import copy
import json
import shutil
import subprocess
import sys

import click
import h5py
import numpy as np
import pytest

from cbctcal.cli import main
from cbctcal.geometry import Detector, GeometryError, circular_orbit
from cbctcal.flex import FlexModel
from cbctcal.io import FormatError, read_bbs, read_flexmap, read_scan_info, read_volume
from cbctcal.phantom import PHANTOM_DIR, PhantomError, load_phantom, phantom_from_dict
from cbctcal.grid import Volume
from cbctcal.reconstruct import FDK, ReconstructionError
from cbctcal.simulate import SimulationError, SimulationSettings
from cbctcal.cli.types import Finite, FiniteOr

from .tiny_files import make_tiny_files, run


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return make_tiny_files(tmp_path_factory.mktemp("hardening"))


def one_error(r, *needles):
    """Exit 2 with exactly one ``cbctcal: error:`` line holding every needle; no traceback."""
    assert r.exit_code == 2, (r.exit_code, r.output)
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    errs = [ln for ln in r.stderr.splitlines() if ln.startswith("cbctcal: error:")]
    assert len(errs) == 1, r.stderr
    assert "Traceback" not in r.stderr
    for n in needles:
        assert n in errs[0], (n, errs[0])
    return errs[0]


# -- item 8: every option and every number from a file finite and in range --------------------

def _numeric_params():
    """(command path, parameter) for every parameter of every command whose type is numeric."""
    def walk(cmd, path):
        if isinstance(cmd, click.Group):
            for name, sub in cmd.commands.items():
                yield from walk(sub, path + [name])
        for p in cmd.params:
            yield path, p

    for path, p in walk(main, []):
        types = p.type.types if isinstance(p.type, click.Tuple) else [p.type]
        for t in types:
            yield " ".join(path), p, t


def test_every_numeric_option_is_finite():
    numeric = [(c, p.name, t) for c, p, t in _numeric_params()
               if isinstance(t, (click.types.FloatParamType, click.types.IntParamType, Finite, FiniteOr))]
    assert len(numeric) > 60
    plain = [(c, n, type(t).__name__) for c, n, t in numeric if not isinstance(t, (Finite, FiniteOr))]
    assert plain == [], f"numeric options without the Finite type: {plain}"


@pytest.mark.parametrize("args, needle", [
    (["detect", "S", "-o", "O", "--max-offset", "nan"], "--max-offset"),
    (["detect", "S", "-o", "O", "--max-moved", "nan"], "--max-moved"),
    (["calibrate", "S", "-o", "O", "--max-rms", "nan"], "--max-rms"),
    (["compare", "S", "S", "--smooth", "nan"], "--smooth"),
    (["import", "S", "--phantom", "cho24", "--pitch", "0.8", "--sid", "1000", "--sdd", "1536", "--i0", "inf",
      "-o", "O"], "--i0"),
    (["import", "S", "--phantom", "cho24", "--pitch", "inf", "-o", "O"], "--pitch"),
    (["import", "S", "--phantom", "cho24", "--pitch", "0.8", "--origin", "nan", "0", "-o", "O"], "--origin"),
    (["simulate", "--pitch", "inf", "-o", "O"], "--pitch"),
    (["qa", "S", "--fwhm-max", "nan"], "--fwhm-max"),
    (["qa", "S", "--contrast-reference", "inf"], "--contrast-reference"),
])
def test_nan_and_inf_options_are_refused(files, tmp_path, args, needle):
    args = [str(files["scan"]) if a == "S" else str(tmp_path / "o.h5") if a == "O" else a for a in args]
    one_error(run(*args), needle)
    assert not (tmp_path / "o.h5").exists()


def test_the_same_flexmap_twice_is_not_pooled(files, tmp_path):
    out = tmp_path / "p.json"
    one_error(run("phantom", "measure", files["flexmap"], files["flexmap"], "-o", out), "given twice")
    link = tmp_path / "link.h5"
    link.symlink_to(files["flexmap"])
    one_error(run("phantom", "measure", files["flexmap"], link, "-o", out), "given twice")
    assert not out.exists()


def test_library_settings_refuse_nan():
    for kw, needle in [({"i0": float("nan")}, "I0"), ({"i0": float("inf")}, "I0"), ({"blur_sigma_px": np.nan}, "blur"),
                       ({"seed": -1}, "seed"), ({"i0": 1e20}, "I0"), ({"ss_sphere": 2.5}, "supersampling")]:
        with pytest.raises(SimulationError, match=needle):
            SimulationSettings(**kw)
    with pytest.raises(GeometryError, match="SID < SDD"):
        circular_orbit(4, Detector(16, 16, 1.0, 1.0), sid=1500, sdd=1000)


# -- item 10: strict phantom and flexmap schemas ----------------------------------------------

def _cho24():
    return json.loads((PHANTOM_DIR / "cho24.json").read_text())


@pytest.mark.parametrize("mutate, needle", [
    (lambda d: d.update(wire=d.pop("wires")), "did you mean 'wires'"),
    (lambda d: d.update(marker=d.pop("markers")), "did you mean 'markers'"),
    (lambda d: d["pose"].update(offset=d["pose"].pop("offset_mm")), "did you mean 'offset_mm'"),
    (lambda d: d["rings"].update(start_azimuth=0.0), "did you mean 'start_azimuth_deg'"),
    (lambda d: d["rings"].update(bb_materal="steel"), "did you mean 'bb_material'"),
    (lambda d: d.update(comment="x"), "unknown key 'comment'"),
    (lambda d: d["rings"].update(bb_diameter=True), "bb_diameter must be a number, got a boolean"),
    (lambda d: d["rings"].update(n_per_ring=12.7), "n_per_ring must be an integer"),
    (lambda d: d["rings"].update(ring_y=[float("nan"), 50.0]), "ring_y[0]"),
    (lambda d: d["materials"].update(steel=-0.47), "materials.steel"),
    (lambda d: d["rings"].update(ring_diameter=1e308), "ring_diameter"),
    (lambda d: d["rings"].update(n_per_ring=10 ** 7), "n_per_ring"),
    (lambda d: d.update(rings=[d["rings"]]), "rings must be an object"),
    (lambda d: d["rings"].update(ring_diameter="100"), "must be a number, got a string"),
])
def test_phantom_schema_mistakes_are_one_line_naming_the_key(mutate, needle):
    d = copy.deepcopy(_cho24())
    mutate(d)
    with pytest.raises(PhantomError) as e:
        phantom_from_dict(d)
    assert needle in str(e.value)
    assert "\n" not in str(e.value)


def test_phantom_files_refuse_duplicate_keys_and_labels_and_bundled_ones_load(tmp_path, files):
    p = tmp_path / "dup.json"
    p.write_text('{"schema": "cbctcal-phantom", ' + (PHANTOM_DIR / "cho24.json").read_text().strip()[1:])
    with pytest.raises(PhantomError, match="duplicate key 'schema'"):
        load_phantom(p)
    bl = json.loads((PHANTOM_DIR / "example-bblist.json").read_text())
    bl["bbs"][1]["index"] = 0
    with pytest.raises(PhantomError, match="label"):
        phantom_from_dict(bl)
    d = _cho24()
    d["fabrication_tolerance_mm"] = 0.05  # issue 16's optional field
    assert phantom_from_dict(d).n_bbs == 25
    for q in PHANTOM_DIR.glob("*.json"):  # every bundled phantom loads
        assert load_phantom(q.stem).n_bbs >= 1
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**_cho24(), "wire": []}))
    one_error(run("simulate", "--phantom", bad, "-o", tmp_path / "s.h5"), "wire", "did you mean 'wires'")


@pytest.mark.parametrize("doc, needle", [
    ({"channel": {"detector_u": {"offset": 1}}}, "did you mean 'channels'"),
    ({"chanels": {}}, "did you mean 'channels'"),
    ({}, "missing key 'channels'"),
    ({"channels": {"detector_uu": {"offset": 1}}}, "did you mean 'detector_u'"),
    ({"channels": {"detector_u": {"ofset": 1}}}, "did you mean 'offset'"),
    ({"channels": {"detector_u": {"offset": "1"}}}, "must be a number"),
    ({"channels": {"detector_u": {"cos": [float("nan")]}}}, "NaN"),
    ({"channels": {"detector_u": {"jitter": -1}}}, "jitter"),
    ({"channels": []}, "must be an object"),
])
def test_flexmap_spec_mistakes_are_one_line_naming_the_file(tmp_path, doc, needle):
    p = tmp_path / "f.json"
    p.write_text(json.dumps(doc, allow_nan=True))
    with pytest.raises(GeometryError) as e:
        FlexModel.from_spec(str(p))
    assert needle in str(e.value) and str(p) in str(e.value)
    r = run("simulate", "--views", "2", "--cols", "16", "--rows", "16", "--pitch", "8", "--flexmap", p,
            "-o", tmp_path / "s.h5")
    one_error(r, str(p))
    assert FlexModel.from_spec("linac").channels  # presets still load


# -- item 11: no segfault on infinite or NaN volume geometry ---------------------------------

@pytest.mark.slow
def test_inf_and_nan_volume_geometry_is_refused_without_a_crash(files, tmp_path):
    out = tmp_path / "v.h5"
    for extra in (["--voxel", "inf"], ["--center", "nan", "0", "0"], ["--center", "inf", "0", "0"]):
        # in a subprocess: a segfault would show as a negative return code, not kill the test run
        r = subprocess.run([sys.executable, "-m", "cbctcal", "reconstruct", str(files["scan"]), "-o", str(out), *extra],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, (extra, r.returncode, r.stderr)
        assert r.stderr.count("cbctcal: error:") == 1 and extra[0] in r.stderr
    assert not out.exists()
    # library users: the grid and the geometry are checked before the numba kernel sees them
    with pytest.raises(ReconstructionError, match="finite"):
        Volume.centred((8, 8, 8), float("inf"))
    with pytest.raises(ReconstructionError, match="finite"):
        Volume.centred((8, 8, 8), 1.0, (np.nan, 0, 0))
    orbit = read_scan_info(files["scan"]).nominal
    p = orbit.params.copy()
    p[3, 0] = np.nan
    with pytest.raises(GeometryError, match="NaN"):
        type(orbit)(p, orbit.detector)
    orbit.params[3, 0] = np.nan  # edited in place, past the Orbit's own check: FDK still refuses it
    with pytest.raises(ReconstructionError, match="view"):
        FDK(orbit, Volume.centred((8, 8, 8), 4.0), kind="line_integral", i0=None)


# -- item 12: malformed HDF5 files are one line, naming the file and the dataset --------------

def _edit(src, dst, fn):
    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as f:
        fn(f)
    return dst


def _replace(f, name, data):
    del f[name]
    f.create_dataset(name, data=data)


@pytest.mark.parametrize("kind, edit, reader, needle", [
    ("scan", lambda f: f.attrs.__setitem__("schema_version", "1"), read_scan_info, "schema_version"),
    ("scan", lambda f: _replace(f, "geometry/sid", np.full(5, 1000.0)), read_scan_info, "views"),
    ("scan", lambda f: _replace(f, "geometry/sid", np.array(["a"] * 12, dtype=h5py.string_dtype())), read_scan_info,
     "/geometry/sid"),
    ("scan", lambda f: _replace(f, "projections", np.array([[["x"]]], dtype=h5py.string_dtype())), read_scan_info,
     "/projections"),
    ("scan", lambda f: _replace(f, "geometry/detector/pitch_u", np.nan), read_scan_info, "pitch_u"),
    ("scan", lambda f: f.__delitem__("geometry"), read_scan_info, "/geometry"),
    ("flexmap", lambda f: _replace(f, "calibration/std", np.zeros((12, 3))), read_flexmap, "/calibration/std"),
    ("flexmap", lambda f: f.__delitem__("nominal"), read_flexmap, "/nominal"),
    ("flexmap", lambda f: f["calibration"].attrs.__setitem__("summary", "{not json"), read_flexmap, "summary"),
    ("volume", lambda f: _replace(f, "spacing", np.ones(2)), read_volume, "/spacing"),
    ("bbs", lambda f: f.__delitem__("geometry"), read_bbs, "/geometry"),
    ("bbs", lambda f: f.__delitem__("phantom"), read_bbs, "/phantom"),
    ("bbs", lambda f: f["bbs"].attrs.__setitem__("notes", "{oops"), read_bbs, "notes"),
    ("bbs", lambda f: f["phantom"].attrs.__setitem__("phantom_json", "[1, 2]"), read_bbs, "/phantom"),
])
def test_malformed_files_are_one_line_naming_the_file_and_the_dataset(files, tmp_path, kind, edit, reader, needle):
    bad = _edit(files[kind], tmp_path / f"bad_{kind}.h5", edit)
    with pytest.raises(FormatError) as e:
        reader(bad)
    msg = str(e.value)
    assert str(bad) in msg and needle in msg and "\n" not in msg, msg


def test_bad_cli_options_and_files_are_one_error_line(files, tmp_path):
    sim = ["simulate", "--views", "2", "--cols", "16", "--rows", "16", "--pitch", "8", "-o", tmp_path / "s.h5"]
    for extra, needle in [(["--i0", "1e20"], "--i0"), (["--seed", "-1"], "--seed"), (["--blur", "inf"], "--blur"),
                          (["--flex-scale", "-1"], "--flex-scale")]:
        one_error(run(*sim, *extra), needle)
    bad = _edit(files["bbs"], tmp_path / "nogeo.h5", lambda f: f.__delitem__("geometry"))
    one_error(run("calibrate", bad, "-o", tmp_path / "fm.h5"), str(bad), "/geometry")
    bad = _edit(files["scan"], tmp_path / "strver.h5", lambda f: f.attrs.__setitem__("schema_version", "1"))
    one_error(run("reconstruct", bad, "-o", tmp_path / "v.h5"), "schema_version")
    assert not (tmp_path / "s.h5").exists() and not (tmp_path / "v.h5").exists()


# -- item 13: memory and time estimated before allocating --------------------------------------

def test_jobs_too_large_for_memory_or_time_are_refused_before_allocating(files, tmp_path):
    out = tmp_path / "v.h5"
    e = one_error(run("reconstruct", files["scan"], "--size", "4096", "4096", "4096", "-o", out), "256 GiB", "available")
    assert "--size" in e
    one_error(run("reconstruct", files["scan"], "--voxel", "0.001", "-o", out), "PiB", "available")
    one_error(run("simulate", "--blur", "1e6", "-o", tmp_path / "s.h5"), "blur", "panel")
    one_error(run("simulate", "--blur", "500", "--views", "100000", "-o", tmp_path / "s.h5"), "would take", "h limit")
    assert not out.exists() and not (tmp_path / "s.h5").exists()
    d = _cho24()
    d["rings"]["n_per_ring"] = 10 ** 7
    with pytest.raises(PhantomError, match="n_per_ring"):
        phantom_from_dict(d)


def test_the_memory_limit_is_the_available_memory(files, tmp_path, monkeypatch):
    monkeypatch.setenv("CBCTCAL_MEMORY_LIMIT", str(1 << 20))  # 1 MiB left
    one_error(run("reconstruct", files["scan"], "--size", "64", "64", "64", "-o", tmp_path / "v.h5"),
              "1 MiB available")
    monkeypatch.setenv("CBCTCAL_MEMORY_LIMIT", str(1 << 34))
    assert run("reconstruct", files["scan"], "--size", "8", "8", "8", "-o", tmp_path / "v.h5", "--quiet").exit_code == 0


def test_smooth_on_two_views_is_one_line(tmp_path):
    scan, bbs = tmp_path / "s2.h5", tmp_path / "b2.h5"
    assert run("simulate", "--views", "2", "--cols", "128", "--rows", "128", "--pitch", "1.6", "-o", scan,
               "--quiet").exit_code == 0
    assert run("detect", scan, "-o", bbs, "--quiet").exit_code == 0
    one_error(run("calibrate", bbs, "--method", "smooth", "-o", tmp_path / "f.h5"), "--method smooth", "at least 6")
    assert not (tmp_path / "f.h5").exists()
