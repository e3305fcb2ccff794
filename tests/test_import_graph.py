"""The import graph of `sg2loc` and `app` has no cycles and never points upwards.

Static (ast, nothing is imported): every `import` / `from ... import` in a module counts,
at module level and inside functions alike, because a deferred import is still a dependency
a reader has to follow (docs/architecture.md, "Layers"). Edges go from a module to the
project modules it names; `from pkg import name` counts as an edge to `pkg.name` when that
is a module, else to `pkg`.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sg2loc", "app")
# What the library must never import (the app, the web stack, the 3D viewer).
FORBIDDEN_IN_LIBRARY = ("app", "viser", "fastapi", "uvicorn", "starlette")
# The library's layers, bottom first (docs/architecture.md, "Folders"): a module may import its
# own layer and the layers below it, never one above. `core` is the method itself; `synth` (the
# sample generator, which ships each map's learned encoder) lies below `experiments`, because the
# pairings it needs are the dataset's (sg2loc/io/datasets/pairing.py).
LAYERS = ("core", "sim", "io", "learned", "synth", "experiments", "cli")

def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def collect_modules(root: Path = ROOT) -> dict[str, Path]:
    """Every project module under PACKAGES: dotted name -> source path."""
    mods = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            mods[_module_name(path, root)] = path
    return mods


def _resolve_relative(module: str, is_package: bool, level: int, target: str | None) -> str:
    base = module.split(".")
    if not is_package:
        base = base[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join(base + ([target] if target else []))


def imported_names(module: str, path: Path) -> set[str]:
    """Dotted names `module` imports anywhere in its source (external ones included)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_package = path.name == "__init__.py"
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = (_resolve_relative(module, is_package, node.level, node.module)
                    if node.level else node.module or "")
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names if alias.name != "*")
    return names


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """module -> the project modules it imports (a name that is no module maps to its package)."""
    graph: dict[str, set[str]] = {}
    for mod, path in modules.items():
        deps = set()
        for name in imported_names(mod, path):
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name and name != mod and not _is_ancestor_package(name, mod):
                deps.add(name)
        graph[mod] = deps
    return graph


def _is_ancestor_package(name: str, mod: str) -> bool:
    # `import sg2loc.synth.build` also binds (and runs) `sg2loc` and `sg2loc.synth`; an
    # edge to one's own enclosing package is how Python works, not a layering choice.
    return mod.startswith(name + ".")


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    comps: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(comps)


def upward_imports(modules: dict[str, Path]) -> list[str]:
    """`library -> forbidden` lines for every sg2loc module naming app or the web stack."""
    bad = []
    for mod, path in modules.items():
        if mod.split(".")[0] != "sg2loc":
            continue
        for name in sorted(imported_names(mod, path)):
            if name.split(".")[0] in FORBIDDEN_IN_LIBRARY:
                bad.append(f"{mod} -> {name}")
    return bad


@pytest.fixture(scope="module")
def modules() -> dict[str, Path]:
    mods = collect_modules()
    assert "sg2loc.core.localizer" in mods and "app.session" in mods, sorted(mods)[:5]
    return mods


def test_no_import_cycles(modules):
    cycles = find_cycles(import_graph(modules))
    assert not cycles, "import cycles (each line one strongly connected set):\n" + "\n".join(
        " <-> ".join(c) for c in cycles)


def test_library_never_imports_app_or_web_stack(modules):
    bad = upward_imports(modules)
    assert not bad, "upward imports from sg2loc/:\n" + "\n".join(bad)


def layer_of(mod: str) -> int | None:
    """Index in LAYERS of an sg2loc module's subpackage (None: the top-level package)."""
    parts = mod.split(".")
    if parts[0] != "sg2loc" or len(parts) < 2:
        return None
    if parts[1] not in LAYERS:
        raise AssertionError(f"{mod} lies in no layer: put it in one of {LAYERS} (docs/architecture.md)")
    return LAYERS.index(parts[1])


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    """`module -> dependency` lines where a library module imports a layer above its own."""
    bad = []
    for mod in sorted(graph):
        own = layer_of(mod)
        if own is None:
            continue
        for dep in sorted(graph[mod]):
            theirs = layer_of(dep)
            if theirs is not None and theirs > own:
                bad.append(f"{mod} ({LAYERS[own]}) -> {dep} ({LAYERS[theirs]})")
    return bad


def test_every_library_module_lies_in_a_layer_and_imports_only_downwards(modules):
    graph = import_graph(modules)
    assert {f"sg2loc.{layer}" for layer in LAYERS} <= set(graph), sorted(graph)[:10]
    bad = layer_violations(graph)
    assert not bad, "imports that point up the layers:\n" + "\n".join(bad)


def test_the_core_method_imports_only_the_core(modules):
    graph = import_graph(modules)
    core = sorted(m for m in graph if m.startswith("sg2loc.core."))
    assert {"sg2loc.core.localizer", "sg2loc.core.filter", "sg2loc.core.raycast"} <= set(core)
    bad = [f"{m} -> {d}" for m in core for d in sorted(graph[m])
           if not d.startswith("sg2loc.core") and d != "sg2loc"]
    assert not bad, "the core method imports experiments or I/O:\n" + "\n".join(bad)


def reachable(graph: dict[str, set[str]], start: set[str]) -> set[str]:
    """Every module `start` imports, directly or through others."""
    seen: set[str] = set()
    todo = list(start)
    while todo:
        for dep in graph.get(todo.pop(), ()):
            if dep not in seen:
                seen.add(dep)
                todo.append(dep)
    return seen


def test_the_house_in_one_assertion(modules):
    # Issue 38: no cycles, nothing upward, and the sample generator below the experiments.
    graph = import_graph(modules)
    assert find_cycles(graph) == []
    assert upward_imports(modules) == []
    assert layer_violations(graph) == []
    synth = {m for m in graph if m == "sg2loc.synth" or m.startswith("sg2loc.synth.")}
    assert "sg2loc.synth.build" in synth
    into_experiments = sorted(d for d in reachable(graph, synth)
                              if d == "sg2loc.experiments" or d.startswith("sg2loc.experiments."))
    assert not into_experiments, f"sg2loc.synth imports (directly or not) {into_experiments}"


def test_the_synth_check_sees_an_indirect_import():
    graph = {"sg2loc.synth.build": {"sg2loc.learned.choice"},
             "sg2loc.learned.choice": {"sg2loc.experiments.windows"}}
    assert reachable(graph, {"sg2loc.synth.build"}) == {"sg2loc.learned.choice", "sg2loc.experiments.windows"}
    assert layer_violations(graph) == [
        "sg2loc.learned.choice (learned) -> sg2loc.experiments.windows (experiments)"]


def test_the_layer_check_catches_an_upward_import():
    graph = {"sg2loc.core.filter": {"sg2loc.experiments.evaluate"}, "sg2loc.experiments.evaluate": {"sg2loc.core.filter"},
             "sg2loc.io.recording": {"sg2loc.core.filter", "sg2loc.sim.odometry"}}
    assert layer_violations(graph) == ["sg2loc.core.filter (core) -> sg2loc.experiments.evaluate (experiments)"]
    with pytest.raises(AssertionError, match="lies in no layer"):
        layer_of("sg2loc.misc.helpers")

def test_the_walker_sees_function_level_and_relative_imports(tmp_path):
    pkg = tmp_path / "sg2loc"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from .b import g\n    return g\n")
    (pkg / "b.py").write_text("def g():\n    import sg2loc.a\n    import viser\n")
    mods = collect_modules(tmp_path)
    graph = import_graph(mods)
    assert graph["sg2loc.a"] == {"sg2loc.b"} and graph["sg2loc.b"] == {"sg2loc.a"}
    assert find_cycles(graph) == [["sg2loc.a", "sg2loc.b"]]
    assert upward_imports(mods) == ["sg2loc.b -> viser"]
