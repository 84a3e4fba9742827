"""What CM2's projection rule (``cm2.model.projection``) changes in map prediction: the same short CM2 training
on a store collected under each rule, scored on the same val_unseen samples collected under that rule.

    python -m experiments.projection_choice [--train-episodes 40] [--val-episodes 8] [--updates 200]

It reads the large world and the large budget's segmenter (``work/segmenter-*``, made by
``bash scripts/large_run.sh --only segmenter``). Per rule (``plugin``, ``authors``), in
``interim/projection_choice/<rule>/``: a store of ``--train-episodes`` train episodes spread over the houses and
one of ``--val-episodes`` val_unseen episodes spread over theirs (the same episodes under both rules, the
segmenter's chi_hat), then one ``cpu_small`` CM2 training of ``--updates`` updates (batch 8, the same seed) with
``--checkpoints`` checkpoints (run again with more ``--updates`` and checkpoints at the same interval, it trains on
from the last one). Every checkpoint is scored on that rule's val_unseen store: semantic IoU / F1 over
the 27 classes and the occupancy IoU (``experiments.cm2_runs.map_metrics``), with the observed-cell fraction of
the inputs. The table goes to ``results/large/projection_choice.json`` (written atomically) and to stdout. A
stage that is complete is not run again, so a stopped run resumes. Run it on a core of its own
(``OMP_NUM_THREADS=1``): its times are one thread's.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

import numpy as np

from experiments import large_interim_summary
from experiments.cm2_runs import map_metrics, run_stage
from experiments.segmenter_choice import data_overrides, segmenter_folder
from habitat_extensions.utils import atomic_write_json

ROOT = Path(__file__).resolve().parents[1]
RULES = ("plugin", "authors")
MODEL_PRESET = "cpu_small"  # the large budget's CM2 network
BATCH_SIZE = 8
OUT = ROOT / "results" / "large" / "projection_choice.json"


def collect(large: Path, rule: str, split: str, episodes: int, store: Path, segmenter: Path) -> float:
    """A CM2 store of ``episodes`` ``split`` episodes spread over the houses, under ``rule``; its wall time (s)."""
    overrides = {
        **data_overrides(large),
        "cm2.stage": "collect",
        "cm2.model.preset": MODEL_PRESET,
        "cm2.model.projection": rule,
        "cm2.data.split": split,
        "cm2.data.num_episodes": episodes,
        "cm2.data.spread_over_scenes": True,
        "cm2.data.store_path": str(store),
        "cm2.segmenter.checkpoint": str(segmenter),
        "habitat_baselines.tensorboard_dir": str(store.parent / f"tb_{split}"),
    }
    return run_stage("cm2", overrides, store.parent / f"collect_{split}.log")


def train(
    large: Path, rule: str, store: Path, segmenter: Path, updates: int, checkpoints: int, folder: Path
) -> float:
    """One CM2 training on ``store``, ``checkpoints`` checkpoints evenly over ``updates``; its wall time (s)."""
    overrides = {
        **data_overrides(large),
        "cm2.stage": "train",
        "cm2.model.preset": MODEL_PRESET,
        "cm2.model.projection": rule,
        "cm2.data.source": "store",
        "cm2.data.store_path": str(store),
        "cm2.segmenter.checkpoint": str(segmenter),
        "cm2.train.batch_size": BATCH_SIZE,
        "habitat_baselines.num_updates": updates,
        "habitat_baselines.checkpoint_interval": max(1, updates // checkpoints),
        "habitat_baselines.num_checkpoints": checkpoints,
        "habitat_baselines.checkpoint_folder": str(folder),
        "habitat_baselines.tensorboard_dir": str(folder.parent / "tb_train"),
        "habitat_baselines.log_interval": 25,
    }
    return run_stage("cm2", overrides, folder.parent / "train.log")


def observed_fraction(store: Path, rule: str, max_samples: int) -> float:
    """The mean fraction of o_t's cells with evidence over evenly spaced samples of ``store``."""
    from cm2_habitat.data.dataset import CM2SampleDataset
    from habitat_extensions.conventions import DEFAULT_MAP
    from habitat_extensions.task.mapping import observed_cells

    dataset = CM2SampleDataset(str(store), DEFAULT_MAP, "cm2")
    order = sorted(set(np.linspace(0, len(dataset) - 1, min(max_samples, len(dataset))).round().astype(int)))
    return float(
        np.mean([float(observed_cells(dataset[i]["occupancy_input"], rule).float().mean()) for i in order])
    )


def checkpoint_updates(folder: Path) -> list[tuple[int, Path]]:
    """The training's checkpoints in id order, each with the update it was written at (its ``extra_state``)."""
    from cm2_habitat.checkpoints import list_checkpoints, load_checkpoint_file

    return [
        (int(load_checkpoint_file(str(p))["extra_state"]["update"]), Path(p))
        for p in list_checkpoints(str(folder))
    ]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--train-episodes", type=int, default=40)
    p.add_argument("--val-episodes", type=int, default=8)
    p.add_argument("--updates", type=int, default=200)
    p.add_argument("--checkpoints", type=int, default=2)
    p.add_argument("--val-samples", type=int, default=200, help="evenly spaced val samples scored")
    p.add_argument("--rules", nargs="+", default=list(RULES), choices=RULES)
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args(argv)
    large = large_interim_summary.LARGE
    segmenter = segmenter_folder(large) / "segmenter.pth"
    work = large_interim_summary.INTERIM / "projection_choice"
    previous = {}
    if args.out.is_file():
        import json

        previous = json.loads(args.out.read_text()).get("rules", {})
    rows: dict[str, dict[str, Any]] = dict(previous)
    for rule in args.rules:
        folder = work / rule
        walls = dict(previous.get(rule, {}).get("wall_s", {}))
        for split, episodes in (("train", args.train_episodes), ("val_unseen", args.val_episodes)):
            if f"collect_{split}" not in walls:
                walls[f"collect_{split}"] = collect(
                    large, rule, split, episodes, folder / f"store_{split}", segmenter
                )
        ckpts = folder / "checkpoints"
        done = checkpoint_updates(ckpts)
        if not done or done[-1][0] < args.updates:  # a longer training resumes from the last checkpoint
            walls["train"] = walls.get("train", 0.0) + train(
                large, rule, folder / "store_train", segmenter, args.updates, args.checkpoints, ckpts
            )
        scores = []
        for update, ckpt in checkpoint_updates(ckpts):
            m = map_metrics(folder / "store_val_unseen", ckpt, max_samples=args.val_samples)
            scores.append(
                {
                    "update": update,
                    "samples": update * BATCH_SIZE,
                    **{k: m[k] for k in ("IoU", "F1", "occupancy_IoU", "occupancy_F1", "PCW", "num_samples")},
                }
            )
        rows[rule] = {
            "wall_s": walls,
            "observed_fraction_val": observed_fraction(folder / "store_val_unseen", rule, args.val_samples),
            "checkpoints": scores,
        }
        result = {
            "threads": os.environ.get("OMP_NUM_THREADS"),
            "train_episodes": args.train_episodes,
            "val_unseen_episodes": args.val_episodes,
            "updates": args.updates,
            "batch_size": BATCH_SIZE,
            "model_preset": MODEL_PRESET,
            "rules": rows,
        }
        atomic_write_json(args.out, result, sort_keys=True)
    print(
        "| rule | observed cells of o_t (val) | samples | semantic IoU | semantic F1 | occupancy IoU | PCW | "
        "collection (min, train + val) | training (min) |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for rule, r in rows.items():
        w = r["wall_s"]
        for s in r["checkpoints"]:
            print(
                f"| `{rule}` | {100 * r['observed_fraction_val']:.1f} % | {s['samples']:,} | {s['IoU']:.3f} | "
                f"{s['F1']:.3f} | {s['occupancy_IoU']:.3f} | {s['PCW']:.3f} | "
                f"{(w['collect_train'] + w['collect_val_unseen']) / 60:.1f} | {w['train'] / 60:.1f} |"
            )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
