"""Issue 13 item 6: public functions have numpydoc Parameters/Returns.

Walks the listed modules' source with :mod:`ast` (nothing is imported): every module-level function
and every public method of a public class whose name does not start with ``_`` and that takes
parameters (other than self/cls) has a ``Parameters`` section naming each parameter, and, when it
returns a value, a ``Returns`` (or ``Yields``) section. Properties and click commands are out of
scope. A module is added to ``MODULES`` once its docstrings are done, so the test enforces what is
done.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent / "cbctcal"

MODULES = [
    "errors.py",
    "grid.py",
    "projections.py",
    "qa/__init__.py",
    "qa/bbs.py",
    "qa/gauss.py",
    "qa/predict.py",
    "qa/settings.py",
    "qa/verdicts.py",
    "qa/volume.py",
    "qa/wire.py",
    "calibrate.py",
    "compare.py",
    "checks.py",
    "phantom.py",
    "phantom_measure.py",
    "measured.py",
    "report.py",
    "figures.py",
    "threads.py",
    "summary.py",
    "tolerances.py",
    "calib/__init__.py",
    "calib/common.py",
    "calib/smooth.py",
    "calib/refine.py",
    "calib/phase.py",
    "calib/singlebb.py",
    "calib/methods.py",
    "calib/refinement.py",
    "camera/fastproj.py",
    "camera/__init__.py",
    "camera/dlt.py",
    "camera/decompose.py",
    "camera/jacobian.py",
    "camera/refine.py",
    "camera/rings.py",
    "camera/rule.py",
    "flex.py",
    "rotations.py",
    "views.py",
    "calibrate_checks.py",
    "export.py",
    "validate.py",
    "io/__init__.py",
    "io/bbs.py",
    "io/common.py",
    "io/datasets.py",
    "io/flexmap.py",
    "io/groups.py",
    "io/outputs.py",
    "io/scan.py",
    "io/scratch.py",
    "io/sink.py",
    "io/volume.py",
    "importers/__init__.py",
    "importers/common.py",
    "importers/corrections.py",
    "importers/dicom.py",
    "importers/frames.py",
    "importers/nominal.py",
    "importers/options.py",
    "importers/pipeline.py",
    "importers/rtk.py",
    "importers/varian.py",
    "importers/vendor_geometry.py",
    "compare_vendor.py",
    "calib/dlt.py",
    "calib/orbit.py",
    "calib/cho.py",
    "calib/bundle.py",
    "geometry.py",
    "simulate.py",
    "detect/__init__.py",
    "detect/align.py",
    "detect/axis.py",
    "detect/candidates.py",
    "detect/centres.py",
    "detect/consistency.py",
    "detect/files.py",
    "detect/lag.py",
    "detect/remeasure.py",
    "detect/scatter.py",
    "detect/matrices.py",
    "detect/model.py",
    "detect/neighbours.py",
    "detect/scan.py",
    "detect/settings.py",
    "detect/start.py",
    "detect/view.py",
    "experiment.py",
    "distributed.py",
    "reconstruct.py",
    "history/__init__.py",
    "history/db.py",
    "history/records.py",
    "history/store.py",
    "history/control.py",
    "cli/__init__.py",
    "cli/common.py",
    "cli/types.py",
    "cli/history.py",
]


def _returns_value(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    """Whether ``fn`` itself (not a nested function or class) returns or yields a value."""
    stack = list(fn.body)
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Lambda)):
            continue
        if isinstance(node, ast.Return) and node.value is not None:
            if not (isinstance(node.value, ast.Constant) and node.value.value is None):
                return True
        if isinstance(node, ast.YieldFrom) or (isinstance(node, ast.Yield) and node.value is not None):
            return True  # a bare ``yield`` (a context manager's) gives nothing
        stack.extend(ast.iter_child_nodes(node))
    return False


def _is_click_command(fn) -> bool:
    for d in fn.decorator_list:
        src = ast.unparse(d)
        if re.search(r"\b(command|group|click)\b", src):
            return True
    return False


def _is_property(fn) -> bool:
    return any(ast.unparse(d).split(".")[-1] in ("property", "setter", "cached_property", "deleter")
               or ast.unparse(d).endswith((".setter", ".deleter")) for d in fn.decorator_list)


def _params(fn) -> list[str]:
    a = fn.args
    names = [x.arg for x in a.posonlyargs + a.args + a.kwonlyargs]
    if a.vararg:
        names.append(a.vararg.arg)
    if a.kwarg:
        names.append(a.kwarg.arg)
    return [n for n in names if n not in ("self", "cls")]


def _section(doc: str, title: str) -> str | None:
    """The text of numpydoc section ``title`` (up to the next section), or None."""
    m = re.search(rf"^[ \t]*{title}\n[ \t]*-{{3,}}\n(.*?)(?=^[ \t]*\w[\w ]*\n[ \t]*-{{3,}}\n|\Z)", doc,
                  re.M | re.S)
    return m.group(1) if m else None


def _problems(fn, where: str, inherited: str | None = None) -> list[str]:
    """What ``fn``'s docstring lacks; ``inherited``: the Parameters section of the base-class method it
    overrides with the same parameters (documented once, as ``inspect.getdoc`` and Sphinx inherit it)."""
    out = []
    doc = ast.get_docstring(fn) or ""
    names = _params(fn)
    if names:
        sec = _section(doc, "Parameters")
        sec = inherited if sec is None else sec
        if sec is None:
            out.append(f"{where}: no Parameters section")
        else:
            for n in names:
                # "name : type", "*args", "a, b : type"
                if not re.search(rf"^[ \t]*(\*{{0,2}}\w+\s*,\s*)*\*{{0,2}}{n}\b", sec, re.M):
                    out.append(f"{where}: parameter {n!r} not in Parameters")
    if _returns_value(fn) and _section(doc, "Returns") is None and _section(doc, "Yields") is None:
        out.append(f"{where}: returns a value but has no Returns section")
    return out


def _inherited_parameters(classes: dict, cls: ast.ClassDef, fn) -> str | None:
    """The Parameters section of the method ``fn`` overrides in a base class of the same module
    (same parameter names), if that one has it."""
    for base in cls.bases:
        b = classes.get(ast.unparse(base))
        if b is None:
            continue
        for sub in b.body:
            if isinstance(sub, (ast.FunctionDef, ast.AsyncFunctionDef)) and sub.name == fn.name:
                if _params(sub) == _params(fn):
                    return _section(ast.get_docstring(sub) or "", "Parameters")
        found = _inherited_parameters(classes, b, fn)
        if found is not None:
            return found
    return None


def _public_functions(tree: ast.Module):
    """(name, function, inherited Parameters section or None) of the module's public API."""
    classes = {n.name: n for n in tree.body if isinstance(n, ast.ClassDef)}
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            if not node.name.startswith("_") and not _is_click_command(node):
                yield node.name, node, None
        elif isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
            for sub in node.body:
                if (isinstance(sub, (ast.FunctionDef, ast.AsyncFunctionDef)) and not sub.name.startswith("_")
                        and not _is_property(sub)):
                    yield f"{node.name}.{sub.name}", sub, _inherited_parameters(classes, node, sub)


def problems(relpath: str) -> list[str]:
    tree = ast.parse((ROOT / relpath).read_text(encoding="utf-8"))
    out = []
    for name, fn, inherited in _public_functions(tree):
        out += _problems(fn, f"cbctcal/{relpath}:{fn.lineno} {name}", inherited)
    return out


@pytest.mark.parametrize("relpath", MODULES)
def test_public_functions_have_numpydoc_sections(relpath):
    assert (ROOT / relpath).is_file(), relpath
    found = problems(relpath)
    assert not found, "\n".join(found)


def test_the_checker_can_fail():
    bad = ast.parse(
        "def f(a, b):\n"
        "    '''Summary.\n\n    Parameters\n    ----------\n    a : int\n        A.\n    '''\n"
        "    return a\n"
        "class C:\n"
        "    def m(self, x):\n        '''No sections.'''\n"
        "    @property\n    def p(self):\n        return 1\n"
        "    def _private(self, y):\n        return y\n")
    found = []
    for name, fn, inherited in _public_functions(bad):
        found += _problems(fn, name, inherited)
    assert found == ["f: parameter 'b' not in Parameters", "f: returns a value but has no Returns section",
                     "C.m: no Parameters section"]
    good = ast.parse(
        "def g(a, *rest):\n"
        "    '''Summary.\n\n    Parameters\n    ----------\n    a : int\n        A.\n    *rest : str\n        More.\n\n"
        "    Returns\n    -------\n    int\n        ``a``.\n    '''\n"
        "    return a\n")
    assert [p for name, fn, inh in _public_functions(good) for p in _problems(fn, name, inh)] == []


def test_an_override_is_documented_by_its_base():
    """A method overriding a base-class method of the module with the same parameters takes the base's
    Parameters section (as ``inspect.getdoc`` does); with other parameters it needs its own."""
    base_doc = '"""B.\n\n        Parameters\n        ----------\n        x : int\n            X.\n        """'
    tree = ast.parse(
        "class B:\n"
        f"    def m(self, x):\n        {base_doc}\n"
        "class C(B):\n    def m(self, x):\n        '''C.'''\n"
        "class D(B):\n    def m(self, y):\n        '''D.'''\n")
    found = [p for name, fn, inh in _public_functions(tree) for p in _problems(fn, name, inh)]
    assert found == ["D.m: no Parameters section"]
