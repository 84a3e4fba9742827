"""The noise model of the expectation checks: binomial standard errors of rate metrics."""

from __future__ import annotations

import math
from typing import Optional

from experiments.reporting.results import Results


def binomial_se(p: float, n: int) -> float:
    """Standard error of a rate ``p`` over ``n`` episodes (floored so that 0 and 1 keep a little noise)."""
    return math.sqrt(max(p * (1 - p), 1e-12) / max(n, 1))


def compare(results: Results, a: str, b: str, metric: str, split: str) -> Optional[tuple[float, float]]:
    """(a - b, 2 x standard error of the difference) of a rate metric; None when either is missing."""
    x, y = results.nav(a, split), results.nav(b, split)
    if x is None or y is None or not all(math.isfinite(v.get(metric, math.nan)) for v in (x, y)):
        return None
    diff = float(x[metric]) - float(y[metric])
    noise = 2 * math.sqrt(
        binomial_se(x[metric], x["num_episodes"]) ** 2 + binomial_se(y[metric], y["num_episodes"]) ** 2
    )
    return diff, noise
