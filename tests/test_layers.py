"""The package's layers: which module may import which, checked on the source and in fresh interpreters.

PixelEncoder (torch only) <- artifacts <- hub <- torch_layers <- policies <- algorithms; pretraining builds on
the seam (encoder, artifacts, hub, cards) and never on the RL side; the CLI loads click only until a command runs.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "sb3_vpcpm"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Every ``sb3_vpcpm`` module -> the ``sb3_vpcpm`` modules it imports anywhere (function bodies included)."""
    modules = {_module_name(path): path for path in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join([*package.split(".")[: len(package.split(".")) - node.level + 1], base])
                submodules = {f"{base}.{alias.name}" for alias in node.names}
                targets |= submodules
                if submodules - set(modules):  # a name of the module itself, not only its submodules
                    targets.add(base)
        graph[name] = {t for t in targets if t in modules and t != name}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    cycles, state = [], {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = "open"
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                cycles.append([*path[path.index(nxt):], nxt])
            elif nxt not in state:
                visit(nxt, [*path, nxt])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    return cycles


def test_no_module_imports_one_that_imports_it_back():
    # Packages (__init__) re-export their submodules; a submodule importing a sibling through the package is
    # still an edge to that sibling, so the check ignores only the package -> own submodule edges.
    graph = {name: {t for t in targets if not (t.startswith(name + ".") and name in PACKAGE_INITS)}
             for name, targets in import_graph().items()}
    assert _cycles(graph) == []


PACKAGE_INITS = {_module_name(p) for p in PACKAGE.rglob("__init__.py")}


def test_the_layers():
    graph = import_graph()

    def reaches(start: str) -> set[str]:
        seen, todo = set(), [start]
        while todo:
            for nxt in graph[todo.pop()] - seen:
                seen.add(nxt)
                todo.append(nxt)
        return seen

    rl_side = {"sb3_vpcpm.algorithms", "sb3_vpcpm.policies", "sb3_vpcpm.buffers", "sb3_vpcpm.torch_layers",
               "sb3_vpcpm.training", "sb3_vpcpm.callbacks"}
    assert graph["sb3_vpcpm.errors"] == set()  # raised by every part
    assert graph["sb3_vpcpm.sb3_compat"] == set()  # SB3's private API: SB3 and torch only
    # the network, and the format's vocabulary of its architecture (torch-free)
    assert reaches("sb3_vpcpm.encoder") <= {"sb3_vpcpm.errors", "sb3_vpcpm.artifact_format", "sb3_vpcpm.serialization",
                                            "sb3_vpcpm.fileio", "sb3_vpcpm.version", "sb3_vpcpm.settings"}
    assert graph["sb3_vpcpm.fileio"] <= {"sb3_vpcpm.errors"}  # how files are read and written, by every part
    assert graph["sb3_vpcpm.serialization"] <= {"sb3_vpcpm.version", "sb3_vpcpm.fileio", "sb3_vpcpm.errors"}
    assert reaches("sb3_vpcpm.artifacts") <= {"sb3_vpcpm.encoder", "sb3_vpcpm.fileio", "sb3_vpcpm.serialization",
                                              "sb3_vpcpm.version", "sb3_vpcpm.errors", "sb3_vpcpm.artifact_format",
                                              "sb3_vpcpm.settings"}
    # the on-disk records: each read and written in one module that needs no torch model and no RL code
    assert reaches("sb3_vpcpm.artifact_format") <= {"sb3_vpcpm.errors", "sb3_vpcpm.serialization", "sb3_vpcpm.fileio",
                                                    "sb3_vpcpm.version", "sb3_vpcpm.settings"}
    assert reaches("sb3_vpcpm.run_format") <= {"sb3_vpcpm.errors", "sb3_vpcpm.fileio"}
    assert "sb3_vpcpm.torch_layers" not in reaches("sb3_vpcpm.hub")
    for module in graph:
        if module.startswith("sb3_vpcpm.pretraining"):
            assert not reaches(module) & rl_side, module
    assert graph["sb3_vpcpm.torch_layers"] & {"sb3_vpcpm.policies", "sb3_vpcpm.algorithms"} == set()


LOADED = """
import json, sys
import {module}
print(json.dumps(sorted(sys.modules)))
"""


@pytest.mark.parametrize(("module", "forbidden"), [
    ("sb3_vpcpm", ["click", "torch", "stable_baselines3", "sb3_vpcpm.algorithms", "sb3_vpcpm.policies"]),
    ("sb3_vpcpm.pretraining", ["click", "sb3_vpcpm.algorithms", "sb3_vpcpm.policies", "sb3_vpcpm.buffers",
                               "sb3_vpcpm.torch_layers", "stable_baselines3"]),
    ("sb3_vpcpm.cli", ["torch", "huggingface_hub", "sb3_vpcpm.pretraining.trainer", "sb3_vpcpm.pretraining.probe",
                       "stable_baselines3", "dm_control"]),
    ("sb3_vpcpm.encoder", ["stable_baselines3", "huggingface_hub", "click", "sb3_vpcpm.artifacts"]),
    ("sb3_vpcpm.artifacts", ["stable_baselines3", "huggingface_hub", "click", "sb3_vpcpm.hub"]),
    ("sb3_vpcpm.torch_layers", ["click", "sb3_vpcpm.policies", "sb3_vpcpm.algorithms", "sb3_vpcpm.pretraining"]),
])
def test_entry_modules_load_only_their_layer(module, forbidden):
    result = subprocess.run([sys.executable, "-c", LOADED.format(module=module)], capture_output=True, text=True,
                            timeout=120, check=True)
    loaded = set(json.loads(result.stdout))
    assert not loaded & set(forbidden), f"import {module} loaded {sorted(loaded & set(forbidden))}"
