"""Subsets of an R2R-VLNCE split: episodes spread over its houses, written as a split of their own.

:func:`select_spread` picks one instruction per path, round-robin over the houses, so that a small subset covers
every house and a larger one contains the smaller; :func:`write_split_subset` writes the chosen episodes (and
their ``_gt`` entries) as ``<out>/<split>/<split>.json.gz``, which ``habitat.dataset.data_path`` reads like any
split.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Optional

from habitat_extensions.io import DatasetError, read_json_gz, write_json_gz


def select_spread(episodes: Sequence[dict[str, Any]], n: int) -> list[dict[str, Any]]:
    """``n`` episodes spread over scenes: one instruction per trajectory, round-robin over scenes (sorted ids),
    in episode-id order. ``n`` < 0: every episode. The pick depends only on the episodes."""
    if n < 0:
        return list(episodes)
    by_scene: dict[str, list[dict[str, Any]]] = defaultdict(list)
    seen_paths: set[Any] = set()
    for episode in sorted(episodes, key=lambda e: int(e["episode_id"])):
        if episode["trajectory_id"] in seen_paths:
            continue
        seen_paths.add(episode["trajectory_id"])
        by_scene[str(episode["scene_id"])].append(episode)
    out: list[dict[str, Any]] = []
    depth = 0
    while len(out) < n and any(depth < len(v) for v in by_scene.values()):
        for scene in sorted(by_scene):
            if depth < len(by_scene[scene]) and len(out) < n:
                out.append(by_scene[scene][depth])
        depth += 1
    return sorted(out, key=lambda e: int(e["episode_id"]))


def write_split_subset(
    data_path: str | Path,
    episode_ids: Iterable[Any],
    out_folder: str | Path,
    split: str,
    gt_path: Optional[str | Path] = None,
) -> Path:
    """The episodes ``episode_ids`` of the split file ``data_path`` (and of its ``gt_path``, if given) written
    as ``<out_folder>/<split>/<split>.json.gz`` (and ``<split>_gt.json.gz``), in the source's order; returns
    the data file. An id the source lacks raises :class:`DatasetError` naming it and the file."""
    wanted = {str(i) for i in episode_ids}
    data = read_json_gz(data_path)
    episodes = [e for e in data["episodes"] if str(e["episode_id"]) in wanted]
    missing = wanted - {str(e["episode_id"]) for e in episodes}
    if missing:
        raise DatasetError(f"no episodes {sorted(missing, key=str)[:10]} in this split", file=data_path)
    target = Path(out_folder) / split
    out = write_json_gz(target / f"{split}.json.gz", {**data, "episodes": episodes})
    if gt_path is not None:
        gt = read_json_gz(gt_path)
        lacking = wanted - set(gt)
        if lacking:
            raise DatasetError(f"no ground truth for episodes {sorted(lacking)[:10]}", file=gt_path)
        write_json_gz(target / f"{split}_gt.json.gz", {k: gt[k] for k in gt if k in wanted})
    return out
