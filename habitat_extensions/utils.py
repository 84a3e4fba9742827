"""Small helpers shared across the project: config access and atomic file writes."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Union

PathLike = Union[str, os.PathLike]


def config_get(config: Any, key: str, default: Any) -> Any:
    """``config[key]`` or ``default``: an OmegaConf / dict config (``.get``) or a plain object (attribute)."""
    return config.get(key, default) if hasattr(config, "get") else getattr(config, key, default)


@contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` in one ``os.replace``.

    A reader, or a killed writer, never sees a partial file: the name appears only once the bytes are on disk.
    On an exception the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.{os.getpid()}")
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_bytes(path: PathLike, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: PathLike, obj: Any, **dumps_kwargs: Any) -> Path:
    dumps_kwargs.setdefault("indent", 1)
    return atomic_write_text(path, json.dumps(obj, **dumps_kwargs) + "\n")


__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_json", "atomic_write_text", "config_get"]
