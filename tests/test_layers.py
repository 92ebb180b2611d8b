"""The import graph of the installed packages: every import points down the layers, and no module
imports itself back through others (no cycles, lazy imports inside functions counted too).

    avfleet (the CLI: one thin module per command)
      experiments, benchmarks (studies: spec, plan, executors, figures and tables, statistics; `avfleet bench`'s sections)
        fleet_launch (the Fleet API: the fleet's processes, their supervision and options)
          training, sumo_bridge_node, av_agent_node, roadside_node (the trainer; the thin ROS adapters)
            fleet_control (decentralised control without ROS)
              merge_scenario, fleet_policy, fleet_bags (the pure simulation core; the pure policy; bags)
                fleet_contract (topics, the ROS environment, reporting)

docs/architecture.md draws the same picture. Within the CLI, no command module imports another.
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

LAYERS = {"fleet_contract": 0, "merge_scenario": 1, "fleet_policy": 1, "fleet_bags": 1, "fleet_control": 2,
          "training": 3, "sumo_bridge_node": 3, "av_agent_node": 3, "roadside_node": 3, "fleet_launch": 4,
          "experiments": 5, "benchmarks": 5, "avfleet": 6}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in LAYERS:
        root = Path(importlib.util.find_spec(pkg).origin).parent
        for path in root.rglob("*.py"):
            parts = path.relative_to(root.parent).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


MODULES = _modules()


def _resolve(module: str, path: Path, node: ast.ImportFrom) -> list[str]:
    """The modules an ``import from`` names: ``from . import x`` is the submodule x where one exists."""
    if node.level:
        base = module.split(".")
        if path.name != "__init__.py":
            base = base[:-1]
        base = base[:len(base) - node.level + 1]
        prefix = ".".join(base + ([node.module] if node.module else []))
    else:
        prefix = node.module
    subs = [f"{prefix}.{a.name}" for a in node.names if f"{prefix}.{a.name}" in MODULES]
    return subs if len(subs) == len(node.names) else subs + [prefix]


def imports_of(module: str) -> set[str]:
    """Every project module ``module`` imports, at any depth of its code."""
    path = MODULES[module]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = _resolve(module, path, node)
        else:
            continue
        for name in names:
            # the longest project module that the name is or lies in
            while name and name not in MODULES:
                name = name.rpartition(".")[0]
            if name and name != module:
                found.add(name)
    return found


GRAPH = {m: imports_of(m) for m in MODULES}


def test_the_graph_is_read():
    assert len(MODULES) > 60
    assert "merge_scenario.simulation" in GRAPH["merge_scenario"]
    assert "fleet_policy.policy" in GRAPH["fleet_policy.checkpoint"]


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_point_down(module):
    pkg = module.split(".")[0]
    upward = sorted(t for t in GRAPH[module]
                    if t.split(".")[0] != pkg and LAYERS[t.split(".")[0]] >= LAYERS[pkg])
    assert upward == [], f"{module} imports {upward}, at or above its layer ({pkg}: {LAYERS[pkg]})"


def test_no_import_cycles():
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for t in sorted(GRAPH[m]):
            if state.get(t) == 1:
                cycle = stack[stack.index(t):] + [t]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)


# The CLI's modules that are no command: what the fork server preloads and the doctor's echo process
# (commands may use them), and the entry point (which imports every command).
CLI_HELPERS = {"avfleet.fork_preload", "avfleet.ros_echo"}
COMMANDS = sorted(m for m in MODULES if m.startswith("avfleet.") and m not in CLI_HELPERS | {"avfleet.cli"})


@pytest.mark.parametrize("module", COMMANDS)
def test_command_modules_import_no_other_command(module):
    others = sorted(t for t in GRAPH[module] if t.split(".")[0] == "avfleet" and t not in CLI_HELPERS)
    assert others == [], f"{module} imports {others}: what commands share belongs below the CLI"
