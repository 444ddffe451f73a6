"""The package's layering, enforced: every module of ``cbctcal`` sits on a layer, imports only from its own
layer or the ones below, and no import cycle exists, lazy imports (inside functions) and ``TYPE_CHECKING``
imports included; no folder is named ``vendor/`` (tools that skip vendored code would not see it).

The imports are read with :mod:`ast` from the source, not by importing it, so a lazy import that no test
happens to run is judged too. ``docs/ARCHITECTURE.md`` describes the layers.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "cbctcal"

# Lowest first. A module belongs to the first entry whose name is it or a package above it.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("foundation", ("cbctcal", "cbctcal.errors", "cbctcal.tolerances", "cbctcal.validate", "cbctcal.views")),
    ("conventions", ("cbctcal.geometry", "cbctcal.rotations", "cbctcal.grid", "cbctcal.distributed", "cbctcal.threads")),
    ("camera and phantom", ("cbctcal.camera", "cbctcal.phantom", "cbctcal.flex")),
    ("records", ("cbctcal.measured", "cbctcal.checks", "cbctcal.results")),
    ("files", ("cbctcal.io",)),
    ("measurements", ("cbctcal.projections", "cbctcal.simulate", "cbctcal.importers", "cbctcal.detect",
                      "cbctcal.calib", "cbctcal.qa")),
    ("steps", ("cbctcal.calibrate", "cbctcal.calibrate_checks", "cbctcal.reconstruct")),
    ("judgements", ("cbctcal.compare", "cbctcal.export", "cbctcal.summary", "cbctcal.phantom_measure",
                    "cbctcal.compare_vendor")),
    ("reports and history", ("cbctcal.figures", "cbctcal.history", "cbctcal.report", "cbctcal.experiment")),
    ("command line", ("cbctcal.cli", "cbctcal.__main__")),
]


def _modules() -> dict[str, Path]:
    mods = {}
    for p in sorted(PACKAGE.rglob("*.py")):
        parts = list(p.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = p
    return mods


def _imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the package's modules it imports anywhere in its source (the nearest module for a name)."""
    def nearest(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    edges: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        base = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    up = base[: len(base) - (node.level - 1)]
                    where = ".".join(up + ([node.module] if node.module else []))
                else:
                    where = node.module or ""
                targets = [f"{where}.{a.name}" for a in node.names]
            else:
                continue
            for t in targets:
                if t == "cbctcal" or t.startswith("cbctcal."):
                    n = nearest(t)
                    if n is not None and n != mod:
                        edges[mod].add(n)
    return edges


def _layer(mod: str) -> int | None:
    best = None
    for i, (_, names) in enumerate(LAYERS):
        for n in names:
            if (mod == n or (n != "cbctcal" and mod.startswith(n + "."))) and (best is None or len(n) > best[1]):
                best = (i, len(n))
    return None if best is None else best[0]


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(edges[w]))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


MODS = _modules()
EDGES = _imports(MODS)


def test_the_walker_sees_lazy_and_relative_imports(tmp_path):
    # the walker itself: a lazy relative import inside a function and a TYPE_CHECKING import are arrows
    assert "cbctcal.io" in EDGES["cbctcal.io.bbs"] or any(t.startswith("cbctcal.io.") for t in EDGES["cbctcal.io.bbs"])
    assert EDGES["cbctcal.__main__"] == {"cbctcal.cli"}
    cyc = _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}})
    assert cyc == [["a", "b", "c"]]


def test_every_module_has_a_layer():
    missing = sorted(m for m in MODS if _layer(m) is None)
    assert not missing, f"modules on no layer (add them to LAYERS and docs/ARCHITECTURE.md): {missing}"


def test_no_import_reaches_up_a_layer():
    up = sorted(f"{m} ({LAYERS[_layer(m)][0]}) -> {t} ({LAYERS[_layer(t)][0]})"
                for m, ts in EDGES.items() for t in ts
                if _layer(m) is not None and _layer(t) is not None and _layer(t) > _layer(m))
    assert not up, "imports from a lower layer into a higher one:\n" + "\n".join(up)


def test_no_import_cycle():
    cyc = _cycles(EDGES)
    assert not cyc, "import cycles (lazy imports included):\n" + "\n".join(" <-> ".join(c) for c in cyc)


@pytest.mark.parametrize("folder", ["vendor", "vendored", "third_party", "_vendor"])
def test_no_folder_reads_as_third_party(folder):
    assert not [p for p in PACKAGE.rglob(folder) if p.is_dir()]
