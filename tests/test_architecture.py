"""The package layout is the data flow: each stage imports only the stages below it, no cycles.

kinematics -> collision -> optim -> _backward -> planner -> the package's public namespace;
control stands apart (it imports no planner stage); data loads bundled problems into the
collision stage's types; envs use the public API only.
"""
from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PKG = ROOT / "torchtraj"

# rank of each stage; a module may import its own stage or a lower one
STAGES = {
    "torchtraj.kinematics": 0,
    "torchtraj.collision": 1,
    "torchtraj.optim": 2,
    "torchtraj._backward": 3,
    "torchtraj.planner": 4,
    "torchtraj.data": 5,
    "torchtraj.distributed": 6,
    "torchtraj": 7,  # the package __init__: the public namespace
}
# control is independent of the planner stages
CONTROL_MAY_IMPORT = {"torchtraj.control"}
# envs see what a user sees
ENVS_MAY_IMPORT = {"torchtraj", "torchtraj.control", "torchtraj.data"}


def _module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: pathlib.Path) -> list[tuple[str, int]]:
    """(absolute module imported, line) for every import in the file, lazy ones included."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((mod, node.lineno))
            # `from torchtraj.x import y` may import the submodule torchtraj.x.y
            out += [(f"{mod}.{a.name}", node.lineno) for a in node.names]
    return out


def _stage(mod: str) -> str | None:
    best = None
    for s in STAGES:
        if (mod == s or mod.startswith(s + ".")) and (best is None or len(s) > len(best)):
            best = s
    return best


def _own_modules() -> dict[str, pathlib.Path]:
    return {_module_name(p): p for p in PKG.rglob("*.py")}


def _resolve(mod: str, known: dict[str, pathlib.Path]) -> str | None:
    """The torchtraj module an import refers to (a name imported from a module resolves to it)."""
    while mod and mod not in known:
        mod = mod.rpartition(".")[0]
    return mod or None


SOURCES = sorted(p for p in PKG.rglob("*.py"))


def _upward(me: str, imports) -> list[tuple[str, int]]:
    """The imports of module `me` that reach a stage above its own."""
    bad = []
    for mod, line in imports:
        if not (mod == "torchtraj" or mod.startswith("torchtraj.")) or me == "torchtraj":
            continue
        if me.startswith("torchtraj.control"):
            if not any(mod == c or mod.startswith(c + ".") for c in CONTROL_MAY_IMPORT):
                bad.append((mod, line))
        elif not mod.startswith("torchtraj.control") and STAGES[_stage(mod)] > STAGES[_stage(me)]:
            bad.append((mod, line))
    return bad


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_imports_a_stage_above_it(path):
    me = _module_name(path)
    bad = _upward(me, _imports(path))
    assert not bad, f"{me} imports stages above it: {bad}"


def test_the_layering_check_sees_violations():
    assert _upward("torchtraj.kinematics.robot", [("torchtraj.optim.sco", 3)]) == [("torchtraj.optim.sco", 3)]
    assert _upward("torchtraj.control.ilqr", [("torchtraj.planner", 5)]) == [("torchtraj.planner", 5)]
    assert _upward("torchtraj.optim.sco", [("torchtraj.collision.world", 1), ("numpy", 2)]) == []


def test_import_graph_has_no_cycle():
    known = _own_modules()
    graph = {}
    for name, path in known.items():
        deps = set()
        for mod, _ in _imports(path):
            target = _resolve(mod, known) if mod.startswith("torchtraj") else None
            # a package's __init__ importing its own submodules is not a cycle of the layering
            if target and target != name and not target.startswith(name + "."):
                deps.add(target)
        graph[name] = deps
    # packages depend on their __init__ only through their submodules: drop edges to parents
    for name in graph:
        graph[name] = {d for d in graph[name] if not name.startswith(d + ".")}
    state, stack = {}, []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for d in sorted(graph.get(n, ())):
            if state.get(d) == 1:
                cycle = stack[stack.index(d):] + [d]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if d not in state:
                visit(d)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)


@pytest.mark.parametrize("path", sorted((ROOT / "envs").rglob("*.py")), ids=lambda p: p.name)
def test_envs_use_the_public_api_only(path):
    bad = [(m, line) for m, line in _imports(path)
           if (m == "torchtraj" or m.startswith("torchtraj.")) and m not in ENVS_MAY_IMPORT
           and m.rpartition(".")[0] not in ENVS_MAY_IMPORT]
    assert not bad, f"envs/{path.name} imports torchtraj internals: {bad}"


def test_backward_is_private_and_its_public_names_reach_the_top():
    import torchtraj

    for name in ("AdjointSettings", "GradientStatus", "check_gradients", "GradCheckResult"):
        assert name in torchtraj.__all__
    assert not any(n.startswith("_") for n in torchtraj.__all__)
