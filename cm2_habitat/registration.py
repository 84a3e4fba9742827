"""Registers CM2's trainers and policies with habitat-baselines, after the Habitat extensions."""

from __future__ import annotations

import importlib
from pathlib import Path

from habitat_extensions.registration import register_all as register_habitat_extensions

REGISTERING_MODULES: tuple[str, ...] = (
    "cm2_habitat.configs",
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
