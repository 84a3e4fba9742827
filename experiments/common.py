"""Small shared helpers: atomic file writes, config hashing, metric names."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

# The metric table and its means are cm2_habitat's (one table for the CM2 evaluation, the baselines, the report).
from cm2_habitat.episode_metrics import NAV_METRICS
from habitat_extensions.utils import atomic_write_bytes, atomic_write_text

__all__ = ["NAV_METRICS", "atomic_write_bytes", "atomic_write_json", "atomic_write_text"]

# Metrics reported in percent (stored as fractions in [0, 1]).
PERCENT_METRICS: frozenset[str] = frozenset({"OS", "SR", "SPL", "nDTW", "SDTW", "IoU", "F1", "PCW"})


def _json_default(value: Any) -> Any:
    if hasattr(value, "item"):  # numpy scalars
        return value.item()
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def atomic_write_json(path: Path | str, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=True, default=_json_default) + "\n")


def dataset_sha256(dataset_dir: Path) -> str | None:
    """sha256 of a generated dataset's manifest and the split files it lists (None before it exists). Config
    hashes name the generation parameters, not what a generator made of them: a world generated again by another
    generator version has other episodes under the same parameters."""
    manifest = dataset_dir / "manifest.json"
    if not manifest.is_file():
        return None
    digest = hashlib.sha256(manifest.read_bytes())
    for name in json.loads(manifest.read_text()).get("files", []):
        path = dataset_dir / name
        digest.update(name.encode() + b"\0" + (path.read_bytes() if path.is_file() else b""))
    return digest.hexdigest()


def config_hash(config: dict[str, Any]) -> str:
    """A short stable hash of a JSON-able config (key order does not matter)."""
    blob = json.dumps(config, sort_keys=True, default=_json_default).encode()
    return hashlib.sha256(blob).hexdigest()[:16]
