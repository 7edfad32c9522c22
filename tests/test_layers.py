"""The package's layering: every import (module level or lazy, inside a function) goes
down the layers, and the module import graph has no cycle.

Layers, bottom to top: the private helper modules directly under `kitejax/`
(`_custom_types`, `_atomic`, `_toml`, `_params`) -> physics -> systems -> analysis ->
config -> logs -> identify -> cli; `kitejax/__init__.py` re-exports from all of them.
A module may import its own subpackage and any lower layer, never a higher one.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "kitejax"
LAYERS = (
    "",  # the bottom helpers: kitejax._custom_types, kitejax._atomic, ...
    "physics",
    "systems",
    "analysis",
    "config",
    "logs",
    "identify",
    "cli",
)


def _module_name(path: pathlib.Path, root: pathlib.Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(["kitejax", *parts])


def _resolve(module: str, is_pkg: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".")
    base = base if is_pkg else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(module: str, source: str, is_pkg: bool, known: set[str]) -> set[str]:
    """Every kitejax module `module` imports, at module level or inside functions,
    including `from pkg import submodule` and `importlib` strings "kitejax.x.y:f"."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, is_pkg, node)
            found.add(target)
            found |= {f"{target}.{a.name}" for a in node.names} & known
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            if node.value.startswith("kitejax."):
                found.add(node.value.split(":")[0])
    return {m for m in found if m in known and m != module}


def layer_of(module: str) -> int:
    parts = module.split(".")
    if module == "kitejax":
        return len(LAYERS)  # the re-exporting top-level __init__
    if len(parts) == 2 and parts[1].startswith("_"):
        return 0
    return LAYERS.index(parts[1])


def violations(sources: dict[str, str], packages: set[str]) -> list[str]:
    """Upward imports and import cycles among `sources` (module name -> source)."""
    known = set(sources)
    graph = {m: imports_of(m, s, m in packages, known) for m, s in sources.items()}
    bad = [
        f"{m} (layer {LAYERS[layer_of(m)] or 'bottom'}) imports {t} "
        f"(layer {LAYERS[layer_of(t)] or 'bottom'})"
        for m, targets in sorted(graph.items())
        for t in sorted(targets)
        if m != "kitejax" and layer_of(t) > layer_of(m)
    ]
    return bad + [f"import cycle: {' -> '.join(c)}" for c in _cycles(graph)]


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle per strongly connected component with more than one module."""
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        stack.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycles.append(stack[stack.index(t) :] + [t])
            elif t not in state:
                visit(t, stack)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
    return cycles


def package_sources(root: pathlib.Path = PACKAGE) -> tuple[dict[str, str], set[str]]:
    sources, packages = {}, set()
    for path in sorted(root.rglob("*.py")):
        name = _module_name(path, root)
        sources[name] = path.read_text()
        if path.name == "__init__.py":
            packages.add(name)
    return sources, packages


def test_every_module_is_in_a_known_layer():
    sources, _ = package_sources()
    for m in sources:
        layer_of(m)  # raises ValueError for a subpackage outside LAYERS


def test_package_imports_only_downward_and_has_no_cycle():
    sources, packages = package_sources()
    assert len(sources) > 40
    problems = violations(sources, packages)
    assert problems == [], "\n".join(problems)


@pytest.mark.parametrize(
    "module, line, expected",
    [
        # physics reaching up into analysis (module level)
        ("kitejax.physics._aero", "from ..analysis._simulate import simulate", "imports"),
        # a lazy import inside a function counts too
        (
            "kitejax.systems._canopy",
            "def f():\n    from ..identify import fit",
            "imports",
        ),
        # an absolute import upwards
        ("kitejax.logs._flightlog", "import kitejax.cli._main", "imports"),
        # a bottom helper importing a layer
        ("kitejax._atomic", "from .physics._frames import skew", "imports"),
        # two identify modules importing each other: a cycle within a layer
        ("kitejax.identify._uncertainty", "from ._fit import fit", "cycle"),
    ],
)
def test_checker_catches_a_planted_violation(module, line, expected):
    """The checker itself: plant one bad import in the real sources and it is found."""
    sources, packages = package_sources()
    planted = dict(sources)
    if expected == "cycle":
        planted["kitejax.identify._fit"] += "\nfrom ._uncertainty import analyse\n"
    planted[module] += "\n" + line + "\n"
    problems = violations(planted, packages)
    assert any(expected in p and module in p for p in problems), problems


def test_checker_reads_importlib_strings():
    sources, packages = package_sources()
    planted = dict(sources)
    planted["kitejax.config._system_file"] += '\nX = "kitejax.cli._planar:stability"\n'
    problems = violations(planted, packages)
    assert any("kitejax.cli._planar" in p for p in problems), problems
