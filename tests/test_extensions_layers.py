"""habitat_extensions' imports run one way: shared facts <- ``task`` <- ``embedded`` <- ``registration``.

Read from the source (ast), as ``tests/test_cm2_layers.py`` reads ``cm2_habitat``: every project import goes to
a module of the same or a lower tier and never to ``cm2_habitat``; the modules' import graph (``TYPE_CHECKING``
imports included: a type-only import still ties two modules together) has no cycle; and no project import sits
inside a function except those in ``LAZY`` (at most 3, each with a comment on its line saying why). Every check
is also run on a module that must fail it.
"""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import pytest
from test_cm2_layers import module_imports

PACKAGE = Path(__file__).resolve().parents[1] / "habitat_extensions"

# The shared facts: each module by name, so that a new top-level module has to be placed here.
SHARED = (
    "habitat_extensions",
    "habitat_extensions.compat",
    "habitat_extensions.conventions",
    "habitat_extensions.dlopen_flags",
    "habitat_extensions.io",
    "habitat_extensions.semantics",
    "habitat_extensions.text",
    "habitat_extensions.utils",
)
# Sub-package (or module) -> tier; a module imports only modules of its own tier or a lower one.
TIERS: dict[str, int] = {
    **dict.fromkeys(SHARED, 0),
    "habitat_extensions.task": 1,
    "habitat_extensions.embedded": 2,
    "habitat_extensions.registration": 3,
}
# (module, imported module) -> why that import waits for the function that needs it. At most 3.
LAZY: dict[tuple[str, str], str] = {}


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _tier(module: str) -> int:
    if module in TIERS:
        return TIERS[module]
    for name in ("habitat_extensions.task", "habitat_extensions.embedded"):
        if module.startswith(name + "."):
            return TIERS[name]
    raise KeyError(f"{module} has no tier in tests/test_extensions_layers.py: add it to SHARED")


def layer_violations(source: str, module: str, is_package: bool = False) -> tuple[list[str], list[str]]:
    """(problems, the project modules it imports at module level) of one module's source."""
    problems, edges = [], []
    lines = source.splitlines()
    own = _tier(module)
    for name, in_function, line in dict.fromkeys(module_imports(ast.parse(source), module, is_package)):
        if name.startswith("cm2_habitat"):
            problems.append(f"{module} imports {name}: habitat_extensions never imports cm2_habitat")
            continue
        if in_function and not ((module, name) in LAZY and "#" in lines[line - 1]):
            problems.append(f"{module}: imports {name} inside a function")
        if _tier(name) > own:
            problems.append(f"{module} (tier {own}) imports {name} (tier {_tier(name)})")
        if not in_function and name != module:
            edges.append(name)
    return problems, edges


def import_cycle(graph: dict[str, list[str]]) -> list[str]:
    """A cycle of the import graph (module -> the modules it imports), or [] when there is none."""
    try:
        graphlib.TopologicalSorter(graph).prepare()
    except graphlib.CycleError as err:
        return list(err.args[1])
    return []


def test_imports_run_one_way_without_a_cycle_and_none_sits_in_a_function() -> None:
    problems, graph = [], {}
    for path in sorted(PACKAGE.rglob("*.py")):
        module = _module_name(path)
        found, graph[module] = layer_violations(path.read_text(), module, path.name == "__init__.py")
        problems += found
    assert problems == []
    assert import_cycle(graph) == []
    assert len(LAZY) <= 3
    # The walk saw the tiers' edges (so an empty walk cannot pass).
    assert "habitat_extensions.task.follower" in graph["habitat_extensions.embedded.simulator"]
    assert "habitat_extensions.conventions" in graph["habitat_extensions.task.sensors"]


def test_the_layer_checks_can_fail(monkeypatch: pytest.MonkeyPatch) -> None:
    upward = "from habitat_extensions.embedded.simulator import EmbeddedSimulator\n"
    assert layer_violations(upward, "habitat_extensions.task.sensors")[0] == [
        "habitat_extensions.task.sensors (tier 1) imports habitat_extensions.embedded.simulator (tier 2)"
    ]
    into_cm2 = "import cm2_habitat.policy\n"
    assert layer_violations(into_cm2, "habitat_extensions.utils")[0] == [
        "habitat_extensions.utils imports cm2_habitat.policy: habitat_extensions never imports cm2_habitat"
    ]
    hidden = (
        "def f():\n    from habitat_extensions.embedded.datasets import _world  # a comment is not enough\n"
    )
    problems, edges = layer_violations(hidden, "habitat_extensions.embedded.datasets.generate")
    assert problems == [
        "habitat_extensions.embedded.datasets.generate: imports habitat_extensions.embedded.datasets._world "
        "inside a function"
    ]
    assert edges == []
    # A lazy import in LAZY passes only with its comment.
    monkeypatch.setitem(
        LAZY,
        ("habitat_extensions.embedded.datasets.generate", "habitat_extensions.embedded.datasets._world"),
        "why",
    )
    assert layer_violations(hidden, "habitat_extensions.embedded.datasets.generate")[0] == []
    assert (
        layer_violations(hidden.split("  #")[0] + "\n", "habitat_extensions.embedded.datasets.generate")[0]
        == problems
    )
    with pytest.raises(KeyError, match=r"habitat_extensions\.newcomer has no tier"):
        layer_violations("", "habitat_extensions.newcomer")
    # Two modules of one tier that import each other (type-only or not) make a cycle.
    model = "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from habitat_extensions.embedded.worlds import navigation\n"
    _, model_edges = layer_violations(model, "habitat_extensions.embedded.worlds.model")
    assert model_edges == ["habitat_extensions.embedded.worlds.navigation"]
    graph = {
        "habitat_extensions.embedded.worlds.model": model_edges,
        "habitat_extensions.embedded.worlds.navigation": ["habitat_extensions.embedded.worlds.model"],
    }
    assert sorted(set(import_cycle(graph))) == sorted(graph)
    assert import_cycle({**graph, "habitat_extensions.embedded.worlds.navigation": []}) == []
