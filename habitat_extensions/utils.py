"""Small helpers shared by the sensors, measures and mapping code."""

from __future__ import annotations

from typing import Any


def config_get(config: Any, key: str, default: Any) -> Any:
    """``config[key]`` or ``default``: an OmegaConf / dict config (``.get``) or a plain object (attribute)."""
    return config.get(key, default) if hasattr(config, "get") else getattr(config, key, default)


__all__ = ["config_get"]
