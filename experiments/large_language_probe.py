"""Does a trained CM2-GT path predictor read its instruction? Its waypoint loss and waypoint errors on the same
ground-truth samples (cm2.data.source=ground_truth, the training distribution) with the episode's own
instruction, with another episode's, and with none ([CLS] [SEP] only), on train and val_unseen.

    python -m experiments.large_language_probe CHECKPOINT [--episodes 150] [--batches 100]
    # e.g. .../checkpoints/ckpt.2.pth -> results/large/language_probe_cm2_gt_150k.json

Samples: ``--batches`` x ``--batch-size`` drawn (seeded) from the samples of ``--episodes`` episodes per split,
spread over the split's houses; "another episode's" pairs each sample with a random sample of another episode.
Errors are between the peaks of the predicted and the target waypoint heatmaps (the 24 x 24 grid of 40 cm
cells), over the waypoints inside the map crop; the goal is the last waypoint. The differences to the right
instruction come with their standard error over batches (paired: the same samples in every row).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch
import tqdm

from cm2_habitat.checkpoints import load_checkpoint_file, model_from_checkpoint
from cm2_habitat.configs import check_sensor_geometry, loss_config
from cm2_habitat.data.dataset import collate
from cm2_habitat.data.ground_truth import GroundTruthSampleDataset
from cm2_habitat.models.losses import CM2Loss
from cm2_habitat.models.precision import autocast, resolve_precision
from cm2_habitat.registration import compose_config, register_all
from habitat_extensions.utils import atomic_write_json

ROOT = Path(__file__).resolve().parents[1]
LARGE = Path(os.environ.get("CM2_LARGE_WORK", Path.home() / ".cache" / "cm2-habitat" / "large"))
ROWS = ("right instruction", "another episode's instruction", "no instruction")


def split_config(split: str, episodes: int) -> object:
    data = LARGE / "data"
    dataset = data / "datasets" / "R2R_VLNCE_v1-3_embedded"
    return compose_config(
        "cm2_gt",
        [
            f"habitat.dataset.data_path='{dataset}/{{split}}/{{split}}.json.gz'",
            f"habitat.dataset.scenes_dir={data / 'scene_datasets'}",
            f"habitat.task.measurements.ndtw.gt_path='{dataset}/{{split}}/{{split}}_gt.json.gz'",
            f"habitat.task.lab_sensors.gt_semantic_map.cache_dir={data / 'gt_maps'}",
            f"habitat.task.lab_sensors.gt_occupancy_map.cache_dir={data / 'gt_maps'}",
            "cm2.stage=cm2",
            f"cm2.data.split={split}",
            f"cm2.data.num_episodes={episodes}",
            "cm2.data.spread_over_scenes=true",
            "cm2.data.source=ground_truth",
        ],
    )


def heatmap_peaks(heatmaps: torch.Tensor) -> torch.Tensor:
    """(B, k, u, v) heatmaps -> (B, k, 2) (row, col) of each one's maximum."""
    flat = heatmaps.flatten(2).argmax(-1)
    return torch.stack([flat // heatmaps.shape[-1], flat % heatmaps.shape[-1]], -1).float()


def with_instruction_of(item: dict, other: dict) -> dict:
    return {
        **item,
        "instruction_ids": other["instruction_ids"],
        "instruction_mask": other["instruction_mask"],
    }


def without_words(item: dict) -> dict:
    keep = [0, int(item["instruction_mask"].sum()) - 1]  # [CLS] and [SEP]
    return {
        **item,
        "instruction_ids": item["instruction_ids"][keep],
        "instruction_mask": item["instruction_mask"][keep],
    }


@torch.no_grad()
def probe_split(model: torch.nn.Module, split: str, args: argparse.Namespace, dtype: torch.dtype) -> dict:
    config = split_config(split, args.episodes)
    geometry = check_sensor_geometry(config)
    criterion = CM2Loss(loss_config(config.cm2))
    dataset = GroundTruthSampleDataset(config, geometry, "cm2_gt")
    episode_of = [key for key, _ in dataset.index]
    rng = np.random.default_rng(args.seed)
    metres_per_cell = geometry.cell_size * geometry.heatmap_downsample
    per_batch: dict[str, list[dict]] = {name: [] for name in ROWS}
    for _ in tqdm.trange(args.batches, desc=f"probe {split}", dynamic_ncols=True):
        picks = rng.choice(len(dataset), args.batch_size, replace=False)
        items = [dataset[int(i)] for i in picks]
        others = []
        for i in picks:
            j = int(rng.integers(len(dataset)))
            while episode_of[j] == episode_of[int(i)]:
                j = int(rng.integers(len(dataset)))
            others.append(dataset[j])
        rows = {
            ROWS[0]: items,
            ROWS[1]: [with_instruction_of(a, b) for a, b in zip(items, others)],
            ROWS[2]: [without_words(a) for a in items],
        }
        for name, batch_items in rows.items():
            batch = collate(batch_items)
            with autocast(dtype, torch.device("cpu")):
                outputs = model(batch)
            outputs = {k: v.float() for k, v in outputs.items()}
            losses = criterion(outputs, batch)
            error = heatmap_peaks(outputs["waypoint_heatmaps"]) - heatmap_peaks(batch["waypoint_heatmaps"])
            error = error.norm(dim=-1) * metres_per_cell  # (B, k) metres
            visible = batch["waypoint_visible"] > 0.5
            goal, goal_visible = error[:, -1], visible[:, -1]
            per_batch[name].append(
                {
                    "loss_waypoint": float(losses["loss_waypoint"]),
                    "waypoint_error_m": float(error[visible].mean()),
                    "goal_error_m": float(goal[goal_visible].mean()) if goal_visible.any() else float("nan"),
                    "goal_within_1m": float((goal[goal_visible] < 1.0).float().mean())
                    if goal_visible.any()
                    else float("nan"),
                }
            )
    out: dict = {"episodes": len(set(episode_of)), "samples_available": len(dataset), "rows": {}}
    for name, batches in per_batch.items():
        out["rows"][name] = {k: float(np.nanmean([b[k] for b in batches])) for k in batches[0]}
    for name in ROWS[1:]:
        diffs = {}
        for k in per_batch[ROWS[0]][0]:
            d = np.array([b[k] for b in per_batch[name]]) - np.array([b[k] for b in per_batch[ROWS[0]]])
            d = d[np.isfinite(d)]
            diffs[k] = {"mean": float(d.mean()), "se": float(d.std(ddof=1) / np.sqrt(len(d)))}
        out["rows"][name]["minus right instruction"] = diffs
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--episodes", type=int, default=150, help="episodes per split")
    parser.add_argument("--batches", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--out", type=Path, default=None, help="default results/large/language_probe_cm2_gt_<K>k.json"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    register_all()
    checkpoint = load_checkpoint_file(str(args.checkpoint))
    samples = int(checkpoint["extra_state"]["samples_seen"])
    model = model_from_checkpoint(str(args.checkpoint))
    dtype = resolve_precision("auto", torch.device("cpu"))
    result = {
        "what": __doc__.strip().splitlines()[0],
        "checkpoint": str(args.checkpoint),
        "samples_seen": samples,
        "batches": args.batches,
        "batch_size": args.batch_size,
        "seed": args.seed,
        "precision": str(dtype),
        "splits": {split: probe_split(model, split, args, dtype) for split in ("train", "val_unseen")},
    }
    out = args.out or ROOT / "results" / "large" / f"language_probe_cm2_gt_{samples // 1000}k.json"
    atomic_write_json(out, result, indent=1)
    for split, res in result["splits"].items():
        print(f"{split} ({res['episodes']} episodes, {args.batches} x {args.batch_size} samples)")
        print(f"  {'':<32}{'waypoint loss':>14}{'waypoint err m':>16}{'goal err m':>12}{'goal < 1 m':>12}")
        for name, r in res["rows"].items():
            print(
                f"  {name:<32}{r['loss_waypoint']:>14.2f}{r['waypoint_error_m']:>16.2f}"
                f"{r['goal_error_m']:>12.2f}{100 * r['goal_within_1m']:>11.1f}%"
            )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
