"""Report cells and markdown tables: metric values, the paper's values, split titles."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Optional

from experiments.common import PERCENT_METRICS
from experiments.reporting.paper import PAPER_METRICS

SPLIT_TITLES = {"val_seen": "Val-Seen", "val_unseen": "Val-Unseen"}


def fmt(name: str, value: Any) -> str:
    """A metric cell: TL / NE in metres with 2 decimals, rates in percent with 1 decimal, '–' when missing."""
    if value is None or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
        return "–"
    if name in PERCENT_METRICS:
        return f"{100.0 * float(value):.1f}"
    return f"{float(value):.2f}"


def fmt_paper(values: Optional[Sequence[float]], metrics: Sequence[str] = PAPER_METRICS) -> list[str]:
    """Paper cells (already in percent) for ``metrics``; nDTW / SDTW were not reported."""
    if values is None:
        return ["–"] * len(metrics)
    lookup = dict(zip(PAPER_METRICS, values))
    return [
        ("–" if m not in lookup else (f"{lookup[m]:.2f}" if m in ("TL", "NE") else f"{lookup[m]:.1f}"))
        for m in metrics
    ]


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]], align_first_left: bool = True) -> str:
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join([":---" if align_first_left and i == 0 else "---:" for i in range(len(header))]) + "|",
    ]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)
