"""The package's Python API: ``cbctcal/__init__.py`` exports the public names, lazily."""

from __future__ import annotations

import subprocess
import sys
import types

import pytest

import cbctcal


def test_every_exported_name_resolves_and_is_documented():
    doc = cbctcal.__doc__
    for name in cbctcal.__all__:
        obj = getattr(cbctcal, name)
        if name == "__version__":
            assert isinstance(obj, str) and obj.count(".") == 2
            continue
        assert f"``{name}``" in doc or f"``cbctcal.{name}``" in doc, f"{name} is not in cbctcal's docstring"
        assert (obj.__doc__ or "").strip(), f"{name} has no docstring"
        where = obj.__name__ if isinstance(obj, types.ModuleType) else obj.__module__
        assert where.startswith("cbctcal."), (name, where)
    assert sorted(set(cbctcal.__all__)) == sorted(cbctcal.__all__)  # no name twice
    assert set(cbctcal.__all__) <= set(dir(cbctcal))
    with pytest.raises(AttributeError, match="no attribute 'nonexistent'"):
        cbctcal.nonexistent  # noqa: B018


def test_step_modules_stay_modules_and_functions_are_the_modules_own():
    # a package attribute named like a submodule becomes the submodule once that is imported:
    # calibrate, reconstruct and qa are therefore the modules, whatever was imported first
    for name in ("calibrate", "reconstruct", "qa"):
        assert getattr(cbctcal, name) is sys.modules[f"cbctcal.{name}"]
    from cbctcal.calibrate import calibrate_file
    from cbctcal.detect import detect_file
    from cbctcal.io import read_flexmap
    from cbctcal.simulate import simulate_scan

    assert cbctcal.calibrate_file is calibrate_file and cbctcal.detect_file is detect_file
    assert cbctcal.read_flexmap is read_flexmap and cbctcal.simulate_scan is simulate_scan


def test_import_cbctcal_is_cheap():
    """``import cbctcal`` loads none of the step modules nor numpy, until a name is used."""
    code = ("import sys, cbctcal; heavy = [m for m in ('numpy', 'scipy', 'h5py', 'numba', 'cbctcal.geometry') "
            "if m in sys.modules]; print(heavy); cbctcal.Orbit; print('cbctcal.geometry' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split("\n")[:2] == ["[]", "True"], r.stdout
