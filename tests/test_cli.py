"""The command line's own behaviour: its defaults are the library's, the command line reaches the
files as provenance (no state left behind), the library logic it calls (issue 13 items 2 and 4)."""

from __future__ import annotations

import inspect
import json
from pathlib import Path
from types import SimpleNamespace

import click
import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal import __version__
from cbctcal.camera.rule import CalibrationError
from cbctcal.calibrate import DEFAULT_MAX_FILLED_FRACTION, DEFAULT_MAX_GAP_DEG, phantom_refinement
from cbctcal.cli import main
from cbctcal.cli.common import LibraryDefault, library_default
from cbctcal.geometry import ANGLE_PARAMS, PARAM_NAMES
from cbctcal.io import LIBRARY_COMMAND, SCAN_SCHEMA, atomic_h5, command_line
from cbctcal.summary import calibration_ranges

REPO = Path(__file__).resolve().parents[1]
SMALL = ["--views", "6", "--cols", "96", "--rows", "80", "--pitch", "1.6"]


def _params(command: str, args: list[str]) -> dict:
    """The values a command would run with (parsed, not run)."""
    cmd = main
    for word in command.split():
        cmd = cmd.commands[word]
    with click.Context(main) as parent:
        return cmd.make_context(command, list(args), parent=parent).params


def _commands(group=main, path=""):
    for name, cmd in group.commands.items():
        if isinstance(cmd, click.Group):
            yield from _commands(cmd, f"{path}{name} ")
        else:
            yield f"{path}{name}", cmd


def test_every_library_default_resolves():
    """Each option that takes the library's default names one that exists (a renamed field fails here)."""
    n = 0
    for name, cmd in _commands():
        for p in cmd.params:
            if isinstance(p, LibraryDefault):
                library_default(p.library_default)  # raises if the name has moved
                n += 1
    assert n >= 30


def test_detect_and_qa_run_with_the_settings_defaults():
    from cbctcal.detect import DetectSettings
    from cbctcal.qa import QASettings

    got = _params("detect", ["scan.h5", "-o", "bbs.h5"])
    for f in ("min_found", "min_per_ring", "max_tilt", "max_offset", "max_moved"):
        assert got[f] == getattr(DetectSettings(), f), f
    got = _params("qa", ["vol.h5"])
    for f in ("patch_radius", "noise_inner", "search_radius", "bb_search_radius", "contrast_reference",
              "min_slice_fraction", "min_bb_fraction"):
        assert got[f] == getattr(QASettings(), f), f


def test_compare_report_and_calibrate_run_with_the_library_defaults():
    from cbctcal.compare import compare_orbits

    sig = inspect.signature(compare_orbits).parameters
    got = _params("compare", ["a.h5", "b.h5"])
    assert (got["tol_mm"], got["tol_deg"], got["smooth_deg"]) == (
        sig["tol_mm"].default, sig["tol_deg"].default, sig["smooth_deg"].default)
    assert (got["max_filled_fraction"], got["max_gap_deg"]) == (DEFAULT_MAX_FILLED_FRACTION, DEFAULT_MAX_GAP_DEG)
    got = _params("report", ["f.h5", "-o", "r.html"])
    assert (got["tol_mm"], got["tol_deg"]) == (sig["tol_mm"].default, sig["tol_deg"].default)
    got = _params("calibrate", ["bbs.h5", "-o", "f.h5"])
    assert (got["max_filled_fraction"], got["max_gap_deg"]) == (DEFAULT_MAX_FILLED_FRACTION, DEFAULT_MAX_GAP_DEG)
    from cbctcal.calibrate import calibrate, calibrate_file

    cal = inspect.signature(calibrate).parameters
    assert (got["max_rms"], got["max_chi2"]) == (cal["max_rms_px"].default, cal["max_chi2_dof"].default)
    assert got["method"] == inspect.signature(calibrate_file).parameters["method"].default == cal["method"].default


def test_the_command_line_is_provenance_not_state(tmp_path):
    """A CLI run records its own command line; a library call afterwards in the same process records
    the library's mark, not the last command line (nothing is left behind in a module)."""
    out = tmp_path / "s.h5"
    r = CliRunner().invoke(main, ["simulate", *SMALL, "--i0", "1e4", "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    with h5py.File(out) as f:
        assert f.attrs["command"] == command_line(["cbctcal", "simulate", *SMALL, "--i0", "1e4", "-o", str(out), "-q"])
    lib = tmp_path / "lib.h5"
    with atomic_h5(lib, SCAN_SCHEMA):
        pass
    with h5py.File(lib) as f:
        assert f.attrs["command"] == LIBRARY_COMMAND
    with atomic_h5(tmp_path / "named.h5", SCAN_SCHEMA, command="my script") as f:
        pass
    with h5py.File(tmp_path / "named.h5") as f:
        assert f.attrs["command"] == "my script"


def test_command_line_quotes_and_names_the_program():
    assert command_line(["/usr/bin/cbctcal", "detect", "a b.h5"]) == "cbctcal detect 'a b.h5'"
    assert command_line(["x/__main__.py", "info"]) == "cbctcal info"


def test_phantom_refinement_keywords_and_refusals():
    assert phantom_refinement(None, None, None) == {}
    assert phantom_refinement("always", (0, 18, 100.0), 0.1) == {
        "refine_phantom": True, "known_distance": (0, 18, 100.0), "fabrication_tolerance": 0.1}
    assert phantom_refinement("auto")["refine_phantom"] == "auto"
    with pytest.raises(CalibrationError, match="--known-distance sets the scale of --refine-phantom"):
        phantom_refinement(False, (0, 1, 50.0))
    with pytest.raises(CalibrationError, match="prior of --refine-phantom"):
        phantom_refinement(False, None, 0.05)


def test_known_distance_without_refinement_is_refused_before_reading(tmp_path):
    """The check comes before any work: the BB file is not even read (it does not exist)."""
    r = CliRunner().invoke(main, ["calibrate", str(tmp_path / "none.h5"), "--known-distance", "0", "1", "50",
                                  "-o", str(tmp_path / "f.h5")])
    assert r.exit_code == 2 and "--known-distance sets the scale of --refine-phantom; give both" in r.output


def test_calibration_ranges_wrap_angles():
    """An angle calibrated a hair below 2 pi from its nominal value is a small negative deviation."""
    n = 4
    nom = np.zeros((n, len(PARAM_NAMES)))
    cal = nom.copy()
    ia, il = PARAM_NAMES.index(ANGLE_PARAMS[0]), next(i for i, p in enumerate(PARAM_NAMES) if p not in ANGLE_PARAMS)
    cal[:, ia] = 2 * np.pi - np.radians([0.1, 0.2, 0.3, 0.4])
    cal[:, il] = [1.0, 2.0, 3.0, 4.0]
    std = np.full_like(nom, np.nan)
    std[:, ia] = np.radians(0.01)
    rows = {r.parameter: r for r in calibration_ranges(SimpleNamespace(params=cal), SimpleNamespace(params=nom), std)}
    a, length = rows[ANGLE_PARAMS[0]], rows[PARAM_NAMES[il]]
    assert a.units == "deg" and a.min == pytest.approx(-0.4) and a.max == pytest.approx(-0.1)
    assert a.median_std_err == pytest.approx(0.01)
    assert length.units == "mm" and (length.min, length.max) == (1.0, 4.0)
    assert np.isnan(length.median_std_err)


def test_detect_file_writes_the_bbs_with_its_provenance(tmp_path):
    from cbctcal.detect import detect_file
    from cbctcal.io import read_bbs

    out = tmp_path / "bbs.h5"
    s = detect_file(REPO / "sample_data" / "scan_small.h5", out)
    assert s.output == str(out) and s.summary.views_ok == s.summary.views > 0
    bf = read_bbs(out)
    assert bf.provenance["command"] == LIBRARY_COMMAND
    assert int(bf.detections.view_ok.sum()) == s.summary.views_ok
    d = s.to_dict()  # what --json prints: the output, then the summary's keys in place
    assert list(d)[:3] == ["output", "views", "bbs_per_view"] and d["labels"] == s.summary.labels.to_dict()


def test_phantom_diff_returns_a_typed_result_written_as_its_json():
    from cbctcal.phantom import load_phantom
    from cbctcal.phantom_measure import phantom_diff

    d = phantom_diff(load_phantom("cho24"), load_phantom("cho24"))
    assert d.moved == [] and d.alignment.reference_bbs == d.bbs[-1].bb + 1 and not d.bbs[0].moved
    j = d.to_dict()
    assert list(j) == ["a", "b", "tolerance_mm", "k_sigma", "alignment", "rms_distance_mm", "moved", "bbs"]
    assert list(j["bbs"][0]) == ["bb", "label", "displacement_mm", "distance_mm", "sigma_mm", "z", "moved"]


def test_json_output_leads_with_the_version():
    r = CliRunner().invoke(main, ["phantom", "diff", "cho24", "cho24", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert next(iter(d)) == "cbctcal_version" and d["cbctcal_version"] == __version__ and d["moved"] == []
    r = CliRunner().invoke(main, ["phantom", "diff", "cho24", "cho24", "-q"])
    assert r.exit_code == 0 and r.stdout == ""


def test_help_and_defaults_follow_the_library(monkeypatch):
    """Change a library default and the CLI's help and parsed value follow it (it is written once)."""
    import cbctcal.compare
    import cbctcal.phantom
    import cbctcal.reconstruct

    monkeypatch.setattr(cbctcal.compare, "DEFAULT_TOL_MM", 0.375)
    monkeypatch.setattr(cbctcal.phantom, "DEFAULT_FABRICATION_TOLERANCE_MM", 0.0625)
    monkeypatch.setattr(cbctcal.reconstruct, "DEFAULT_SLAB", 48)
    assert _params("compare", ["a.h5", "b.h5"])["tol_mm"] == 0.375
    r = CliRunner().invoke(main, ["compare", "--help"], terminal_width=200)
    assert "[default: 0.375]" in r.output
    r = CliRunner().invoke(main, ["calibrate", "--help"], terminal_width=200)
    assert "else 0.0625; inf: no prior" in " ".join(r.output.split())
    r = CliRunner().invoke(main, ["reconstruct", "--help"], terminal_width=200)
    assert "Slabs of 48 unless --slab" in " ".join(r.output.split())
