"""How each navigation row's episodes end, read from its per-episode records: a success; a stop after the agent had
come within the success radius (the stop decision failed, not the path); a stop that never came that close (the
path failed); or the step budget run out. SR alone does not say which part of the method to look at."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from experiments.reporting.cells import SPLIT_TITLES, md_table
from experiments.reporting.results import Results

ENDINGS: dict[str, str] = {
    "success": "success",
    "passed_goal": "stopped elsewhere after coming within 3 m",
    "never_near": "stopped, never within 3 m",
    "out_of_steps": "out of steps",
}


def ending(metrics: Mapping[str, float], max_steps: int) -> str:
    """The :data:`ENDINGS` key of one episode's final measures."""
    if metrics.get("success", 0.0) > 0:
        return "success"
    if metrics.get("steps_taken", 0.0) >= max_steps:
        return "out_of_steps"
    return "passed_goal" if metrics.get("oracle_success", 0.0) > 0 else "never_near"


def count_endings(episodes: Iterable[Mapping[str, Any]], max_steps: int) -> dict[str, int]:
    """:data:`ENDINGS` key -> episodes that ended so (every key, zeros included)."""
    counts = dict.fromkeys(ENDINGS, 0)
    for episode in episodes:
        counts[ending(episode["metrics"], max_steps)] += 1
    return counts


def endings_section(results: Results, max_steps: int) -> list[str]:
    """A table of every CM2 navigation row's endings per split (empty before any row has records)."""
    body = []
    for name, run in results.runs.items():
        if run.get("kind") != "nav_eval" or run.get("status") not in ("ok", "partial", "failed"):
            continue
        for split in ("val_seen", "val_unseen"):
            episodes = run.get("splits", {}).get(split, {}).get("episodes")
            if not episodes:
                continue
            counts, n = count_endings(episodes, max_steps), len(episodes)
            cells = [f"{counts[k]} ({100 * counts[k] / n:.1f} %)" for k in ENDINGS]
            body.append([results.label(name), SPLIT_TITLES[split], str(n), *cells])
    if not body:
        return []
    return [
        "## How the episodes end",
        "",
        "Each CM2 row's episodes by how they ended: success (stopped within 3 m of the goal), stopped elsewhere "
        "after having come within 3 m (the path found the goal, the stop rule did not take it), stopped without "
        f"ever coming within 3 m, or still moving at the {max_steps}-step budget.",
        "",
        md_table(["Row", "split", "episodes", *ENDINGS.values()], body),
        "",
    ]
