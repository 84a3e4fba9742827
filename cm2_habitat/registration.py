"""Registers CM2's trainers and policies with habitat-baselines, after the Habitat extensions."""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from habitat_extensions.registration import register_all as register_habitat_extensions

REGISTERING_MODULES: tuple[str, ...] = (
    "cm2_habitat.configs",
    "cm2_habitat.sensors",
    "cm2_habitat.trainer",
    "cm2_habitat.policy",
)


def config_dir() -> Path:
    """The yaml configs shipped with the source tree (``config/`` beside the packages)."""
    path = Path(__file__).resolve().parent.parent / "config"
    if not path.is_dir():
        raise FileNotFoundError(
            f"cm2-habitat's config directory {path} is missing: install the project from its source tree "
            "(pip install -e .)"
        )
    return path


def register_all() -> None:
    register_habitat_extensions()
    for name in REGISTERING_MODULES:
        importlib.import_module(name)


def compose_config(name: str, overrides: list[str] | tuple[str, ...] = ()) -> Any:
    """A yaml of ``config/`` composed as ``habitat_baselines.run`` would (registrations, then habitat's patch)."""
    from habitat.config.default import patch_config
    from hydra import compose, initialize_config_dir

    register_all()
    with initialize_config_dir(config_dir=str(config_dir()), version_base=None):
        return patch_config(compose(name, overrides=list(overrides)))
