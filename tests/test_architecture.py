"""The package layout is the architecture: rooms import only the rooms below them.

The import graph is read with ``ast`` from the source files (imports inside functions
included, since a lazy import still ties two modules together), so the test needs none of
the heavy dependencies. It fails on

- any import cycle between modules,
- a room importing a room it may not (``ALLOWED``: the layers of the README's picture),
- ``renderers`` importing anything from ``meshloc``,
- a private name (``_x``, or a name from a private module) imported across rooms,
- a module above ``MAX_LINES`` lines without a note at its top saying why,
- a room without an ``__init__`` docstring saying what it holds and what it may import.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("meshloc", "renderers")
MAX_LINES = 500

# room -> rooms it may import (besides itself). Foundation first, commands last.
FOUNDATION = {"meshloc.errors", "meshloc.util"}
ALLOWED: dict[str, set[str]] = {
    "renderers": set(),
    "meshloc.errors": set(),
    "meshloc.util": {"meshloc.errors"},
    "meshloc.geometry": FOUNDATION | {"renderers"},
    "meshloc.features": FOUNDATION | {"meshloc.geometry"},
    "meshloc.meshes": FOUNDATION | {"meshloc.geometry", "renderers"},
    "meshloc.datasets": FOUNDATION | {"meshloc.geometry", "meshloc.meshes"},
    "meshloc.retrieval": FOUNDATION | {"meshloc.geometry", "meshloc.features"},
    "meshloc.synth": FOUNDATION | {"meshloc.geometry", "meshloc.meshes", "meshloc.datasets", "renderers"},
    "meshloc.mapping": FOUNDATION | {"meshloc.geometry", "meshloc.meshes", "meshloc.datasets", "meshloc.features",
                                     "meshloc.retrieval", "renderers"},
    "meshloc.localization": FOUNDATION | {"meshloc.geometry", "meshloc.meshes", "meshloc.datasets",
                                          "meshloc.features", "meshloc.retrieval", "meshloc.mapping", "renderers"},
    "meshloc.indoor": FOUNDATION | {"meshloc.geometry", "meshloc.meshes", "meshloc.datasets", "meshloc.features",
                                    "meshloc.retrieval", "meshloc.localization", "renderers"},
    "meshloc.panoramic": FOUNDATION | {"meshloc.geometry", "meshloc.meshes", "meshloc.datasets", "meshloc.features",
                                       "meshloc.retrieval", "meshloc.mapping", "meshloc.localization",
                                       "meshloc.indoor", "renderers"},
    "meshloc.evaluation": FOUNDATION | {"meshloc.geometry", "meshloc.meshes", "meshloc.datasets", "meshloc.features",
                                        "meshloc.retrieval", "meshloc.mapping", "meshloc.localization",
                                        "meshloc.indoor", "meshloc.panoramic", "renderers"},
}
# The CLI may import everything; the package root only re-exports the geometry types.
ALLOWED["meshloc.commands"] = set(ALLOWED) | {"meshloc.synth"}
ALLOWED["meshloc.cli"] = {"meshloc.commands", "meshloc.errors"}
ALLOWED["meshloc"] = {"meshloc.geometry"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def room_of(module: str) -> str:
    """``meshloc.mapping.build`` -> ``meshloc.mapping``; top-level modules are rooms of their own."""
    parts = module.split(".")
    if parts[0] == "renderers":
        return "renderers"
    return ".".join(parts[:2])


def source_files() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


MODULES = source_files()


def imports_of(module: str, path: Path) -> list[tuple[str, list[str], int]]:
    """(imported module, imported names, line) for every import of a project module."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] in PACKAGES:
                    out.append((a.name, [], node.lineno))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_pkg else module.split(".")[:-1]
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] not in PACKAGES:
                continue
            names = [a.name for a in node.names]
            # "from pkg import submodule" imports that module
            subs = [n for n in names if f"{target}.{n}" in MODULES]
            for n in subs:
                out.append((f"{target}.{n}", [], node.lineno))
            rest = [n for n in names if n not in subs]
            if rest or not subs:
                out.append((target, rest, node.lineno))
    return out


GRAPH: dict[str, list[tuple[str, list[str], int]]] = {m: imports_of(m, p) for m, p in MODULES.items()}


def resolve(target: str) -> str | None:
    """The project module an import refers to (a module, or the package whose attribute it is)."""
    while target and target not in MODULES:
        target = target.rpartition(".")[0]
    return target or None


def test_the_graph_is_read():
    # a sanity check that the walk found the project and its imports
    assert "meshloc.localization.localizer" in MODULES and "renderers.raycast" in MODULES
    assert any(t == "meshloc.geometry.camera" for t, _, _ in GRAPH["meshloc.localization.localizer"])


def test_no_import_cycles():
    edges: dict[str, set[str]] = defaultdict(set)
    for m, imps in GRAPH.items():
        for target, _, _ in imps:
            t = resolve(target)
            if t is not None and t != m and not m.startswith(t + "."):  # a package's own __init__ is not a cycle
                edges[m].add(t)
    WHITE, GREY, BLACK = 0, 1, 2
    color = {m: WHITE for m in MODULES}
    cycles = []

    def visit(m: str, stack: list[str]) -> None:
        color[m] = GREY
        stack.append(m)
        for t in sorted(edges[m]):
            if color[t] == GREY:
                cycles.append(stack[stack.index(t):] + [t])
            elif color[t] == WHITE:
                visit(t, stack)
        stack.pop()
        color[m] = BLACK

    for m in sorted(MODULES):
        if color[m] == WHITE:
            visit(m, [])
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_rooms_import_only_the_rooms_below_them():
    bad = []
    for m, imps in GRAPH.items():
        room = room_of(m)
        assert room in ALLOWED, f"{m}: room {room} is not in the layer table of this test"
        for target, _, line in imps:
            t = room_of(target)
            if t != room and t not in ALLOWED[room]:
                bad.append(f"{MODULES[m].relative_to(ROOT)}:{line}: {room} imports {target}")
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def test_renderers_stand_alone():
    bad = [f"{m}: {t}" for m, imps in GRAPH.items() if m.startswith("renderers")
           for t, _, _ in imps if t.startswith("meshloc")]
    assert not bad, bad


def test_no_private_name_crosses_a_room():
    bad = []
    for m, imps in GRAPH.items():
        for target, names, line in imps:
            if room_of(target) == room_of(m):
                continue
            private_module = any(p.startswith("_") and p != "__init__" for p in target.split("."))
            private_names = [n for n in names if n.startswith("_")]
            if private_module or private_names:
                bad.append(f"{MODULES[m].relative_to(ROOT)}:{line}: {target} {private_names or ''}")
    assert not bad, "private names imported across rooms:\n" + "\n".join(bad)


def test_long_modules_say_why():
    bad = []
    for m, p in MODULES.items():
        lines = p.read_text(encoding="utf-8").splitlines()
        if len(lines) > MAX_LINES:
            doc = ast.get_docstring(ast.parse("\n".join(lines))) or ""
            if "Why this module is long" not in doc:
                bad.append(f"{p.relative_to(ROOT)}: {len(lines)} lines")
    assert not bad, (f"modules above {MAX_LINES} lines need a 'Why this module is long' paragraph in their "
                     "docstring (or a split):\n" + "\n".join(bad))


@pytest.mark.parametrize("room", sorted({room_of(m) for m in MODULES if "." in m and (ROOT / m.replace(".", "/")).is_dir()}))
def test_every_room_says_what_it_holds_and_may_import(room):
    init = ROOT / room.replace(".", "/") / "__init__.py"
    doc = ast.get_docstring(ast.parse(init.read_text(encoding="utf-8")))
    assert doc, f"{init.relative_to(ROOT)} has no docstring"
    assert "May import:" in doc, f"{init.relative_to(ROOT)}: its docstring should end with 'May import: ...'"
