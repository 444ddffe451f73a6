"""Pinned outputs: the demo pipeline's and a small experiment's JSON output and HDF5 files equal the copies
stored in ``tests/pinned/`` (made before issue 13's restructuring; an intended change of an output is
re-pinned on purpose with ``CBCTCAL_UPDATE_PINS=1 pytest tests/test_pinned.py`` and said in the commit).

What is compared: every JSON key and value (paths with the work folder replaced, wall-clock figures and
dates left out), and every HDF5 file's layout (groups, datasets, shapes, dtypes, attributes) and the
sum and sum of squares of each numeric dataset. Numbers agree when within 1e-3 relative or 1e-5 absolute
(mm, px, deg, ...). Other library versions move the iterative solvers' results at their own tolerances:
numpy 2.4.6, scipy 1.17.1 and numba 0.68.1 against the pins (made with the versions of 2026-12-15)
differ by at most 3.7e-4 relative where the difference is above 1e-6, and by at most 4.8e-6 where it is
above 1e-5 relative (MTF samples and per-BB positions near zero); 3481 comparisons failed the 1e-7
relative used before. A changed result beyond that, a key, a unit, a dtype or a dataset fails it.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal.cli import main

pytestmark = pytest.mark.slow  # the demo pipeline and an experiment, end to end

PINS = Path(__file__).parent / "pinned"
REPO = Path(__file__).resolve().parents[1]
UPDATE = os.environ.get("CBCTCAL_UPDATE_PINS") == "1"
# wall-clock figures, dates and versions of things outside the result
VOLATILE = {"mvoxel_view_per_s", "date", "created", "input_created", "elapsed_s", "wall_s", "seconds", "timings_s"}
WIRE_REGION = ["--size", "96", "160", "96", "--voxel", "0.15", "--center", "14.14", "0", "14.14"]


def _normalise(x, tmp: str):
    if isinstance(x, dict):
        return {k: _normalise(v, tmp) for k, v in x.items() if k not in VOLATILE}
    if isinstance(x, (list, tuple)):
        return [_normalise(v, tmp) for v in x]
    if isinstance(x, str):
        s = x.replace(tmp, "<tmp>")
        if s[:1] in "{[":  # a JSON document kept in an attribute
            try:
                return {"<json>": _normalise(json.loads(s), tmp)}
            except ValueError:
                pass
        return s
    if isinstance(x, bytes):
        return _normalise(x.decode("utf-8", "replace"), tmp)
    if isinstance(x, np.ndarray):
        return _normalise(x.tolist(), tmp)
    if isinstance(x, np.generic):
        return x.item()
    return x


def _h5_fingerprint(path: Path, tmp: str) -> dict:
    out = {}

    def visit(name, obj):
        entry = {"attrs": _normalise(dict(obj.attrs), tmp)}
        if isinstance(obj, h5py.Dataset):
            entry["shape"] = list(obj.shape)
            entry["dtype"] = str(obj.dtype)
            if obj.dtype.kind in "fiub":
                a = np.asarray(obj[()], dtype=np.float64)
                fin = a[np.isfinite(a)]
                entry["sum"] = float(fin.sum())
                entry["sumsq"] = float((fin * fin).sum())
                entry["nonfinite"] = int(a.size - fin.size)
            else:
                entry["value"] = _normalise(obj[()], tmp)
        out[name] = entry

    with h5py.File(path, "r") as f:
        out["/"] = {"attrs": _normalise(dict(f.attrs), tmp)}
        f.visititems(visit)
    return out


def _diff(a, b, where="", out=None, rel=1e-3, abs_=1e-5):
    """Differences between the pinned value a and the new value b (a list of lines, empty when equal)."""
    out = [] if out is None else out
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in b:
                out.append(f"{where}/{k}: missing now")
            elif k not in a:
                out.append(f"{where}/{k}: new (not pinned)")
            else:
                _diff(a[k], b[k], f"{where}/{k}", out, rel, abs_)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(f"{where}: length {len(a)} pinned, {len(b)} now")
        else:
            for i, (x, y) in enumerate(zip(a, b)):
                _diff(x, y, f"{where}[{i}]", out, rel, abs_)
    elif isinstance(a, bool) or isinstance(b, bool) or not (isinstance(a, (int, float)) and isinstance(b, (int, float))):
        if a != b and not (a is None and b is None):
            out.append(f"{where}: {a!r} pinned, {b!r} now")
    else:
        if type(a) is not type(b) and not (isinstance(a, float) and isinstance(b, float)):
            out.append(f"{where}: type {type(a).__name__} pinned, {type(b).__name__} now")
        elif isinstance(a, float) and (math.isnan(a) or math.isnan(b)):
            if not (math.isnan(a) and math.isnan(b)):
                out.append(f"{where}: {a!r} pinned, {b!r} now")
        elif not math.isclose(a, b, rel_tol=rel, abs_tol=abs_):
            out.append(f"{where}: {a!r} pinned, {b!r} now")
    return out


def _check(name: str, value) -> None:
    path = PINS / f"{name}.json"
    if UPDATE:
        PINS.mkdir(exist_ok=True)
        path.write_text(json.dumps(value, indent=1, sort_keys=True, allow_nan=True) + "\n")
        return
    pinned = json.loads(path.read_text())
    d = _diff(pinned, json.loads(json.dumps(value, allow_nan=True)))
    assert not d, f"{name} differs from the pinned copy ({len(d)} differences):\n" + "\n".join(d[:40])


def _run(args, tmp: str):
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, f"cbctcal {' '.join(args)} -> {r.exit_code}: {r.output[-2000:]}"
    return _normalise(json.loads(r.stdout), tmp)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The demo pipeline (the Makefile's `make demo` steps) with --json on every step."""
    d = tmp_path_factory.mktemp("demo")
    tmp = str(d)
    scan = str(d / "scan_small.h5")
    shutil.copy(REPO / "sample_data" / "scan_small.h5", scan)
    out = {}
    out["info"] = _run(["info", scan, "--json"], tmp)
    out["detect"] = _run(["detect", scan, "-o", f"{d}/bbs.h5", "--json"], tmp)
    out["calibrate"] = _run(["calibrate", f"{d}/bbs.h5", "-o", f"{d}/flexmap.h5", "--json"], tmp)
    out["reconstruct"] = _run(["reconstruct", scan, "--geometry", f"{d}/flexmap.h5", "-o", f"{d}/volume.h5",
                               "--json"], tmp)
    out["wire"] = _run(["reconstruct", scan, "--geometry", f"{d}/flexmap.h5", *WIRE_REGION, "-o", f"{d}/wire.h5",
                        "--json"], tmp)
    out["wire_nominal"] = _run(["reconstruct", scan, "--geometry", "nominal", *WIRE_REGION,
                                "-o", f"{d}/wire_nominal.h5", "--json"], tmp)
    out["qa_nominal"] = _run(["qa", f"{d}/wire_nominal.h5", "--json"], tmp)
    out["qa"] = _run(["qa", f"{d}/volume.h5", f"{d}/wire.h5", "--fwhm-max", "1.0", "--bb-error-max", "0.5",
                      "-o", f"{d}/qa.json", "--json"], tmp)
    out["qa_file"] = _normalise(json.loads((d / "qa.json").read_text()), tmp)
    files = {n: _h5_fingerprint(d / f"{n}.h5", tmp) for n in ("bbs", "flexmap", "volume", "wire", "wire_nominal")}
    return out, files


@pytest.mark.parametrize("step", ["info", "detect", "calibrate", "reconstruct", "wire", "wire_nominal",
                                  "qa_nominal", "qa", "qa_file"])
def test_demo_json_is_pinned(demo, step):
    _check(f"demo_{step}", demo[0][step])


@pytest.mark.parametrize("name", ["bbs", "flexmap", "volume", "wire", "wire_nominal"])
def test_demo_files_are_pinned(demo, name):
    _check(f"demo_file_{name}", demo[1][name])


def test_experiment_json_is_pinned(tmp_path):
    """A small experiment (the paper's comparison on 90 views of 192^2): its JSON results are pinned."""
    tmp = str(tmp_path)
    args = ["experiment", "--views", "90", "--cols", "192", "--rows", "192", "--pitch", "2.0",
            "--workdir", tmp, "--json"]
    r = CliRunner().invoke(main, args)
    assert r.exit_code in (0, 1), f"cbctcal {' '.join(args)} -> {r.exit_code}: {r.output[-2000:]}"
    _check("experiment_small", _normalise(json.loads(r.stdout), tmp))
