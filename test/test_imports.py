"""Layering of rdmnet_core: every module imports, and no two modules import each other, directly or in a ring.

The graph counts every import statement, function-local ones included: a cycle hidden behind a deferred import is
still a cycle (commands/compare -> scaling -> commands/compare was one). Importing a parent package implicitly is
not counted (``from .trajectory import X`` in ``sim/__init__`` is not a cycle through ``sim``).
"""
from __future__ import annotations

import ast
import importlib
from pathlib import Path
from typing import Dict, List, Set

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "rdmnet_core"


def _modules() -> Dict[str, Path]:
    out = {}
    for path in sorted((ROOT / PACKAGE).rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _resolve(module: str, is_package: bool, level: int, name: str) -> str:
    base = module.split(".") if is_package else module.split(".")[:-1]
    if level > 1:
        base = base[:len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def import_graph() -> Dict[str, Set[str]]:
    modules = _modules()
    graph: Dict[str, Set[str]] = {m: set() for m in modules}
    for mod, path in modules.items():
        is_package = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            targets: List[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                target = _resolve(mod, is_package, node.level, node.module or "") if node.level else node.module
                # `from pkg import sub` imports the submodule sub when there is one, else a name of pkg
                subs = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in modules]
                targets = subs if subs and len(subs) == len(node.names) else [target] + subs
            for t in targets:
                # the nearest module of the graph that the dotted name is (or lies in)
                while t and t not in modules:
                    t = t.rpartition(".")[0]
                if t and t != mod:
                    graph[mod].add(t)
    return graph


def find_cycle(graph: Dict[str, Set[str]]) -> List[str]:
    """One cycle as [a, b, ..., a], or [] when the graph is acyclic (iterative DFS, three colours)."""
    state: Dict[str, int] = {}
    for start in sorted(graph):
        if state.get(start):
            continue
        stack = [(start, iter(sorted(graph[start])))]
        path = [start]
        state[start] = 1
        while stack:
            node, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                state[node] = 2
                stack.pop()
                path.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                stack.append((nxt, iter(sorted(graph[nxt]))))
                path.append(nxt)
    return []


def test_the_cycle_finder_finds_a_ring():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) == []


def test_no_import_cycles_in_rdmnet_core():
    graph = import_graph()
    assert len(graph) > 50 and "rdmnet_core.settings" in graph["rdmnet_core.commands.config"]
    cycle = find_cycle(graph)
    assert not cycle, "import cycle: " + " -> ".join(cycle)


def test_library_modules_do_not_import_the_commands():
    """Commands parse arguments, call the library and print: the library never reaches back into them."""
    graph = import_graph()
    offenders = {m: sorted(t for t in deps if t.startswith(f"{PACKAGE}.commands"))
                 for m, deps in graph.items()
                 if not m.startswith(f"{PACKAGE}.commands") and m != f"{PACKAGE}.cli"}
    assert not {m: d for m, d in offenders.items() if d}


@pytest.mark.parametrize("module", sorted(_modules()))
def test_every_module_imports(module):
    importlib.import_module(module)
