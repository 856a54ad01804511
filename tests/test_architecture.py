"""The shape of the code, checked from the imports themselves (parsed with ``ast``, nothing imported).

* no import cycle among scantalk modules (function-level imports included: they hide the graph);
* no import against the layer order (``docs/interfaces.md``): geometry <- nn <- (data <- evaluate <- train)
  <- pipeline <- (batch, stream) <- (serve, integrations) <- cli, with ``export`` a leaf that imports only
  geometry and the base modules (animation, atomic, errors, constants, ...);
* no module over :data:`MAX_LINES` lines unless :data:`LONG_MODULES` states why.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "scantalk"

#: modules every layer may import (no scantalk imports of their own beyond each other)
BASE = {
    "scantalk._version", "scantalk.constants", "scantalk.errors", "scantalk.atomic", "scantalk.safe_pickle",
    "scantalk.frames", "scantalk.animation", "scantalk.assets", "scantalk.runtime", "scantalk.cost",
}

#: layer of each top-level part; a module may import its own part, the base and parts of a LOWER rank
LAYERS: dict[str, float] = {
    "geometry": 1,
    "nn": 2,
    "data": 3,
    "evaluate": 4,
    "train": 5,
    "pipeline": 6,
    "batch": 6.5,  # batch and stream run the pipeline
    "stream": 6.5,
    "serve": 7,
    "integrations": 7,
    "cli": 8,  # the command line starts everything, `scantalk serve` included
    "": 9,  # the package face, scantalk/__init__.py
    "__main__": 9,  # python -m scantalk
}
#: export is a leaf beside the others: it imports only these (and itself); the pipeline and above use it
EXPORT_MAY_IMPORT = {"geometry"}

#: imports allowed against the rules, with the reason
EXCEPTIONS: dict[tuple[str, str], str] = {
    ("scantalk.animation", "scantalk.export"):
        "Animation.save() is a convenience over export.write_animation; imported when called, so the record "
        "itself (and every layer that uses it) does not load the exporters",
}

#: lines above which a module must say why it is long
MAX_LINES = 600
LONG_MODULES: dict[str, str] = {
    "scantalk.geometry.io": "one reader and one writer per mesh format (OBJ, PLY ascii/binary, OFF, STL, XYZ) with "
                            "their error messages; splitting per format is the geometry owner's call (issue 13 "
                            "left geometry/ to the face-model work)",
    "scantalk.geometry.eigen": "the eigen-solver with its fallbacks and their diagnostics, one algorithm",
    "scantalk.geometry.operators": "cotan and robust Laplacians, mass, tangent frames and gradients: the "
                                   "operators DiffusionNet needs, computed together",
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(SRC).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted((SRC / PACKAGE).rglob("*.py"))}


MODULES = _modules()


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _import_nodes(tree: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement, at any depth, except those under ``if TYPE_CHECKING:``."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node):
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def _resolve(name: str) -> str | None:
    """The scantalk module a dotted name refers to (a module, or the module holding the attribute)."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def imports_of(module: str) -> set[str]:
    """The scantalk modules ``module`` imports (module-level and inside functions)."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in _import_nodes(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            base = node.module or ""
            if node.level:
                anchor = module.split(".") if is_pkg else module.split(".")[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            names = [f"{base}.{a.name}" for a in node.names] + [base]
        for name in names:
            if name == PACKAGE or name.startswith(PACKAGE + "."):
                target = _resolve(name)
                if target is not None and target != module:
                    out.add(target)
    # ``from scantalk.x import y`` adds both scantalk.x.y and scantalk.x; keep the package only when
    # nothing below it was named
    return {t for t in out if not any(o.startswith(t + ".") for o in out) or t in BASE}


GRAPH = {m: imports_of(m) for m in MODULES}


def _part(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_the_graph_is_parsed():
    assert len(GRAPH) > 50
    assert "scantalk.pipeline" in GRAPH["scantalk.cli.animate"]
    assert "scantalk.nn.inference" in GRAPH["scantalk.pipeline"]


def test_no_import_cycle():
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    cycles: list[list[str]] = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(GRAPH[node]):
            if (node, nxt) in EXCEPTIONS:
                continue
            if state.get(nxt) == 1:
                cycles.append(path[path.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, path)
        path.pop()
        state[node] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m, [])
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def _allowed(src: str, dst: str) -> bool:
    if dst in BASE or (src, dst) in EXCEPTIONS:
        return True
    if src in BASE:
        return dst in BASE
    a, b = _part(src), _part(dst)
    if a == b:
        return True
    if b == "export":
        return LAYERS.get(a, 0) >= LAYERS["pipeline"]
    if a == "export":
        return b in EXPORT_MAY_IMPORT
    return LAYERS[b] < LAYERS[a]


def test_imports_follow_the_layer_order():
    bad = sorted(f"{src} imports {dst}" for src, dsts in GRAPH.items() for dst in dsts if not _allowed(src, dst))
    assert not bad, "imports against the layer order (docs/interfaces.md):\n" + "\n".join(bad)


def test_every_part_has_a_layer():
    assert {_part(m) for m in MODULES if m not in BASE} <= set(LAYERS) | {"export"}


@pytest.mark.parametrize("module", sorted(MODULES))
def test_modules_stay_small(module):
    lines = MODULES[module].read_text(encoding="utf-8").count("\n")
    if module in LONG_MODULES:
        return
    assert lines <= MAX_LINES, (
        f"{module} has {lines} lines (> {MAX_LINES}): split it by responsibility, or list it in "
        "LONG_MODULES with the reason"
    )


def test_the_architecture_rules_catch_violations():
    """The checker itself: an upward import and a cycle are reported."""
    assert not _allowed("scantalk.geometry.io", "scantalk.nn.scantalk")
    assert not _allowed("scantalk.nn.scantalk", "scantalk.data.audio")
    assert not _allowed("scantalk.export.npz", "scantalk.pipeline")
    assert not _allowed("scantalk.data.audio", "scantalk.export.npz")
    assert _allowed("scantalk.pipeline", "scantalk.export")
    assert _allowed("scantalk.train.data", "scantalk.data.datasets")
