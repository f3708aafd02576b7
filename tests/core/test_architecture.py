"""The package's shape, read from its source: no import circle, and a core that does not reach
into its plugin rooms.

Every ``import`` counts, those inside functions too (a lazy import that breaks a circle at import
time still ties the two modules into one), except those under ``if TYPE_CHECKING:``. A circle is a
strongly connected set of two or more modules of the import graph (Tarjan's algorithm, from
networkx, which pulls nothing else in).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
# The package and the side folders it maps (pyproject.toml's package-dir).
ROOMS = {"ctrlbox": "ctrlbox", "ctrlbox.hw": "hw", "ctrlbox.learned": "learned"}
ROOMS["ctrlbox.analysis"] = "analysis"
PLUGINS = ("ctrlbox.hw", "ctrlbox.learned", "ctrlbox.analysis")


def modules(root: Path, rooms: dict[str, str]) -> dict[str, Path]:
    """Module name -> its file, for every ``.py`` under the rooms."""
    out = {}
    for package, folder in rooms.items():
        for file in sorted((root / folder).rglob("*.py")):
            parts = list(file.relative_to(root / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            name = ".".join([package, *parts])
            if package == "ctrlbox" and any(name.startswith(p) for p in PLUGINS):
                continue  # a plugin room inside ctrlbox/ would be listed under its own package
            out[name] = file
    return out


def imports(name: str, file: Path, known: dict[str, Path]) -> set[str]:
    """The modules of ``known`` that ``name`` imports anywhere (but under TYPE_CHECKING)."""
    tree = ast.parse(file.read_text(), str(file))
    typing_only = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            typing_only.update(id(n) for n in ast.walk(node))
    package = name if file.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from . import x, from ..y import z
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            # `from pkg import name` runs pkg (its __init__) and reads the name from it: an
            # edge to the package, and to the module where the name is one.
            found.add(base)
            for alias in node.names:
                if f"{base}.{alias.name}" in known:
                    found.add(f"{base}.{alias.name}")
    return {m for m in found if m in known and m != name}


def graph(root: Path = ROOT, rooms: dict[str, str] = ROOMS) -> dict[str, set[str]]:
    known = modules(root, rooms)
    return {name: imports(name, file, known) for name, file in known.items()}


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    import networkx as nx

    g = nx.DiGraph([(a, b) for a, targets in edges.items() for b in targets])
    return sorted(sorted(c) for c in nx.strongly_connected_components(g) if len(c) > 1)


def test_the_check_finds_a_circle_through_a_lazy_import(tmp_path):
    """The check itself: a package whose modules import each other, one of them inside a function,
    is found; the same package with the lazy import under TYPE_CHECKING is not."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.b import B\n")
    (pkg / "b.py").write_text("B = 1\ndef f():\n    from pkg import a\n    return a\n")
    assert circles(graph(tmp_path, {"pkg": "pkg"})) == [["pkg.a", "pkg.b"]]
    (pkg / "b.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import pkg.a\n"
    )
    assert circles(graph(tmp_path, {"pkg": "pkg"})) == []


def test_the_check_finds_a_circle_through_a_package_that_a_module_reads_a_name_from(tmp_path):
    """`from pkg import helpers` in a module that pkg's __init__ imports runs pkg half-built:
    a circle pkg -> pkg.a -> pkg, though pkg.helpers imports nothing."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from pkg.a import A\n")
    (pkg / "helpers.py").write_text("H = 1\n")
    (pkg / "a.py").write_text("from pkg import helpers\nA = helpers.H\n")
    assert circles(graph(tmp_path, {"pkg": "pkg"})) == [["pkg", "pkg.a"]]
    (pkg / "a.py").write_text("import pkg.helpers as helpers\nA = helpers.H\n")
    assert circles(graph(tmp_path, {"pkg": "pkg"})) == []


def test_no_import_circle():
    found = circles(graph())
    assert not found, "modules that import each other (in a circle): " + "; ".join(
        " <-> ".join(c) for c in found
    )


@pytest.mark.parametrize("plugin", PLUGINS)
def test_the_core_never_imports_a_plugin_room(plugin):
    """The core (ctrlbox/) reaches hw, learned and analysis only through entry points."""
    edges = graph()
    core = [m for m in edges if not m.startswith(PLUGINS)]
    offenders = sorted(f"{m} -> {t}" for m in core for t in edges[m] if t.startswith(plugin))
    assert not offenders, offenders


def private_imports(root: Path = ROOT, rooms: dict[str, str] = ROOMS) -> list[str]:
    """``from ctrlbox.x import _name``: a module reaching into another's private names."""
    found = []
    for name, file in modules(root, rooms).items():
        for node in ast.walk(ast.parse(file.read_text(), str(file))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith(tuple(rooms)):
                found += [
                    f"{name}: from {node.module} import {a.name}"
                    for a in node.names
                    if a.name.startswith("_") and not a.name.startswith("__")
                ]
    return sorted(found)


def test_the_private_name_check_finds_one(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def _helper():\n    return 1\n")
    (pkg / "b.py").write_text("from pkg.a import _helper\n")
    assert private_imports(tmp_path, {"pkg": "pkg"}) == ["pkg.b: from pkg.a import _helper"]


def test_no_module_imports_a_private_name_from_another():
    """A name one module shares with another is public (no leading underscore): what a room
    offers its neighbours is visible in its names."""
    assert private_imports() == []


def test_the_grid_and_the_report_do_not_import_each_other():
    """analysis/grid makes the result files and analysis/report reads them; what both need (the
    experiment file, the files' formats, paths and readers) lives in analysis/ itself, so the
    report can be read, or rebuilt, without the machinery that trains cells."""
    edges = graph()
    sides = ("ctrlbox.analysis.grid", "ctrlbox.analysis.report")
    crossing = sorted(
        f"{m} -> {t}"
        for m, targets in edges.items()
        for t in targets
        for side, other in (sides, sides[::-1])
        if m.startswith(side) and t.startswith(other)
    )
    assert not crossing, crossing
    shared = [m for m in edges if m.startswith("ctrlbox.analysis.") and not m.startswith(sides)]
    upward = sorted(f"{m} -> {t}" for m in shared for t in edges[m] if t.startswith(sides))
    assert not upward, upward
