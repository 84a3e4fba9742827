"""cm2_habitat's imports run one way (models <- agent <- loop <- trainer), and the networks import alone.

The layer test reads the source (ast); the boundary test imports ``cm2_habitat.models`` in a fresh interpreter
and lists what got loaded. Both are checked against a module that must fail them, so they can fail.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "cm2_habitat"

# Module -> layer; a module may import only modules of a lower layer (models/ imports itself freely).
LAYERS: dict[str, int] = {
    "cm2_habitat": 0,  # the packages' __init__ (exact names only)
    "cm2_habitat.data": 0,
    "cm2_habitat.models": 0,
    "cm2_habitat.episode_metrics": 0,
    "cm2_habitat.configs": 1,
    "cm2_habitat.local_ranks": 1,
    "cm2_habitat.data.store": 1,
    "cm2_habitat.observations": 1,
    "cm2_habitat.checkpoints": 2,
    "cm2_habitat.config_checks": 2,
    "cm2_habitat.pictures": 2,
    "cm2_habitat.planner": 2,
    "cm2_habitat.sensors": 2,
    "cm2_habitat.data.synthetic": 2,
    "cm2_habitat.data.frames": 2,
    "cm2_habitat.data.store_settings": 2,
    "cm2_habitat.envs": 3,  # its workers register the sensors
    "cm2_habitat.controller": 3,
    "cm2_habitat.data.dataset": 3,
    "cm2_habitat.episodes": 4,
    "cm2_habitat.policy": 5,
    "cm2_habitat.data.ground_truth": 5,
    "cm2_habitat.evaluation": 6,
    "cm2_habitat.training": 6,
    "cm2_habitat.data.collect": 6,
    "cm2_habitat.inference": 7,
    "cm2_habitat.trainer": 8,
    "cm2_habitat.registration": 9,
    "cm2_habitat.main_job": 9,
}
PROJECT = ("cm2_habitat", "habitat_extensions")


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


PACKAGES = ("cm2_habitat", "cm2_habitat.data")


def _layer(module: str) -> int:
    for name in sorted(LAYERS, key=len, reverse=True):
        if module == name or (module.startswith(name + ".") and name not in PACKAGES):
            return LAYERS[name]
    raise KeyError(f"{module} has no layer in tests/test_cm2_layers.py: add it to LAYERS")


def _is_module(name: str) -> bool:
    path = PACKAGE.parent.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def module_imports(tree: ast.Module, module: str, is_package: bool) -> list[tuple[str, bool, int]]:
    """(imported project module, inside a function, line) of every import statement, ``TYPE_CHECKING`` blocks
    included; ``from pkg import name`` imports the module ``pkg.name`` where that is a module of the tree."""
    out = []
    package = module if is_package else module.rsplit(".", 1)[0]

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            nested = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
            if isinstance(child, ast.ImportFrom):
                name = child.module or ""
                if child.level:
                    base = package.split(".")[: len(package.split(".")) - child.level + 1]
                    name = ".".join([*base, name] if name else base)
                if name.startswith(PROJECT):
                    for alias in child.names:
                        sub = f"{name}.{alias.name}"
                        out.append((sub if _is_module(sub) else name, in_function, child.lineno))
            elif isinstance(child, ast.Import):
                out.extend(
                    (a.name, in_function, child.lineno) for a in child.names if a.name.startswith(PROJECT)
                )
            visit(child, nested)

    visit(tree, False)
    return out


def layer_violations(source: str, module: str, is_package: bool = False) -> list[str]:
    problems = []
    own = _layer(module)
    for name, in_function, _ in dict.fromkeys(module_imports(ast.parse(source), module, is_package)):
        if in_function:
            problems.append(f"{module}: imports {name} inside a function")
        if name.startswith("cm2_habitat"):
            theirs = _layer(name)
            same_models = own == theirs == 0 and name.startswith("cm2_habitat.models")
            if theirs >= own and not same_models and name != module:
                problems.append(f"{module} (layer {own}) imports {name} (layer {theirs})")
    return problems


def test_imports_run_one_way_and_none_sits_in_a_function() -> None:
    problems = []
    for path in sorted(PACKAGE.rglob("*.py")):
        module = _module_name(path)
        problems += layer_violations(path.read_text(), module, path.name == "__init__.py")
    assert problems == []


def test_the_layer_check_can_fail() -> None:
    upward = "from cm2_habitat.trainer import CM2Trainer\n"
    assert layer_violations(upward, "cm2_habitat.policy") == [
        "cm2_habitat.policy (layer 5) imports cm2_habitat.trainer (layer 8)"
    ]
    with pytest.raises(KeyError, match=r"cm2_habitat\.newcomer has no layer"):
        layer_violations("", "cm2_habitat.newcomer")
    hidden = "def f():\n    from habitat_extensions.conventions import Action\n"
    assert layer_violations(hidden, "cm2_habitat.policy") == [
        "cm2_habitat.policy: imports habitat_extensions.conventions inside a function"
    ]


def _loaded_after_import(module: str) -> list[str]:
    code = f"import json, sys; import {module}; print(json.dumps(sorted(sys.modules)))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


FORBIDDEN = (
    "cm2_habitat.trainer",
    "cm2_habitat.training",
    "cm2_habitat.policy",
    "cm2_habitat.evaluation",
    "cm2_habitat.episodes",
    "cm2_habitat.envs",
    "cm2_habitat.data",
    "habitat",
    "habitat_baselines",
    "habitat_sim",
    "habitat_extensions.task.sensors",
    "habitat_extensions.embedded",
)


def _forbidden(loaded: list[str]) -> list[str]:
    return [m for m in loaded if any(m == f or m.startswith(f + ".") for f in FORBIDDEN)]


@pytest.mark.parametrize("module", ["cm2_habitat.models", "cm2_habitat.models.cm2"])
def test_models_import_without_trainer_policy_or_habitat(module: str) -> None:
    assert _forbidden(_loaded_after_import(module)) == []


def test_the_boundary_check_can_fail() -> None:
    leaked = _forbidden(_loaded_after_import("cm2_habitat.policy"))
    assert "cm2_habitat.policy" in leaked and "habitat" in leaked and "habitat_baselines" in leaked
