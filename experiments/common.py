"""Small shared helpers: atomic file writes, config hashing, metric names."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

from habitat_extensions.utils import atomic_write_bytes, atomic_write_text

__all__ = ["atomic_write_bytes", "atomic_write_json", "atomic_write_text"]

# Reported metric -> what it means; the order of the paper's Table 1 plus VLN-CE's nDTW / SDTW.
NAV_METRICS: tuple[str, ...] = ("TL", "NE", "OS", "SR", "SPL", "nDTW", "SDTW")
# Metrics reported in percent (stored as fractions in [0, 1]).
PERCENT_METRICS: frozenset[str] = frozenset({"OS", "SR", "SPL", "nDTW", "SDTW", "IoU", "F1", "PCW"})
# Reported metric -> per-episode key of habitat's / habitat_extensions' measures.
# The first key present is used: the baselines have the guarded ``navigation_error`` / ``safe_spl``, the CM2
# evaluation habitat's ``distance_to_goal`` / ``spl`` (equal whenever finite: goals are reachable, d0 >= 3 m).
EPISODE_KEYS: dict[str, tuple[str, ...]] = {
    "TL": ("path_length",),
    "NE": ("navigation_error", "distance_to_goal"),
    "OS": ("oracle_success",),
    "SR": ("success",),
    "SPL": ("safe_spl", "spl"),
    "nDTW": ("ndtw",),
    "SDTW": ("sdtw",),
}


def episode_value(metrics: dict[str, float], name: str) -> float:
    """Metric ``name`` (TL, NE, ...) of one episode's measures; NaN when absent."""
    for key in EPISODE_KEYS[name]:
        if key in metrics:
            return float(metrics[key])
    return float("nan")


def _json_default(value: Any) -> Any:
    if hasattr(value, "item"):  # numpy scalars
        return value.item()
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def atomic_write_json(path: Path | str, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=True, default=_json_default) + "\n")


def config_hash(config: dict[str, Any]) -> str:
    """A short stable hash of a JSON-able config (key order does not matter)."""
    blob = json.dumps(config, sort_keys=True, default=_json_default).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def finite_mean(values: list[float]) -> float:
    """Mean of the finite values (NaN when there are none)."""
    good = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return sum(good) / len(good) if good else float("nan")
