"""Issue 26: every word an option chooses from is a library constant, written once beside the code
that dispatches on it; the CLI reads it (``cbctcal.cli.common.LibraryChoice``), lazily, so that
``import cbctcal.cli`` (and ``cbctcal --help``) imports no library module."""

from __future__ import annotations

import importlib
import subprocess
import sys

import click

from cbctcal.cli import main

#: (command, option) -> (module, constant, dashes): the option's choices are the constant (with
#: ``dashes``, its underscores written as dashes, as the CLI spells its words).
CHOICES = {
    ("simulate", "--direction"): ("cbctcal.simulate", "DIRECTIONS", False),
    ("simulate", "--kind"): ("cbctcal.projections", "KINDS", True),
    ("calibrate", "--method"): ("cbctcal.calibrate", "METHODS", False),
    ("calibrate", "--refine-phantom"): ("cbctcal.calibrate", "PHANTOM_REFINEMENTS", False),
    ("detect", "--centres"): ("cbctcal.detect.settings", "CENTRE_MODES", False),
    ("detect", "--lag"): ("cbctcal.detect.settings", "LAG_MODES", False),
    ("detect", "--scatter"): ("cbctcal.detect.settings", "SCATTER_MODES", False),
    ("reconstruct", "--window"): ("cbctcal.reconstruct", "WINDOWS", False),
    ("import", "--format"): ("cbctcal.importers", "FORMATS", False),
    ("import", "--raw-dtype"): ("cbctcal.importers", "DTYPES", False),
    ("import", "--raw-endian"): ("cbctcal.importers", "ENDIANS", False),
    ("import", "--kind"): ("cbctcal.projections", "KINDS", True),
    ("import", "--dicom-increments"): ("cbctcal.importers.dicom", "INCREMENTS", False),
    ("import", "--direction"): ("cbctcal.importers", "DIRECTIONS", False),
    ("export", "--format"): ("cbctcal.export", "FORMATS", False),
    ("export", "--matrix-units"): ("cbctcal.export", "MATRIX_UNITS", False),
}


def _commands(group=main, path=""):
    for name, cmd in group.commands.items():
        if isinstance(cmd, click.Group):
            yield from _commands(cmd, f"{path}{name} ")
        else:
            yield f"{path}{name}", cmd


def _choice_options():
    for name, cmd in _commands():
        for p in cmd.params:
            if isinstance(p.type, click.Choice):
                yield (name, max(p.opts, key=len)), p


def _expected(module: str, constant: str, dashes: bool) -> tuple:
    words = getattr(importlib.import_module(module), constant)
    assert isinstance(words, tuple), f"{module}.{constant} is not a tuple"
    return tuple(w.replace("_", "-") for w in words) if dashes else words


def test_every_choice_is_a_library_constant():
    """Each Choice option lists exactly its constant's words, in its order; none is left unmapped."""
    seen = set()
    for key, p in _choice_options():
        assert key in CHOICES, f"cbctcal {key[0]} {key[1]}: a Choice not mapped to a library constant"
        assert tuple(p.type.choices) == _expected(*CHOICES[key]), key
        seen.add(key)
    assert seen == set(CHOICES), f"mapped but not found: {sorted(set(CHOICES) - seen)}"


def test_every_choice_default_is_a_choice():
    """A default (the CLI's or the library's) is one of the words the option accepts."""
    for key, p in _choice_options():
        with click.Context(main):
            default = p.get_default(click.get_current_context())
        if isinstance(default, str):  # None, or click's "unset" for a required option: no default
            assert default in p.type.choices, (key, default)


def test_the_choices_are_read_when_used():
    """``import cbctcal.cli`` imports no library module (the choices and defaults are read when a
    command runs or shows its help), and the library's validation needs no click."""
    code = ("import sys, cbctcal.cli; print(' '.join(sorted(m for m in sys.modules if m.startswith('cbctcal.')"
            " and not m.startswith('cbctcal.cli'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert set(out) <= {"cbctcal.errors", "cbctcal.validate", "cbctcal.tolerances"}, out
    code = "import sys, cbctcal.validate; print('click' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.strip() == "False"


def test_every_help_that_quotes_the_library_resolves():
    """An option whose help quotes a library default (``cbctcal.cli.common.LibraryHelp``) names
    values that exist, and its help shows them (no ``{name}`` left)."""
    from cbctcal.cli.common import LibraryHelp, library_default

    n = 0
    for name, cmd in _commands():
        for p in cmd.params:
            if isinstance(p, LibraryHelp):
                for spec in p.help_values.values():
                    library_default(spec)  # raises if the name has moved
                with click.Context(cmd, info_name=name) as ctx:
                    text = p.get_help_record(ctx)[1]
                assert "{" not in text, (name, p.opts, text)
                n += 1
    assert n >= 5
