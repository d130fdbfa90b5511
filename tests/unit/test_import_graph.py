"""The package import graph: no cycles, and every layer imports only the layers below it.

Every import counts, including those inside function bodies (a cycle hidden in a function is
still a cycle: it only fails later, at call time). Imports under ``if TYPE_CHECKING:`` do not:
they never run. Layers, lowest first (docs/ARCHITECTURE.md, "Layers"): ``protocol`` (the wire
and scenario contract), ``sim`` (the world), ``agent`` (one robot: it imports ``protocol``
alone, never the sim), ``coordinator`` (the operator's side).
"""

from __future__ import annotations

import ast
from collections.abc import Iterator, Mapping
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("protocol", "sim", "agent", "coordinator")
# What each top-level package may import besides itself.
ALLOWED: dict[str, frozenset[str]] = {
    "protocol": frozenset(),
    "sim": frozenset({"protocol"}),
    "agent": frozenset({"protocol"}),  # a robot on real hardware has no sim
    "coordinator": frozenset({"protocol", "sim", "agent"}),
}

Graph = dict[str, set[str]]


def module_files() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _runtime_imports(tree: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.If) and _is_type_checking(node):
            yield from (n for s in node.orelse for n in _runtime_imports_of(s))
            continue
        yield from _runtime_imports_of(node)


def _runtime_imports_of(node: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    if isinstance(node, ast.Import | ast.ImportFrom):
        yield node
        return
    yield from _runtime_imports(node)


def _package_of(module: str, path: Path) -> str:
    return module if path.name == "__init__.py" else module.rpartition(".")[0]


def import_graph(files: Mapping[str, Path]) -> Graph:
    """Module -> the project modules it imports (a ``from a import b`` of a submodule counts
    as an import of ``a.b``)."""
    graph: Graph = {m: set() for m in files}
    for module, path in files.items():
        for node in _runtime_imports(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                base = node.module or ""
                if node.level:
                    pkg = _package_of(module, path).split(".")
                    pkg = pkg[: len(pkg) - node.level + 1]
                    base = ".".join([*pkg, base] if base else pkg)
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base
                           for a in node.names]
            graph[module].update(t for t in targets if t in files and t != module)
    return graph


def find_cycle(graph: Mapping[str, set[str]]) -> list[str] | None:
    """One cycle as a path ``[a, b, ..., a]``, or None."""
    state: dict[str, int] = {}  # 1: on the DFS stack, 2: done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt):], nxt]
            if nxt not in state and (found := visit(nxt)) is not None:
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)) is not None:
            return found
    return None


def upward_imports(graph: Mapping[str, set[str]]) -> list[str]:
    out = []
    for module, targets in sorted(graph.items()):
        layer = module.split(".")[0]
        for target in sorted(targets):
            other = target.split(".")[0]
            if other != layer and other not in ALLOWED[layer]:
                out.append(f"{module} -> {target}")
    return out


@pytest.fixture(scope="module")
def graph() -> Graph:
    return import_graph(module_files())


def test_the_graph_sees_the_packages(graph: Graph) -> None:
    # Guards the two tests below against passing on an empty or unresolved graph.
    assert {"protocol.scenario", "agent.admm", "coordinator.cli", "sim.node"} <= set(graph)
    assert "protocol.scenario" in graph["agent.schedules"]
    assert "coordinator.record.writer" in graph["coordinator.cli"]


def test_no_import_cycles(graph: Graph) -> None:
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_no_upward_imports(graph: Graph) -> None:
    assert upward_imports(graph) == []


def test_the_checks_catch_what_they_look_for() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"b"}}) is None
    assert upward_imports({"protocol.scenario": {"agent.schedules"},
                           "agent.node": {"protocol.dynamics", "protocol.keys"}}) == [
        "protocol.scenario -> agent.schedules"]


def test_type_checking_imports_do_not_count(tmp_path: Path) -> None:
    src = tmp_path / "protocol" / "a.py"
    src.parent.mkdir()
    src.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import protocol.b\n"
                   "def f() -> None:\n    from protocol import c\n")
    for name in ("b", "c"):
        (tmp_path / "protocol" / f"{name}.py").write_text("")
    files = {f"protocol.{n}": tmp_path / "protocol" / f"{n}.py" for n in ("a", "b", "c")}
    assert import_graph(files)["protocol.a"] == {"protocol.c"}
