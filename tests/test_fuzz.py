"""The fuzz suite of issue 17: hostile and careless input, generated around valid input.

JSON documents (phantom and flexmap files) and option values are generated with hypothesis;
small valid HDF5, TIFF, HIS and RTK XML files (made by `cbctcal simulate`/`detect`/`calibrate`/
`reconstruct`/`export` on a tiny scan) are mutated byte by byte and, for HDF5, object by object.
Each case runs the CLI in-process and must end in success, or in exit 1/2 with exactly one
``cbctcal: error:`` line for exit 2 (any other stderr line a ``cbctcal: warning:`` or click's
usage hint); never a traceback or a signal, never a modified input, never a stray temporary file;
a refused case (exit 2) writes nothing and leaves an earlier output intact, a failed check (exit 1)
writes its output whole or not at all. Fixed seed (``derandomize``); ``CBCTCAL_FUZZ_SCALE`` multiplies the number of
cases (``make fuzz``), and the counts are printed at the end of the module.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import shutil
import sys
from collections import Counter
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cbctcal.flex import FlexModel
from cbctcal.phantom import PHANTOM_DIR

from .tiny_files import make_tiny_files, run

pytestmark = pytest.mark.slow  # the fuzz suite: the CLI on many generated inputs (`make fuzz`)

SCALE = float(os.environ.get("CBCTCAL_FUZZ_SCALE", "1"))
STATS: Counter = Counter()
FAILURES: list[str] = []


def n_cases(k: int) -> int:
    return max(1, int(round(k * SCALE)))


def fuzz(k: int):
    return settings(max_examples=n_cases(k), derandomize=True, deadline=None, database=None,
                    suppress_health_check=list(HealthCheck))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    f = make_tiny_files(tmp_path_factory.mktemp("fuzz_inputs"))
    yield f
    line = (f"fuzz: {STATS['cases']} cases: {STATS['ok']} succeeded, {STATS['exit1']} exit 1, {STATS['exit2']} "
            f"refused (exit 2); tracebacks {STATS['tracebacks']}, signals {STATS['signals']}, "
            f"oracle failures {STATS['oracle']}")
    print("\n" + line, file=sys.__stdout__)
    out = os.environ.get("CBCTCAL_FUZZ_REPORT")
    if out:
        Path(out).write_text(json.dumps({**STATS, "failures": FAILURES[:50]}, indent=2) + "\n")


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz_work")


def _sha(p: Path) -> str | None:
    return hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None


def _complete(p: Path) -> bool:
    """An output that is whole: an HDF5 file with its schema attribute, or a non-empty file."""
    if p.suffix != ".h5":
        return p.stat().st_size > 0
    try:
        with h5py.File(p, "r") as f:
            return "schema" in f.attrs
    except OSError:
        return False


def check_case(args, *, inputs=(), outputs=()):
    """Run one case and apply the oracle; returns the result. An output that exists beforehand
    (overwritten with --force) must be left as it was when the case fails."""
    inputs = [Path(p) for p in inputs]
    outputs = [Path(p) for p in outputs]
    before = {p: _sha(p) for p in inputs}
    existed = {p: p.exists() for p in outputs}
    kept = {p: _sha(p) for p in outputs if p.exists()}
    r = run(*args)
    STATS["cases"] += 1
    problems = []
    exc = r.exception
    if exc is not None and not isinstance(exc, SystemExit):
        STATS["tracebacks"] += 1
        problems.append(f"traceback: {type(exc).__name__}: {exc}")
    code = r.exit_code
    if code < 0 or code > 128:
        STATS["signals"] += 1
    if code not in (0, 1, 2):
        problems.append(f"exit {code}")
    STATS[{0: "ok", 1: "exit1", 2: "exit2"}.get(code, "other")] += 1
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("cbctcal: error:")]
    stray = [ln for ln in lines if not (ln.startswith(("cbctcal: error:", "cbctcal: warning:", "Try '")))]
    if "Traceback" in r.stderr:
        problems.append("a traceback on stderr")
    if stray:
        problems.append(f"stray stderr lines: {stray[:3]}")
    if code == 2 and len(errors) != 1:
        problems.append(f"exit 2 with {len(errors)} error lines")
    if code == 0 and errors:
        problems.append(f"exit 0 with an error line: {errors[0]}")
    if code == 1 and len(errors) > 1:
        problems.append(f"exit 1 with {len(errors)} error lines")
    for p, h in before.items():
        if _sha(p) != h:
            problems.append(f"input {p.name} modified")
    for p in outputs:
        # exit 2 (refused): nothing written, an earlier output intact; exit 1 (a check failed, as
        # `calibrate`'s "calibration incomplete"): an output may be written, but whole
        if code == 2 and not existed[p] and p.exists():
            problems.append(f"refused case left an output {p.name}")
        if code == 2 and p in kept and _sha(p) != kept[p]:
            problems.append(f"refused case replaced the existing output {p.name}")
        if code == 1 and p.exists() and _sha(p) != kept.get(p) and not _complete(p):
            problems.append(f"exit 1 left a partial output {p.name}")
        tmps = [q.name for q in p.parent.glob(f".{p.name}.*")]
        if tmps:
            problems.append(f"temporary files left: {tmps}")
    if problems:
        STATS["oracle"] += 1
        msg = f"{' '.join(map(str, args))}\n  -> exit {code}; " + "; ".join(problems) + f"\n  stderr: {r.stderr[-500:]!r}"
        FAILURES.append(msg)
        raise AssertionError(msg)
    for p in outputs:
        if p.exists():
            p.unlink()
    return r


# --------------------------------------------------------------------------------------------
# JSON documents: phantom and flexmap files
# --------------------------------------------------------------------------------------------

_LEAF = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10 ** 25, 10 ** 25), st.booleans(), st.none(),
    st.text(max_size=6), st.lists(st.floats(-200, 200), max_size=4), st.just([]), st.just({}),
    st.sampled_from([0, -1, 1e308, -1e308, 1e-300, 12.7, 10 ** 7, "12", "steel", [0, 0, 0], [1, 2]]),
)


def _paths(doc, prefix=()):
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, prefix + (i,))


def _typo(k: str, i: int, how: int) -> str:
    i = i % max(len(k), 1)
    if how == 0:
        return k[:i] + k[i + 1:]          # drop a letter
    if how == 1:
        return k[:i] + k[i:i + 1] * 2 + k[i + 1:]  # double one
    if how == 2 and len(k) > 1:
        j = min(i + 1, len(k) - 1)
        return k[:i] + k[j] + k[i] + k[j + 1:]     # swap two
    return k + "s"


@st.composite
def mutated_json(draw, bases: list[dict]) -> str:
    """A valid document with one to three mutations, as JSON text (NaN/Infinity tokens allowed,
    as a careless writer emits them)."""
    doc = copy.deepcopy(draw(st.sampled_from(bases)))
    dup = None
    for _ in range(draw(st.integers(1, 3))):
        paths = list(_paths(doc))
        path = draw(st.sampled_from(paths))
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        op = draw(st.sampled_from(["replace", "replace", "delete", "typo", "unknown", "scale", "nest", "dup"]))
        if not path:
            if op == "nest":
                doc = {"x": [doc]}
            continue
        key = path[-1]
        if op == "replace":
            parent[key] = draw(_LEAF)
        elif op == "delete":
            del parent[key]
        elif op == "typo" and isinstance(key, str):
            parent[_typo(key, draw(st.integers(0, 30)), draw(st.integers(0, 3)))] = parent.pop(key)
        elif op == "unknown" and isinstance(parent, dict):
            parent[draw(st.sampled_from(["wire", "marker", "offset", "channel", "bb_materal", "foo"]))] = draw(_LEAF)
        elif op == "scale" and isinstance(parent[key], (int, float)) and not isinstance(parent[key], bool):
            parent[key] = parent[key] * draw(st.sampled_from([-1, 0, 10, 1e6, 1e300, 0.5]))
        elif op == "nest":
            parent[key] = [[[[[[parent[key]]]]]]] if draw(st.booleans()) else json.loads("[" * 40 + "1" + "]" * 40)
        elif op == "dup" and isinstance(key, str) and isinstance(parent, dict):
            dup = (key, draw(_LEAF))
    text = json.dumps(doc, allow_nan=True)
    if dup is not None and isinstance(doc, dict) and text.startswith("{") and len(text) > 2:
        text = "{" + json.dumps(dup[0]) + ": " + json.dumps(dup[1], allow_nan=True) + ", " + text[1:]
    if draw(st.integers(0, 40)) == 0:
        text = text.replace("1", "9" * 400, 1)  # a 400-digit integer
    return text


PHANTOM_BASES = [json.loads(p.read_text()) for p in sorted(PHANTOM_DIR.glob("*.json"))]
FLEX_BASES = [FlexModel.preset("linac").to_dict(), FlexModel.preset("carm").to_dict(),
              {"name": "one", "channels": {"detector_u": {"offset": 0.5, "cos": [1.0], "sin": [], "jitter": 0.0}}}]
SIM_TINY = ["simulate", "--views", "2", "--cols", "16", "--rows", "16", "--pitch", "8", "--quiet"]


@fuzz(150)
@given(text=mutated_json(PHANTOM_BASES))
def test_fuzz_phantom_json(files, work, text):
    f = work / "phantom.json"
    f.write_text(text)
    r = check_case(["phantom", "diff", f, f, "--quiet"], inputs=[f])
    if r.exit_code == 0:  # it loads: then it must simulate, or be refused in one line
        out = work / "ph_scan.h5"
        check_case([*SIM_TINY, "--phantom", f, "-o", out], inputs=[f], outputs=[out])


@fuzz(100)
@given(text=mutated_json(FLEX_BASES))
def test_fuzz_flexmap_json(files, work, text):
    f = work / "flex.json"
    f.write_text(text)
    out = work / "fx_scan.h5"
    check_case([*SIM_TINY, "--flexmap", f, "-o", out], inputs=[f], outputs=[out])


# --------------------------------------------------------------------------------------------
# Option values
# --------------------------------------------------------------------------------------------

_SPECIAL = st.sampled_from(["nan", "NaN", "inf", "-inf", "+inf", "1e400", "-1e400", "", " ", "abc", "0x10",
                            "1e20", "-1", "0", "-0", "1e-300", "4096", "10000000", "99999999999999999999999", "1,5",
                            "true", "1_000"])


def _around(base: float, integer: bool):
    if integer:
        near = st.integers(int(base) - 3, int(base) * 3 + 3).map(str)
    else:
        near = st.floats(-3.0, 3.0).map(lambda x: repr(base * x if base else x))
    return st.one_of(_SPECIAL, near, near)


#: (command builder, option, nargs, valid base value, integer?). Builders take (files, out).
def _sim(f, out):
    return [*SIM_TINY, "-o", out]


def _rec(f, out):
    return ["reconstruct", f["scan"], "--size", "8", "8", "8", "--quiet", "-o", out]


def _det(f, out):
    return ["detect", f["scan"], "--quiet", "-o", out]


def _cal(f, out):
    return ["calibrate", f["bbs"], "--method", "dlt", "--quiet", "-o", out]


def _cmp(f, out):
    return ["compare", f["flexmap"], f["flexmap"], "--quiet"]


def _pdiff(f, out):
    return ["phantom", "diff", "cho24", "cho24", "--quiet"]


def _imp(f, out):
    return ["import", f["tiff"], "--phantom", "cho24", "--pitch", "1.6", "--sid", "1000", "--sdd", "1536",
            "--i0", "6000", "--quiet", "-o", out]


def _qa(f, out):
    return ["qa", f["volume"], "--quiet"]


OPTIONS = [
    (_sim, "--views", 1, 2, True), (_sim, "--arc", 1, 360.0, False), (_sim, "--start", 1, 0.0, False),
    (_sim, "--sid", 1, 1000.0, False), (_sim, "--sdd", 1, 1536.0, False), (_sim, "--cols", 1, 16, True),
    (_sim, "--pitch", 1, 8.0, False), (_sim, "--lateral-offset", 1, 0.0, False), (_sim, "--flex-scale", 1, 1.0, False),
    (_sim, "--phantom-offset", 3, 1.0, False), (_sim, "--phantom-tilt", 3, 1.0, False), (_sim, "--i0", 1, 1e5, False),
    (_sim, "--blur", 1, 1.0, False), (_sim, "--supersample", 1, 2, True), (_sim, "--seed", 1, 3, True),
    (_rec, "--voxel", 1, 4.0, False), (_rec, "--center", 3, 1.0, False), (_rec, "--chunk", 1, 4, True),
    (_rec, "--size", 3, 8, True),
    (_det, "--max-offset", 1, 0.6, False), (_det, "--max-moved", 1, 1.0, False), (_det, "--min-found", 1, 12, True),
    (_det, "--max-tilt", 1, 18.0, False),
    (_cal, "--max-rms", 1, 1.0, False), (_cal, "--max-chi2", 1, 25.0, False),
    (_cmp, "--smooth", 1, 15.0, False), (_cmp, "--tol-mm", 1, 0.5, False), (_cmp, "--tol-deg", 1, 0.1, False),
    (_pdiff, "--tol", 1, 0.05, False),
    (_imp, "--i0", 1, 6000.0, False), (_imp, "--pitch", 1, 1.6, False), (_imp, "--origin", 2, 1.0, False),
    (_imp, "--start", 1, 0.0, False), (_imp, "--step", 1, 30.0, False), (_imp, "--detector-offset", 2, 1.0, False),
    (_qa, "--fwhm-max", 1, 1.0, False), (_qa, "--patch-radius", 1, 4.0, False),
    (_qa, "--contrast-reference", 1, 0.02, False),
]


@st.composite
def option_case(draw):
    build, opt, nargs, base, integer = draw(st.sampled_from(OPTIONS))
    # detect takes ~1 s on the tiny scan: special values only (most are refused before it runs)
    vals = [draw(_SPECIAL if build is _det else _around(base, integer)) for _ in range(nargs)]
    return build, opt, vals, draw(st.booleans())


@fuzz(200)
@given(case=option_case())
def test_fuzz_option_values(files, work, case):
    build, opt, vals, existing = case
    out = work / "opt_out.h5"
    args = build(files, out)
    if existing and "-o" in args:  # an earlier result, overwritten with --force: kept if the case fails
        out.write_bytes(b"an earlier output\n")
        args.append("--force")
    if opt == "--i0" and "--i0" in args:
        k = args.index("--i0")
        del args[k:k + 2]
    if opt in ("--sid", "--sdd") and build is _imp:
        k = args.index(opt)
        del args[k:k + 2]
    check_case([*args, opt, *vals], inputs=[files[k] for k in ("scan", "bbs", "flexmap", "volume", "tiff")],
               outputs=[out] if "-o" in args else [])


# --------------------------------------------------------------------------------------------
# Byte-level (and object-level) mutations of small valid files
# --------------------------------------------------------------------------------------------

def _consumer(kind: str, f, path: Path, out: Path) -> list:
    if kind == "scan":
        return ["info", path, "--quiet"]
    if kind == "bbs":
        return ["calibrate", path, "--method", "dlt", "--quiet", "-o", out]
    if kind == "flexmap":
        return ["export", path, "--format", "csv", "--quiet", "-o", out]
    if kind == "volume":
        return ["qa", path, "--quiet"]
    if kind in ("tiff", "his"):
        return ["import", path, "--phantom", "cho24", "--pitch", "1.6", "--sid", "1000", "--sdd", "1536",
                "--i0", "6000", "--quiet", "-o", out]
    if kind == "rtk":
        return ["import", f["tiff"], "--phantom", "cho24", "--pitch", "1.6", "--rtk-geometry", path, "--i0", "6000",
                "--quiet", "-o", out]
    raise KeyError(kind)


_SUFFIX = {"scan": ".h5", "bbs": ".h5", "flexmap": ".h5", "volume": ".h5", "tiff": ".tif", "his": ".his", "rtk": ".xml"}


@st.composite
def byte_mutation(draw):
    kind = draw(st.sampled_from(sorted(_SUFFIX)))
    ops = draw(st.lists(st.tuples(st.sampled_from(["flip", "flip", "set", "truncate", "insert", "delete"]),
                                  st.floats(0, 1), st.floats(0, 1), st.integers(0, 255)), min_size=1, max_size=6))
    head = draw(st.booleans())  # aim at the first 4 KB (headers, superblock, tags) half the time
    return kind, ops, head


def _mutate(data: bytes, ops, head: bool) -> bytes:
    b = bytearray(data)
    for op, x, y, v in ops:
        if not b:
            break
        span = min(len(b), 4096) if head else len(b)
        i = min(int(x * span), len(b) - 1)
        if op == "flip":
            b[i] ^= 1 << (v % 8)
        elif op == "set":
            b[i] = v
        elif op == "truncate":
            del b[max(i, 1) if not head else max(int(y * len(b)), 1):]
        elif op == "insert":
            b[i:i] = bytes([v]) * (1 + int(y * 64))
        elif op == "delete":
            del b[i:i + 1 + int(y * 64)]
    return bytes(b)


@fuzz(100)
@given(case=byte_mutation())
def test_fuzz_file_bytes(files, work, case):
    kind, ops, head = case
    src = files[kind]
    bad = work / f"bad{_SUFFIX[kind]}"
    bad.write_bytes(_mutate(src.read_bytes(), ops, head))
    out = work / ("bytes_out.csv" if kind == "flexmap" else "bytes_out.h5")
    check_case(_consumer(kind, files, bad, out), inputs=[bad, src], outputs=[out])


@st.composite
def h5_mutation(draw):
    kind = draw(st.sampled_from(["scan", "bbs", "flexmap", "volume"]))
    op = draw(st.sampled_from(["delete", "string", "reshape", "nan", "dtype", "attr", "version", "empty"]))
    return kind, op, draw(st.integers(0, 10 ** 6)), draw(st.sampled_from(["1", "abc", "-1", "99", "{", "[]", "NaN"]))


def _objects(f: h5py.File) -> list[str]:
    names = []
    f.visit(names.append)
    return sorted(names)


def _h5_mutate(path: Path, op: str, pick: int, text: str) -> None:
    with h5py.File(path, "r+") as f:
        names = _objects(f)
        name = names[pick % len(names)]
        obj = f[name]
        if op == "version":
            f.attrs["schema_version"] = text
            return
        if op == "attr":
            attrs = [(n, k) for n in ["/", *names] for k in f[n].attrs]
            n, k = attrs[pick % len(attrs)]
            f[n].attrs[k] = text
            return
        if op == "delete":
            del f[name]
            return
        if not isinstance(obj, h5py.Dataset):
            del f[name]
            f.create_dataset(name, data=np.zeros(3))
            return
        data = obj[()]
        del f[name]
        if op == "string":
            f.create_dataset(name, data=np.array([text] * max(1, int(np.size(data))), dtype=h5py.string_dtype()))
        elif op == "reshape":
            a = np.atleast_1d(np.asarray(data, float)).ravel()
            f.create_dataset(name, data=np.resize(a, (max(1, a.size // 2 + 1), 3)))
        elif op == "nan":
            a = np.array(data, float, copy=True)
            if a.size:
                a.flat[pick % a.size] = np.nan
            f.create_dataset(name, data=a)
        elif op == "dtype":
            f.create_dataset(name, data=np.asarray(data, float).astype(np.complex64) if np.size(data) else np.zeros(1))
        elif op == "empty":
            f.create_dataset(name, data=np.zeros((0,)))


@fuzz(100)
@given(case=h5_mutation())
def test_fuzz_h5_objects(files, work, case):
    kind, op, pick, text = case
    src = files[kind]
    bad = work / "obj.h5"
    shutil.copyfile(src, bad)
    _h5_mutate(bad, op, pick, text)
    out = work / ("obj_out.csv" if kind == "flexmap" else "obj_out.h5")
    consumers = [_consumer(kind, files, bad, out)]
    if kind == "scan":
        consumers.append(["reconstruct", bad, "--size", "8", "8", "8", "--quiet", "-o", out])
    for c in consumers:
        check_case(c, inputs=[bad, src], outputs=[out])


# ============================================================================================
# Issue 24: vendor folders (several formats, renamed, damaged, empty frames, trailing bytes) and
# the machines' XML files (nested to any depth, entities, misspelt or doubled elements)
# ============================================================================================

#: Python warnings a user sees on stderr (the default filters hide the deprecation kinds).
_HIDDEN_WARNINGS = (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning)


def check_quiet(args, **kw):
    """:func:`check_case`, and no Python warning on the way (under pytest they never reach stderr,
    so the oracle records them: a user would see each as a stray stderr line)."""
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = check_case(args, **kw)
    stray = [f"{w.category.__name__}: {w.message}" for w in caught if not issubclass(w.category, _HIDDEN_WARNINGS)]
    if stray:
        STATS["oracle"] += 1
        msg = f"{' '.join(map(str, args))}\n  -> Python warnings: {stray[:3]}"
        FAILURES.append(msg)
        raise AssertionError(msg)
    return r


_VENDOR_KINDS = ["hnd", "hnd", "hnc", "xim", "xim", "xim-empty", "his", "his", "his-trailing", "tif", "dcm",
                 "hnd-named-hnc", "hnc-named-hnd", "hnd-odd", "damaged-hnd", "damaged-xim", "damaged-his", "junk"]


def _vendor_file(d: Path, k: int, kind: str, damage) -> Path:
    """One small file of ``kind`` (12 x 16 frames, angle 10 k deg) in ``d``."""
    from .imager_files import sample_counts, write_dicom, write_his, write_hnc, write_hnd, write_xim

    img = sample_counts(12, 16, seed=k, hi=60000) % (1 << 20)
    name = d / f"Proj_{k:05d}"
    if kind in ("hnd", "damaged-hnd"):
        p = write_hnd(name.with_suffix(".hnd"), img, angle=10.0 * k)
    elif kind == "hnd-odd":  # (rows - 1) x cols 1 more than a multiple of 4: read; 2 or 3: refused
        p = write_hnd(name.with_suffix(".hnd"), img[:3 + k % 3, :5], angle=10.0 * k)
    elif kind == "hnc":
        p = write_hnc(name.with_suffix(".hnc"), img & 0xFFFF, angle=10.0 * k)
    elif kind == "hnd-named-hnc":
        p = name.with_suffix(".hnc")
        p.write_bytes(write_hnd(d / f".tmp{k}.hnd", np.random.default_rng(k).integers(0, 1 << 30, (12, 16))).read_bytes())
        (d / f".tmp{k}.hnd").unlink()
    elif kind == "hnc-named-hnd":
        p = name.with_suffix(".hnd")
        p.write_bytes(write_hnc(d / f".tmp{k}.hnc", img & 0xFFFF).read_bytes())
        (d / f".tmp{k}.hnc").unlink()
    elif kind in ("xim", "damaged-xim"):
        p = write_xim(name.with_suffix(".xim"), img, properties={"KVSourceRtn": 30.0 - 10.0 * k, "KVDetectorLat": -16.0,
                                                                 "KVDetectorLng": 0.0})
    elif kind == "xim-empty":
        p = write_xim(name.with_suffix(".xim"), None)
    elif kind in ("his", "damaged-his", "his-trailing"):
        p = write_his(name.with_suffix(".his"), img & 0xFFFF, extra=b"\0" * (7 + 384 * (k % 2)) if kind == "his-trailing"
                      else b"")
    elif kind == "tif":
        p = name.with_suffix(".tif")
        _write_tiff(p, (img & 0xFFFF).astype(np.uint16))
    elif kind == "dcm":
        p = write_dicom(name.with_suffix(".dcm"), img & 0xFFFF, **damage["dicom"])
    else:
        p = name.with_suffix(".raw")
        p.write_bytes(bytes(range(256)) * 3)
    if kind.startswith("damaged"):
        p.write_bytes(_mutate(p.read_bytes(), damage["ops"], True))
    return p


def _write_tiff(path, a):
    import tifffile

    tifffile.imwrite(path, a, photometric="minisblack")  # (a stack of 3 or 4: pages, not colour planes)


_OBI_FUZZ = ('<?xml version="1.0"?><Acquisition><CalibratedSAD>{sad}</CalibratedSAD><CalibratedSID>1500</CalibratedSID>'
             '<CalibratedDetectorOffsetX>{off}</CalibratedDetectorOffsetX><CalibratedDetectorOffsetY>0</CalibratedDetectorOffsetY>'
             '<DetectorPosLat>148</DetectorPosLat><FanType>{fan}</FanType></Acquisition>')
_SCAN_FUZZ = '<?xml version="1.0"?><Scan><Acquisitions><SAD>{sad}</SAD><SID>1540</SID><Fan>{fan}</Fan></Acquisitions></Scan>'


@st.composite
def vendor_folder(draw):
    kinds = draw(st.lists(st.sampled_from(_VENDOR_KINDS), min_size=1, max_size=6))
    geometry = draw(st.sampled_from(["flags", "obi", "scan", "elekta", "flags"]))
    fmt = draw(st.sampled_from([None, None, None, "hnd", "hnc", "xim", "his", "tiff", "dicom", "raw"]))
    damage = {"ops": draw(st.lists(st.tuples(st.sampled_from(["flip", "set", "truncate", "insert", "delete"]),
                                             st.floats(0, 1), st.floats(0, 1), st.integers(0, 255)), min_size=1,
                                   max_size=3)),
              "dicom": draw(st.sampled_from([{}, {}, {"NumberOfFrames": 0}, {"RescaleSlope": 1e300},
                                             {"RescaleSlope": 0.0}, {"RescaleSlope": 2.0, "RescaleIntercept": -5.0}]))}
    values = {"fan": draw(st.sampled_from(["FullFan", "HalfFan", " HalfFan\n", "QuarterFan", "Wide", ""])),
              "sad": draw(st.sampled_from(["1000", "1e300", "-5", "nan", "abc"])),
              "off": draw(st.sampled_from(["0", "-2.5", "1e9", "inf"])),
              "angle_tag": draw(st.sampled_from(["GantryAngle", "GantryAngle", "GantryAngel", "Angle", "antryAngle"])),
              "u": draw(st.sampled_from(["1.5", "1e9", "", "x"]))}
    return kinds, geometry, fmt, damage, values


@fuzz(80)
@given(case=vendor_folder())
def test_fuzz_vendor_folders(files, work, case):
    """A folder of vendor files (formats mixed or not, renamed, damaged, empty XIM frames, HIS with
    trailing bytes, DICOM with odd headers) with a vendor geometry file or flags: import succeeds
    or refuses in one line, no traceback, no Python warning."""
    kinds, geometry, fmt, damage, values = case
    if "dcm" in kinds:
        pytest.importorskip("pydicom")
    d = work / "vendor_folder"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir()
    made = [_vendor_file(d, k, kind, damage) for k, kind in enumerate(kinds)]
    out = work / "vendor_out.h5"
    args = ["import", d, "--phantom", "cho24", "--i0", "1e5", "--quiet", "-o", out]
    if fmt:
        args += ["--format", fmt] + (["--raw-shape", "12", "16"] if fmt == "raw" else [])
    x = work / "vendor_geometry.xml"
    if geometry == "flags":
        args += ["--pitch", "0.4", "--sid", "1000", "--sdd", "1500"]
    elif geometry == "obi":
        x.write_text(_OBI_FUZZ.format(**values))
        args += ["--varian-xml", x]
    elif geometry == "scan":
        x.write_text(_SCAN_FUZZ.format(**values))
        args += ["--scan-xml", x]
    else:
        tag = values["angle_tag"]
        x.write_text('<?xml version="1.0"?><ProjectionImages><Frames>' + "".join(
            f"<Frame><Seq>{k + 1}</Seq><{tag}>{-170 + 10 * k}</{tag}><UCentre>{values['u']}</UCentre>"
            f"<VCentre>0.5</VCentre></Frame>" for k in range(len(kinds))) + "</Frames></ProjectionImages>")
        args += ["--elekta-frames", x]
    r = check_quiet(args, inputs=[*made, *([x] if geometry != "flags" else [])], outputs=[out])
    formats = {_SUFFIX_FORMAT.get(p.suffix) for p in made} - {None}
    if fmt is None and len(formats) > 1 and not (r.exit_code == 2 and "formats (" in r.stderr):  # a silent subset
        STATS["oracle"] += 1
        msg = f"{' '.join(map(str, args))}\n  -> a folder of {sorted(formats)} not refused: exit {r.exit_code}"
        FAILURES.append(msg)
        raise AssertionError(msg)


#: The format ``--format auto`` takes a folder's file of a suffix for (``.raw``: none, not picked).
_SUFFIX_FORMAT = {".hnd": "hnd", ".hnc": "hnc", ".xim": "xim", ".his": "his", ".tif": "tiff", ".dcm": "dicom"}


@st.composite
def xml_case(draw):
    kind = draw(st.sampled_from(["elekta", "obi", "scan", "rtk"]))
    depth = draw(st.sampled_from([0, 1, 8, 63, 64, 65, 300, 5000, 40000]))
    where = draw(st.sampled_from(["outside", "inside", "text"]))
    extra = draw(st.sampled_from(["none", "none", "entity", "doctype", "misspell", "double", "bom", "truncate",
                                  "comment", "cdata"]))
    return kind, depth, where, extra


def _xml_inputs(work: Path) -> dict:
    """The frames the XML cases describe (made once): 4 HIS, 4 HND, 4 XIM files, a 4-page TIFF."""
    from .imager_files import sample_counts, write_his, write_hnd, write_xim

    d = work / "xml_inputs"
    if d.is_dir():
        return {k: d / k for k in ("his", "hnd", "xim")} | {"tif": d / "p.tif"}
    for k in ("his", "hnd", "xim"):
        (d / k).mkdir(parents=True)
    for k in range(4):
        img = sample_counts(12, 16, seed=k) % (1 << 16)
        write_his(d / "his" / f"{k + 1:05d}.his", img)
        write_hnd(d / "hnd" / f"Proj_{k:05d}.hnd", img, angle=10.0 * k)
        write_xim(d / "xim" / f"Proj_{k:05d}.xim", img, properties={"KVSourceRtn": 30.0 - 10 * k, "KVDetectorLat": 0.0,
                                                                    "KVDetectorLng": 0.0})
    _write_tiff(d / "p.tif", np.stack([sample_counts(12, 16, seed=k) & 0xFFFF for k in range(4)]).astype(np.uint16))
    return _xml_inputs(work)


@fuzz(60)
@given(case=xml_case())
def test_fuzz_xml_depth(files, work, case):
    """The four XML files the import reads (_Frames.xml, OBI XML, Scan.xml, RTK geometry), nested
    to any depth outside or inside their elements, with entities, a DOCTYPE, misspelt or doubled
    elements, a BOM, truncation: one line or a right answer, never a RecursionError."""
    kind, depth, where, extra = case
    inp = _xml_inputs(work)
    deep = "<a>" * depth + ("x" if where == "text" else "") + "</a>" * depth
    if kind == "elekta":
        body = "".join(f"<Frame><Seq>{k + 1}</Seq><GantryAngle>{-170 + 10 * k}</GantryAngle><UCentre>1</UCentre>"
                       f"<VCentre>0</VCentre>{deep if where == 'inside' and k == 1 else ''}</Frame>" for k in range(4))
        root, frames_arg = f"<ProjectionImages><Frames>{body}</Frames></ProjectionImages>", ["--elekta-frames"]
        src, tag = inp["his"], "GantryAngle"
    elif kind == "obi":
        root = _OBI_FUZZ.format(sad=1000, off=0, fan="FullFan").split("?>", 1)[1]
        root = root.replace("</Acquisition>", (deep if where != "outside" else "") + "</Acquisition>")
        frames_arg, src, tag = ["--varian-xml"], inp["hnd"], "CalibratedSAD"
    elif kind == "scan":
        root = _SCAN_FUZZ.format(sad=1000, fan="HalfFan").split("?>", 1)[1]
        root = root.replace("</Acquisitions>", (deep if where != "outside" else "") + "</Acquisitions>")
        frames_arg, src, tag = ["--scan-xml"], inp["xim"], "SAD"
    else:
        proj = "".join(f"<Projection><GantryAngle>{10 * k}</GantryAngle>{deep if where == 'inside' and k == 2 else ''}"
                       "</Projection>" for k in range(4))
        root = ('<RTKThreeDCircularGeometry version="3"><SourceToIsocenterDistance>1000</SourceToIsocenterDistance>'
                f"<SourceToDetectorDistance>1500</SourceToDetectorDistance>{proj}</RTKThreeDCircularGeometry>")
        frames_arg, src, tag = ["--rtk-geometry"], inp["tif"], "GantryAngle"
    if where == "outside":
        root = "<a>" * depth + root + "</a>" * depth
    head = '<?xml version="1.0"?>'
    if extra == "entity":
        head += '<!DOCTYPE r [<!ENTITY e "1">' + "".join(f'<!ENTITY e{k} "&e;&e;&e;&e;&e;&e;&e;&e;">' for k in range(3)) + "]>"
    elif extra == "doctype":
        head += "<!DOCTYPE RTKGEOMETRY>"
    elif extra == "misspell":
        root = root.replace(f"<{tag}>", f"<{tag[:-2]}{tag[-1]}{tag[-2]}>", 1).replace(f"</{tag}>", f"</{tag[:-2]}{tag[-1]}{tag[-2]}>", 1)
    elif extra == "double":
        root = root.replace(f"</{tag}>", f"</{tag}><{tag}>7</{tag}>", 1)
    elif extra == "comment":
        root = root.replace(f"<{tag}>", f"<!-- {tag} --><{tag}>", 1)
    elif extra == "cdata":
        root = root.replace(f"<{tag}>", f"<{tag}><![CDATA[ ]]>", 1)
    text = head + root
    data = ("\ufeff" + text).encode() if extra == "bom" else text.encode()
    if extra == "truncate":
        data = data[: len(data) // 2]
    x = work / "depth.xml"
    x.write_bytes(data)
    out = work / "depth_out.h5"
    args = ["import", src, "--phantom", "cho24", "--i0", "1e5", "--quiet", "-o", out, *frames_arg, x]
    if kind == "rtk":
        args += ["--pitch", "0.4"]
    check_quiet(args, inputs=[x], outputs=[out])


# ============================================================================================
# Issue 24 (hardening round 2): the Dask --scheduler address forms (malformed, and loopback
# listeners that answer garbage, stay silent or hang up, started and ended by the test) and the
# inputs of `report` (a BB file or a volume the reading command refuses must never read PASS)
# ============================================================================================

_MALFORMED_SCHEDULERS = ["", " ", "local", "local:", "local:0", "local:-1", "local:1025", "local:99999", "local:abc",
                         "local:1.5", "local:\uff11", "LOCAL:1", "tcp://", "tcp://:8786", "tcp://127.0.0.1",
                         "tcp://127.0.0.1:", "tcp://127.0.0.1:99999", "tcp://127.0.0.1:0", "tcp://a b:8786",
                         "udp://127.0.0.1:8786", "tls://127.0.0.1:8786", "inproc://x", "tcp://[::1]:8786",
                         "tcp://127.0.0.1:8786/x", "tcp://nohost.invalid:8786", "TCP://127.0.0.1:1",
                         "tcp://127.0.0.1:1", "tcp://999.1.1.1:8786", "tcp://" + "a" * 300 + ":1"]
#: What a loopback listener does with each connection (:func:`tests.test_hardening_round2.listener`).
_LISTENERS = ["frames", "http", "noise", "silent", "close"]


@st.composite
def scheduler_case(draw):
    if draw(st.booleans()):
        return "listener", draw(st.sampled_from(_LISTENERS)), draw(st.booleans())
    if draw(st.integers(0, 3)) == 0:  # anything typed (never a valid local:N: that would start workers)
        text = draw(st.text(max_size=40))
        return "text", ("x" + text if text.startswith("local:") else text), draw(st.booleans())
    return "malformed", draw(st.sampled_from(_MALFORMED_SCHEDULERS)), draw(st.booleans())


@fuzz(30)
@given(case=scheduler_case())
def test_fuzz_scheduler_addresses(files, work, case):
    """No Dask scheduler is reachable: every case is refused (exit 2) in one line within the (here
    1 s) deadline, an earlier output kept; a listener is stopped at the end of its case."""
    import contextlib
    import time

    import cbctcal.distributed as cd

    from .test_hardening_round2 import listener

    kind, what, existing = case
    out = work / "sched_out.h5"
    if existing:
        out.write_bytes(b"an earlier output\n")
    with pytest.MonkeyPatch.context() as mp, contextlib.ExitStack() as stack:
        mp.setattr(cd, "CONNECT_TIMEOUT_S", 1.0)
        addr = stack.enter_context(listener(what, lifetime=30.0)) if kind == "listener" else what
        args = ["reconstruct", files["scan"], "--size", "8", "8", "8", "--quiet", "--scheduler", addr, "-o", out]
        t = time.monotonic()
        r = check_quiet([*args, *(["--force"] if existing else [])], inputs=[files["scan"]], outputs=[out])
        took = time.monotonic() - t
    if r.exit_code != 2 or took > 15:
        STATS["oracle"] += 1
        msg = f"--scheduler {addr!r} ({kind}): exit {r.exit_code} after {took:.1f} s; stderr {r.stderr[-300:]!r}"
        FAILURES.append(msg)
        raise AssertionError(msg)


@st.composite
def report_input_case(draw):
    kind = draw(st.sampled_from(["bbs", "bbs", "volume"]))
    if kind == "bbs":
        op = draw(st.sampled_from(["uv_nan", "uv_inf", "uv_huge", "sigma_neg", "sigma_zero", "sigma_nan",
                                   "view_ok_false", "status_junk", "labels_dup"]))
    else:
        op = draw(st.sampled_from(["nan", "inf", "-inf", "zeros", "huge", "negative"]))
    frac = draw(st.sampled_from([1.0, 1.0, 0.5, 0.01]))  # all of it, half, or a few values
    return kind, op, frac, draw(st.integers(0, 2 ** 31 - 1))


def _report_mutate(path: Path, kind: str, op: str, frac: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    name = {"uv": "bbs/uv", "sigma": "bbs/sigma", "view": "bbs/view_ok", "status": "bbs/status",
            "labels": "bbs/labels"}.get(op.split("_")[0], "volume")
    with h5py.File(path, "r+") as f:
        a = np.array(f[name][()])
        sel = rng.random(a.shape) < frac if frac < 1 else np.ones(a.shape, bool)
        if kind == "bbs":
            val = {"uv_nan": np.nan, "uv_inf": np.inf, "uv_huge": 1e300, "sigma_neg": -1.0, "sigma_zero": 0.0,
                   "sigma_nan": np.nan, "view_ok_false": False, "status_junk": 99, "labels_dup": 0}[op]
            a = a.astype(float) if isinstance(val, float) else a
            a[sel] = val
        else:
            a = a.astype(np.float32)
            a[sel] = {"nan": np.nan, "inf": np.inf, "-inf": -np.inf, "zeros": 0.0, "huge": 3e38,
                      "negative": -1.0}[op]
        del f[name]
        f.create_dataset(name, data=a)


@fuzz(12)
@given(case=report_input_case())
def test_fuzz_report_inputs(files, work, case):
    """A report of a damaged BB file or volume: the oracle of every case, and a failed read is a
    failed verdict: what calibrate refuses (its checks of a BB file) or qa refuses (NaN or infinity in
    a volume) never reads PASS."""
    from cbctcal.calibrate import check_detections
    from cbctcal.errors import CbctcalError
    from cbctcal.io import read_bbs, read_volume

    kind, op, frac, seed = case
    shutil.rmtree(work / "rep_out_figures", ignore_errors=True)
    bad = work / f"rep_{kind}.h5"
    shutil.copyfile(files[kind], bad)
    _report_mutate(bad, kind, op, frac, seed)
    out = work / "rep_out.html"
    if kind == "bbs":
        args = ["report", "--bbs", bad, "--scan", files["scan"], "--json", "-o", out]
    else:
        args = ["report", files["flexmap"], "--volume", bad, "--json", "-o", out]
    r = check_quiet(args, inputs=[bad, files[kind], files["scan"], files["flexmap"]], outputs=[out])
    if r.exit_code != 0:
        return
    try:
        if kind == "bbs":
            check_detections(read_bbs(bad))
        else:
            data = read_volume(bad).data
            if not np.all(np.isfinite(data)):
                raise CbctcalError("non-finite volume")
        refused = False
    except CbctcalError:
        refused = True
    passed = json.loads(r.stdout)["passed"]
    shutil.rmtree(work / "rep_out_figures", ignore_errors=True)
    if refused and passed:
        STATS["oracle"] += 1
        msg = f"report of a {kind} ({op}, {frac:g}) the reading command refuses says PASS"
        FAILURES.append(msg)
        raise AssertionError(msg)
