"""The cached results of one budget and the navigation cells read from them."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Optional

from experiments.common import NAV_METRICS
from experiments.reporting.cells import fmt


class Results:
    """The cached results of one budget, read from ``<out>/runs/<budget>/*.json``."""

    def __init__(self, runs: dict[str, dict[str, Any]], labels: Optional[dict[str, str]] = None) -> None:
        self.runs = runs
        self.labels = labels or {}

    @classmethod
    def load(
        cls,
        folder: Path,
        valid_hashes: Optional[dict[str, str]] = None,
        labels: Optional[dict[str, str]] = None,
        data_sha256: Optional[str] = None,
    ) -> Results:
        """Every ``*.json`` in ``folder``; with ``valid_hashes``, a result whose hash differs counts as stale, and
        with ``data_sha256`` one that recorded another dataset's."""
        runs: dict[str, dict[str, Any]] = {}
        for path in sorted(folder.glob("*.json")):
            try:
                r = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                continue
            name = r.get("name", path.stem)
            if (
                valid_hashes is not None
                and name in valid_hashes
                and r.get("config_hash") != valid_hashes[name]
            ):
                r = {**r, "status": "stale"}
            recorded = r.get("data_sha256")
            if data_sha256 is not None and recorded is not None and recorded != data_sha256:
                r = {**r, "status": "stale"}
            runs[name] = r
        return cls(runs, labels)

    def ok(self, name: str) -> Optional[dict[str, Any]]:
        r = self.runs.get(name)
        return r if r is not None and r.get("status") == "ok" else None

    def status(self, name: str) -> str:
        r = self.runs.get(name)
        return "not run" if r is None else str(r.get("status", "?"))

    def subset_ids(self, split: str) -> Optional[list[str]]:
        sub = self.ok("eval_subset")
        if sub is None:
            return None
        return [str(i) for i in sub["splits"].get(split, {}).get("episode_ids", [])] or None

    def nav(self, name: str, split: str, on_subset: bool = True) -> Optional[dict[str, Any]]:
        """Aggregate metrics of a baseline or a CM2 evaluation on ``split`` (baselines: on the evaluation
        subset's episodes when ``on_subset`` and the subset exists); a row cut off or failed after some of its
        splits (status ``partial`` or ``failed``) has those."""
        from experiments.baselines import aggregate

        r = self.runs.get(name)
        if (
            r is None
            or r.get("status") not in ("ok", "partial", "failed")
            or split not in r.get("splits", {})
        ):
            return None
        s = r["splits"][split]
        if r.get("kind") == "baseline" and s.get("episodes"):
            ids = self.subset_ids(split) if on_subset else None
            return aggregate(s["episodes"], ids)
        return s["aggregate"]

    def label(self, name: str) -> str:
        r = self.runs.get(name) or {}
        return self.labels.get(name) or r.get("label") or name


def nav_cells(
    results: Results, name: str, split: str, metrics: Sequence[str] = NAV_METRICS, on_subset: bool = True
) -> list[str]:
    agg = results.nav(name, split, on_subset)
    if agg is None:
        st = results.status(name)
        return [("failed" if st == "failed" else "–")] * len(metrics)
    return [fmt(m, agg.get(m)) for m in metrics]


def episodes_cell(results: Results, name: str, split: str, on_subset: bool = True) -> str:
    agg = results.nav(name, split, on_subset)
    return str(agg.get("num_episodes", "–")) if agg else "–"
