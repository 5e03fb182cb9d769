"""The package's shape (docs/architecture.md): no import cycle in aci/, and no file past the line limit.

The import graph is read from the source with ``ast``, every import counted: those at the top of
a module and those inside functions (a lazy import is still an edge of the graph), relative or
absolute, ``import aci.x`` and ``from aci import x`` alike, and the registry entries that name a
module as a string, ``"aci.bases.FILE:builder"`` (imported when a config names it).
``python tests/test_architecture.py`` prints the graph.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

from conftest import ROOT

PACKAGE = ROOT / "aci"

LINE_LIMIT = 600
"""A file of aci/ above this many lines holds more than one concept: split it by concept."""

LONG_FILES: dict[str, str] = {}
"""Files allowed past :data:`LINE_LIMIT`, each with the reason it must be one file."""

REGISTERED = re.compile(r"^aci\.([\w.]+):\w+$")
"""A registry entry that names its module: ``"aci.models.van_der_pol:VanDerPol"``."""


def module_names(package: Path = PACKAGE) -> dict[str, Path]:
    """Dotted names below the package (``config``, ``solvers.rk4``) -> their files."""
    names = {}
    for path in sorted(package.rglob("*.py")):
        parts = list(path.relative_to(package).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names[".".join(parts)] = path
    return names


def _resolve(name: str, modules: dict) -> str | None:
    """The module that ``name`` (dotted, below the package; a module or a name in one) is in."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def imports_of(module: str, path: Path, modules: dict) -> set[str]:
    """The package's modules that ``module`` imports anywhere in its file."""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        targets = []
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and REGISTERED.match(node.value):
            targets = [REGISTERED.match(node.value).group(1)]
        elif isinstance(node, ast.Import):
            targets = [a.name[len("aci."):] for a in node.names if a.name.startswith("aci.")]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - (node.level - 1)] if node.level > 1 else package
                prefix = ".".join([*base, *([node.module] if node.module else [])])
            elif node.module == "aci" or (node.module or "").startswith("aci."):
                prefix = node.module[len("aci."):] if node.module != "aci" else ""
            else:
                continue
            # ``from .x import y``: y may be a submodule of the package x
            targets = [f"{prefix}.{a.name}" if prefix else a.name for a in node.names] + [prefix]
        for target in targets:
            resolved = _resolve(target, modules)
            if resolved is not None and resolved != module:
                found.add(resolved)
    # ``from .x import y`` names x itself when y is only a name in it; a bare prefix "" is the package
    return {m for m in found if m}


def import_graph(package: Path = PACKAGE) -> dict[str, list[str]]:
    modules = module_names(package)
    return {m: sorted(imports_of(m, p, modules)) for m, p in modules.items()}


def cycles(graph: dict[str, list[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), and self-loops."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, []):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1 or v in graph.get(v, []):
                found.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def format_graph(graph: dict[str, list[str]]) -> str:
    return "\n".join(f"{m or '__init__'} -> {', '.join(deps)}" for m, deps in graph.items())


def test_the_import_graph_has_no_cycle(capsys):
    graph = import_graph()
    with capsys.disabled():
        print("\naci import graph (every import, inside functions too):\n" + format_graph(graph))
    found = cycles(graph)
    assert not found, f"import cycles in aci/: {found}; move the shared piece below both modules"


def test_the_cycle_finder_finds_cycles(tmp_path):
    # the scanner itself: a two-module cycle through a function-level import, a relative import
    # of a subpackage's module, and an absolute one
    (tmp_path / "sub").mkdir()
    (tmp_path / "__init__.py").write_text("")
    (tmp_path / "a.py").write_text("def f():\n    from .b import g\n")
    (tmp_path / "b.py").write_text("from .sub import leaf\n")
    (tmp_path / "sub" / "__init__.py").write_text("")
    (tmp_path / "sub" / "leaf.py").write_text("import aci.a\n")
    (tmp_path / "c.py").write_text("from aci import b\n")
    (tmp_path / "d.py").write_text('REGISTRY = {"x": "aci.c:builder"}\n')
    graph = import_graph(tmp_path)
    assert graph["a"] == ["b"] and graph["b"] == ["sub", "sub.leaf"] and graph["sub.leaf"] == ["a"]
    assert graph["c"] == ["b"] and graph["d"] == ["c"]
    assert cycles(graph) == [["a", "b", "sub.leaf"]]
    assert cycles({"x": ["y"], "y": []}) == []


def test_no_file_is_past_the_line_limit():
    sizes = {str(p.relative_to(PACKAGE)): len(p.read_text().splitlines())
             for p in sorted(PACKAGE.rglob("*.py"))}
    too_long = {name: n for name, n in sizes.items() if n > LINE_LIMIT and name not in LONG_FILES}
    assert not too_long, (f"files of aci/ past {LINE_LIMIT} lines: {too_long}; split them by concept "
                          f"(docs/architecture.md), or list one in LONG_FILES with the reason")
    stale = [name for name in LONG_FILES if sizes.get(name, 0) <= LINE_LIMIT]
    assert not stale, f"LONG_FILES lists files within the limit now: {stale}; drop them"


def test_every_module_says_what_it_holds():
    missing = [name for name, path in module_names().items()
               if ast.get_docstring(ast.parse(path.read_text())) is None]
    assert not missing, f"modules without a docstring: {missing}"


if __name__ == "__main__":
    print(format_graph(import_graph()))
    print("cycles:", cycles(import_graph()))


def test_a_run_imports_no_scipy():
    """scipy is an extra (pyproject: ``lqr``): building and running an experiment, and the
    command line, must not import it; only the options that need it do (lqr, cooperative and nash
    starts, the stability gate, the oracle and the gauge), inside the functions that use it."""
    import subprocess
    import sys

    code = ("import sys, aci, aci.api, aci.experiment, aci.runner, aci.train, aci.closed_loop; "
            "print('scipy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=PACKAGE.parent)
    assert out.stdout.strip() == "False", "a module on the run's path imports scipy at import time"
