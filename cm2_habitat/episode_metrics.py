"""The navigation metrics of an episode and their aggregate: the one table the CM2 evaluation and the experiments'
baselines and reports share.

A reported name (TL, NE, ...) is read from the first of its measure uuids present in an episode's info: the
baselines' guarded ``navigation_error`` / ``safe_spl`` or habitat's ``distance_to_goal`` / ``spl`` (equal whenever
finite: goals are reachable, d0 >= 3 m).
"""

from __future__ import annotations

import math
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


def finite_mean(values: Sequence[float]) -> float:
    """Mean of the finite values, summed in order (NaN when there are none)."""
    good = [float(v) for v in values if math.isfinite(float(v))]
    return sum(good) / len(good) if good else float("nan")


def aggregate(
    episodes: Sequence[Mapping[str, Any]],
    names: Sequence[str] = tuple(EPISODE_KEYS),
    keep_absent: bool = False,
    count_nonfinite: bool = True,
) -> dict[str, Any]:
    """``num_episodes`` and the mean of each metric of ``names`` over the episodes that carry it (NaN / inf
    values are left out of the mean). A name no episode carries is omitted, or NaN with ``keep_absent`` (the
    experiments' tables); with ``count_nonfinite``, ``<name>_nonfinite_episodes`` counts the left-out values."""
    stats: dict[str, Any] = {"num_episodes": len(episodes)}
    for name in names:
        values = [episode_value(e, name) for e in episodes if any(k in e for k in EPISODE_KEYS[name])]
        if not values and not keep_absent:
            continue
        stats[name] = finite_mean(values)
        nonfinite = sum(not math.isfinite(v) for v in values)
        if count_nonfinite and nonfinite:
            stats[f"{name}_nonfinite_episodes"] = nonfinite
    return stats


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of ``k`` successes in ``n`` trials."""
    if n <= 0:
        raise ValueError(f"wilson: no trials (n={n})")
    p, d = k / n, 1 + z * z / n
    centre, half = (p + z * z / (2 * n)) / d, z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, centre - half), min(1.0, centre + half)


__all__ = [
    "EPISODE_KEYS",
    "NAV_METRICS",
    "aggregate",
    "episode_value",
    "finite_mean",
    "scalar_metrics",
    "wilson",
]
