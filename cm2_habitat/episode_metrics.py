"""The navigation metrics of an episode and their aggregate: the one table the CM2 evaluation and the experiments'
baselines and reports share.

A reported name (TL, NE, ...) is read from the first of its measure uuids present in an episode's info: the
baselines' guarded ``navigation_error`` / ``safe_spl`` or habitat's ``distance_to_goal`` / ``spl`` (equal whenever
finite: goals are reachable, d0 >= 3 m).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

# Reported name -> the per-episode measure uuids that carry it, in order of preference.
EPISODE_KEYS: dict[str, tuple[str, ...]] = {
    "TL": ("path_length",),
    "NE": ("navigation_error", "distance_to_goal"),
    "OS": ("oracle_success",),
    "SR": ("success",),
    "SPL": ("safe_spl", "spl"),
    "nDTW": ("ndtw",),
    "SDTW": ("sdtw",),
    "PCW": ("pcw",),
    "steps": ("steps_taken",),
    "oracle_NE": ("oracle_navigation_error",),
}
# The paper's Table 1 order plus VLN-CE's nDTW / SDTW.
NAV_METRICS: tuple[str, ...] = ("TL", "NE", "OS", "SR", "SPL", "nDTW", "SDTW")


def episode_value(metrics: Mapping[str, Any], name: str) -> float:
    """Metric ``name`` (TL, NE, ...) of one episode's measures; NaN when absent."""
    for key in EPISODE_KEYS[name]:
        if key in metrics:
            return float(metrics[key])
    return float("nan")


def scalar_metrics(info: Mapping[str, Any]) -> dict[str, float]:
    """The scalar entries of a step's info (habitat's measures), as floats."""
    return {
        k: float(v) for k, v in info.items() if isinstance(v, (int, float, np.floating, np.integer, bool))
    }


def aggregate(
    episodes: Sequence[Mapping[str, Any]],
    names: Sequence[str] = tuple(EPISODE_KEYS),
    keep_absent: bool = False,
) -> dict[str, Any]:
    """Means of the per-episode metrics ``names`` (NaN / inf values are excluded and counted as
    ``<name>_nonfinite_episodes``, never averaged in). A name no episode carries is left out, or NaN with
    ``keep_absent``."""
    stats: dict[str, Any] = {"num_episodes": len(episodes)}
    for name in names:
        values = np.array([episode_value(e, name) for e in episodes], dtype=np.float64)
        present = np.array([any(k in e for k in EPISODE_KEYS[name]) for e in episodes], dtype=bool)
        values = values[present] if present.size else values
        if values.size == 0:
            if keep_absent:
                stats[name] = float("nan")
            continue
        finite = np.isfinite(values)
        stats[name] = float(values[finite].mean()) if finite.any() else float("nan")
        if (~finite).any():
            stats[f"{name}_nonfinite_episodes"] = int((~finite).sum())
    return stats


__all__ = ["EPISODE_KEYS", "NAV_METRICS", "aggregate", "episode_value", "scalar_metrics"]
