"""Registers every Habitat piece of ``habitat_extensions`` (simulator, dataset, sensors, measures, configs).

Importing a module runs its ``@registry.register_*`` decorators and ConfigStore entries; calling
:func:`register_all` is idempotent. VectorEnv workers call it too (they do not inherit the parent's registry).
"""

from __future__ import annotations

import importlib

# Every module whose import registers something with habitat's registry or hydra's ConfigStore.
REGISTERING_MODULES: tuple[str, ...] = (
    "habitat_extensions.simulator",
    "habitat_extensions.datasets.r2r",
    "habitat_extensions.sensors",
    "habitat_extensions.measures",
    "habitat_extensions.configs",
)


def register_all() -> None:
    for name in REGISTERING_MODULES:
        importlib.import_module(name)
