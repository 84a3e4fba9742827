"""Registers every Habitat piece of ``habitat_extensions`` (simulator, dataset, sensors, measures, configs).

The top of the package: it imports both sub-packages, :mod:`habitat_extensions.embedded` (its simulator, whose
scenes module also registers the embedded houses' pathfinders with the dataset checks) and
:mod:`habitat_extensions.task`.

Importing a module runs its ``@registry.register_*`` decorators and ConfigStore entries; calling
:func:`register_all` is idempotent. VectorEnv workers call it too (they do not inherit the parent's registry).
"""

from __future__ import annotations

import importlib

# Every module whose import registers something with habitat's registry or hydra's ConfigStore.
REGISTERING_MODULES: tuple[str, ...] = (
    "habitat_extensions.embedded.simulator",
    "habitat_extensions.task.dataset",
    "habitat_extensions.task.sensors",
    "habitat_extensions.task.measures",
    "habitat_extensions.task.configs",
)


def register_all() -> None:
    for name in REGISTERING_MODULES:
        importlib.import_module(name)
