"""Intervals and tests for success rates of rows evaluated on the same episodes.

Rows of one evaluation share their episodes, and episodes share paths (three wordings of one path) and houses,
so a success is not an independent draw: :func:`cluster_bootstrap_difference` resamples clusters (paths, by
default) rather than episodes, and :func:`mcnemar_exact` uses only the pairs where two rows disagree.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping, Sequence

import numpy as np

from cm2_habitat.episode_metrics import wilson


def mcnemar_exact(a: Mapping[str, bool], b: Mapping[str, bool]) -> dict[str, float]:
    """McNemar's exact test of two rows' successes on the episodes both hold (two-sided binomial on the
    discordant pairs). Returns ``a_only``, ``b_only`` (episodes only that row solved) and ``p``."""
    shared = sorted(set(a) & set(b))
    if not shared:
        raise ValueError("mcnemar_exact: the rows share no episode")
    a_only = sum(1 for e in shared if a[e] and not b[e])
    b_only = sum(1 for e in shared if b[e] and not a[e])
    n = a_only + b_only
    if n == 0:
        return {"a_only": 0, "b_only": 0, "p": 1.0, "episodes": len(shared)}
    k = min(a_only, b_only)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return {"a_only": a_only, "b_only": b_only, "p": min(1.0, 2.0 * tail), "episodes": len(shared)}


def cluster_bootstrap_difference(
    a: Mapping[str, bool],
    b: Mapping[str, bool],
    cluster_of: Mapping[str, str],
    resamples: int = 10000,
    seed: int = 0,
) -> dict[str, float]:
    """SR(a) - SR(b) on their shared episodes with a 95 % percentile interval from resampling whole clusters
    (``cluster_of``: episode id -> path or house id) with replacement, the pairing kept inside each cluster."""
    shared = sorted(set(a) & set(b))
    if not shared:
        raise ValueError("cluster_bootstrap_difference: the rows share no episode")
    missing = [e for e in shared if e not in cluster_of]
    if missing:
        raise KeyError(f"cluster_bootstrap_difference: no cluster for episodes {missing[:5]}")
    members: dict[str, list[str]] = defaultdict(list)
    for e in shared:
        members[str(cluster_of[e])].append(e)
    clusters = sorted(members)
    # Per cluster: episodes, and the sum of a - b over them; a resample adds them up.
    sizes = np.array([len(members[c]) for c in clusters], dtype=np.float64)
    diffs = np.array([sum(int(a[e]) - int(b[e]) for e in members[c]) for c in clusters], dtype=np.float64)
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, len(clusters), size=(resamples, len(clusters)))
    boot = diffs[draws].sum(axis=1) / sizes[draws].sum(axis=1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return {
        "difference": float(diffs.sum() / sizes.sum()),
        "ci95": [float(lo), float(hi)],
        "clusters": len(clusters),
        "episodes": len(shared),
    }


def success_row(successes: Mapping[str, bool]) -> dict[str, float]:
    """SR of one row with its Wilson interval."""
    n = len(successes)
    k = sum(bool(v) for v in successes.values())
    return {
        "episodes": n,
        "successes": k,
        "success": k / n if n else float("nan"),
        "SR_95ci": list(wilson(k, n)),
    }


def split_rows(successes: Mapping[str, bool], groups: Mapping[str, str]) -> dict[str, dict[str, float]]:
    """:func:`success_row` per group (``groups``: episode id -> group name, e.g. house or uniqueness)."""
    by: dict[str, dict[str, bool]] = defaultdict(dict)
    for e, s in successes.items():
        if e in groups:
            by[str(groups[e])][e] = s
    return {g: success_row(v) for g, v in sorted(by.items())}


def as_bool_records(records: Sequence[Mapping]) -> dict[str, bool]:
    """episode id -> success from per-episode records ``{"episode_id": ..., "success": ...}``."""
    return {str(r["episode_id"]): bool(round(float(r["success"]))) for r in records}
