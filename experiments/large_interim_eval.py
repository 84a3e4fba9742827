"""An interim look at a large-budget CM2-GT checkpoint while its training goes on: N val_unseen episodes spread
over the split's houses (from the large evaluation subset), at the 500-step budget, with the shuffled-instruction
control on the same episodes; then their numbers (:mod:`experiments.large_interim_summary`:
``results/large/interim_cm2_gt_<samples>k.json``).

    python -m experiments.large_interim_eval CHECKPOINT [N=60] [--controls]

``--controls`` also evaluates the instruction controls of :mod:`experiments.instruction_controls` on the same
episodes (five more rows) and writes ``results/large/controls_cm2_gt_<samples>k.json`` with the object-search
agent's rows and the per-episode successes of every row.

The large run's folder is ``$CM2_LARGE_WORK`` (default ``~/.cache/cm2-habitat/large``); the subset and the
evaluations go to its ``interim/`` (one ``eval_<checkpoint>_<kind>/`` folder and its ``.log`` per kind). Pause
the training meanwhile (``kill -STOP``) if both cores should go to the evaluation.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from experiments import instruction_controls, large_interim_subset, large_interim_summary

ROOT = Path(__file__).resolve().parents[1]
KINDS = ("subset", "subset_shuffled")  # the episodes, and the same episodes with other paths' instructions


def eval_folder(checkpoint: Path, kind: str, interim: Path) -> Path:
    """Where the evaluation of ``checkpoint`` on ``kind`` goes (the names the summary reads)."""
    return interim / f"eval_{checkpoint.name.removesuffix('.pth')}_{kind}"


def eval_command(checkpoint: Path, kind: str, large: Path, interim: Path) -> list[str]:
    """The ``habitat_baselines.run`` command that evaluates ``checkpoint`` on ``interim/<kind>``."""
    data, out = interim / kind, eval_folder(checkpoint, kind, interim)
    return [
        sys.executable, "-m", "habitat_baselines.run", "--config-name=cm2_gt",
        f"habitat.dataset.data_path='{data}/{{split}}/{{split}}.json.gz'",
        f"habitat.dataset.scenes_dir={large}/data/scene_datasets",
        f"habitat.task.measurements.ndtw.gt_path='{data}/{{split}}/{{split}}_gt.json.gz'",
        f"habitat.task.lab_sensors.gt_semantic_map.cache_dir={large}/data/gt_maps",
        f"habitat.task.lab_sensors.gt_occupancy_map.cache_dir={large}/data/gt_maps",
        "habitat.seed=0", "cm2.seed=0", "habitat_baselines.num_environments=2", "cm2.segmenter.input_downsample=2",
        "habitat_baselines.evaluate=True", f"habitat_baselines.eval_ckpt_path_dir={checkpoint}",
        "habitat_baselines.eval.split=val_unseen", "habitat_baselines.test_episode_count=-1",
        f"cm2.eval.output_dir={out}", f"habitat_baselines.tensorboard_dir={out}/tb",
        f"habitat_baselines.video_dir={out}/videos", "habitat.environment.max_episode_steps=500",
    ]  # fmt: skip


def eval_subset(large: Path) -> Path:
    """The large evaluation subset (the first ``work/eval_subset-*`` folder)."""
    folders = sorted(p for p in (large / "work").glob("eval_subset-*") if p.is_dir())
    if not folders:
        raise FileNotFoundError(
            f"no eval_subset-* folder under {large / 'work'}: make it with bash scripts/large_run.sh --only eval_subset"
        )
    return folders[0]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", type=Path)
    p.add_argument("episodes", type=int, nargs="?", default=60)
    p.add_argument(
        "--controls", action="store_true", help="also the instruction controls on the same episodes"
    )
    args = p.parse_args(argv)
    checkpoint = args.checkpoint.resolve()
    large, interim = large_interim_summary.LARGE, large_interim_summary.INTERIM
    large_interim_subset.main(eval_subset(large), interim, args.episodes)
    kinds = KINDS
    if args.controls:
        split = "val_unseen"
        instruction_controls.write_controls(
            str(interim / "subset" / "{split}" / "{split}.json.gz"),
            str(interim / "subset" / "{split}" / "{split}_gt.json.gz"),
            large / "data" / "scene_datasets",
            split,
            interim,
            pool_path=str(
                large_interim_summary.split_file(large)
            ),  # other paths of each house: the whole split
        )
        kinds = (*KINDS, *instruction_controls.KINDS)
    for kind in kinds:
        folder = eval_folder(checkpoint, kind, interim)
        log = folder.parent / f"{folder.name}.log"
        with open(log, "w") as f:
            done = subprocess.run(
                eval_command(checkpoint, kind, large, interim), cwd=ROOT, stdout=f, stderr=subprocess.STDOUT
            )
        if done.returncode != 0:
            print(f"error: the {kind} evaluation failed (exit {done.returncode}); see {log}", file=sys.stderr)
            return done.returncode
    large_interim_summary.main(checkpoint)
    if args.controls:
        large_interim_summary.controls(checkpoint)
    return 0


if __name__ == "__main__":
    sys.exit(main())
