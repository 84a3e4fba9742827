"""Check an R2R-VLNCE split (the embedded one or the real R2R_VLNCE_v1-3) and report every problem.

Usage::

    python -m habitat_extensions.embedded.datasets.validate \\
        --data-path 'data/datasets/R2R_VLNCE_v1-3_embedded/{split}/{split}.json.gz' \\
        --scenes-dir data/scene_datasets --split val_seen [--split val_unseen ...]

The checks are :mod:`habitat_extensions.task.dataset_checks` (each problem names the file and the episode
id) plus the embedded world's navigability checks: this module imports :mod:`habitat_extensions.embedded.scenes`,
which registers the house pathfinders. Start, goal and reference nodes are checked where the scene is
an embedded house (its ``.json`` beside the ``.glb``); a real MP3D scene has no navmesh here (no habitat-sim),
so only its file is checked. The ``_gt`` file is checked when present.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from typing import Optional

import habitat_extensions.embedded.scenes  # noqa: F401  (registers the embedded houses' pathfinders)
from habitat_extensions.io import DatasetError, read_json_gz
from habitat_extensions.task.dataset_checks import (
    Problem,
    check_gt_file,
    check_split_data,
    dataset_scene_path,
)

__all__ = ["Problem", "dataset_scene_path", "main", "validate_dataset"]


def validate_dataset(
    data_path_pattern: str, scenes_dir: str, split: str, check_gt: bool = True
) -> list[Problem]:
    """Every problem found in one split (empty list: the split is fine)."""
    file = data_path_pattern.format(split=split)
    try:
        data = read_json_gz(file)
    except DatasetError as err:
        return [Problem(file, None, str(err).split(": ", 1)[-1])]
    problems = check_split_data(data, file, scenes_dir)
    gt_file = file.replace(".json.gz", "_gt.json.gz")
    if check_gt and gt_file != file and os.path.isfile(gt_file) and isinstance(data, dict):
        check_gt_file(gt_file, data.get("episodes") or [], problems)
    return problems


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m habitat_extensions.embedded.datasets.validate", description=__doc__.split("\n")[0]
    )
    p.add_argument("--data-path", required=True, help="pattern with {split}, as habitat.dataset.data_path")
    p.add_argument("--scenes-dir", required=True, help="as habitat.dataset.scenes_dir")
    p.add_argument("--split", action="append", required=True, help="repeatable")
    p.add_argument("--no-gt", action="store_true", help="skip the {split}_gt.json.gz checks")
    p.add_argument("--max-report", type=int, default=50, help="problems printed per split")
    args = p.parse_args(argv)
    total = 0
    for split in args.split:
        problems = validate_dataset(args.data_path, args.scenes_dir, split, check_gt=not args.no_gt)
        total += len(problems)
        status = "ok" if not problems else f"{len(problems)} problem(s)"
        print(f"{split}: {status}")
        for prob in problems[: args.max_report]:
            print(f"  {prob}")
        if len(problems) > args.max_report:
            print(f"  ... {len(problems) - args.max_report} more")
    return 1 if total else 0


if __name__ == "__main__":
    sys.exit(main())
