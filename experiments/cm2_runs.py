"""Running CM2 stages through the trainer's entry point, and the derived evaluation datasets.

Every CM2 stage is a ``python -m habitat_baselines.run --config-name=<cfg> key=value ...`` subprocess (cwd =
the repository; log in ``<work>/logs/<variant>.log``); nothing here imports the trainer's internals except
:func:`map_metrics`, which runs a trained model over stored validation samples (the trainer logs IoU / F1 /
PCW only on training batches).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Optional

import numpy as np

from experiments.baselines import REPO, DataPaths
from experiments.common import atomic_write_bytes
from habitat_extensions.io import read_json_gz, write_json_gz
from habitat_extensions.task.episode_subsets import select_spread


class StageError(RuntimeError):
    """A CM2 subprocess failed; the message ends with the tail of its log."""


# ----------------------------------------------------------------------------------------------- overrides
def hydra_value(value: Any) -> str:
    """A value as a hydra command-line override (strings quoted: paths contain '{split}')."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    text = str(value).replace("\\", "\\\\").replace("'", "\\'")
    return f"'{text}'"


def overrides_list(overrides: dict[str, Any]) -> list[str]:
    return [f"{k}={hydra_value(v)}" for k, v in overrides.items()]


def data_overrides(
    paths: DataPaths, data_path: Optional[str] = None, gt_path: Optional[str] = None
) -> dict[str, Any]:
    """Point the trainer's config at a dataset (and its gt file for nDTW, its GT-map cache)."""
    return {
        "habitat.dataset.data_path": data_path or paths.data_path(),
        "habitat.dataset.scenes_dir": str(paths.scenes_dir),
        "habitat.task.measurements.ndtw.gt_path": gt_path or paths.gt_path(),
        "habitat.task.lab_sensors.gt_semantic_map.cache_dir": str(paths.root / "gt_maps"),
        "habitat.task.lab_sensors.gt_occupancy_map.cache_dir": str(paths.root / "gt_maps"),
    }


def run_stage(
    config_name: str, overrides: dict[str, Any], log_path: Path, timeout_s: Optional[float] = None
) -> float:
    """Run one ``habitat_baselines.run`` subprocess; returns its wall time, raises :class:`StageError`."""
    cmd = [
        sys.executable,
        "-m",
        "habitat_baselines.run",
        f"--config-name={config_name}",
        *overrides_list(overrides),
    ]
    log_path.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "HYDRA_FULL_ERROR": "1", "PYTHONUNBUFFERED": "1"}
    t0 = time.perf_counter()
    with open(log_path, "a") as log:
        log.write(f"\n$ {' '.join(cmd)}\n")
        log.flush()
        proc = subprocess.run(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=env, timeout=timeout_s)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = "\n".join(log_path.read_text().splitlines()[-25:])
        raise StageError(
            f"{config_name} exited with {proc.returncode} after {wall:.0f} s; log {log_path}:\n{tail}"
        )
    return wall


# ----------------------------------------------------------------------------------------------- datasets
def _scene_of(episode: dict[str, Any]) -> str:
    return str(episode["scene_id"])


def shuffle_instructions(
    episodes: Sequence[dict[str, Any]], pool: Sequence[dict[str, Any]], seed: int
) -> list[dict[str, Any]]:
    """Copies of ``episodes`` whose instruction is that of a random ``pool`` episode of another trajectory
    (the no-language control: same starts, goals and reference paths; an unrelated instruction)."""
    rng = np.random.default_rng(seed)
    out = []
    for ep in episodes:
        candidates = [p for p in pool if p["trajectory_id"] != ep["trajectory_id"]]
        if not candidates:
            raise ValueError(f"no instruction of another path to give episode {ep['episode_id']}")
        other = candidates[int(rng.integers(len(candidates)))]
        out.append(
            {
                **ep,
                "instruction": dict(other["instruction"]),
                "info": {**ep.get("info", {}), "instruction_from_episode": other["episode_id"]},
            }
        )
    return out


def write_subset_datasets(
    paths: DataPaths, out_root: Path, per_split: int, splits: Sequence[str], seed: int
) -> dict[str, Any]:
    """``<out_root>/subset`` and ``<out_root>/subset_shuffled``: R2R-VLNCE-format copies of the evaluation
    subset (gt files alongside), readable by habitat's R2RVLN-v1 loader through ``habitat.dataset.data_path``."""
    result: dict[str, Any] = {"splits": {}, "data_path": {}, "gt_path": {}}
    for kind in ("subset", "subset_shuffled"):
        base = out_root / kind
        result["data_path"][kind] = str(base / "{split}" / "{split}.json.gz")
        result["gt_path"][kind] = str(base / "{split}" / "{split}_gt.json.gz")
    for split in splits:
        data = read_json_gz(paths.data_path().format(split=split))
        gt = read_json_gz(paths.gt_path().format(split=split))
        chosen = select_spread(data["episodes"], per_split)
        ids = [str(e["episode_id"]) for e in chosen]
        pool = data["episodes"]
        if (
            len({e["trajectory_id"] for e in pool}) < 2
        ):  # a tiny split: borrow other paths' instructions from train
            pool = read_json_gz(paths.data_path().format(split="train"))["episodes"]
        shuffled = shuffle_instructions(chosen, pool, seed + (1 if split == "val_seen" else 2))
        for kind, eps in (("subset", chosen), ("subset_shuffled", shuffled)):
            d = Path(result["data_path"][kind].format(split=split)).parent
            write_json_gz(d / f"{split}.json.gz", {**data, "episodes": eps})
            write_json_gz(d / f"{split}_gt.json.gz", {i: gt[i] for i in ids})
        result["splits"][split] = {
            "episode_ids": ids,
            "scenes": len({_scene_of(e) for e in chosen}),
            "shuffled_from": {str(e["episode_id"]): e["info"]["instruction_from_episode"] for e in shuffled},
        }
    return result


# ----------------------------------------------------------------------------------------------- results
def latest_checkpoint(folder: Path) -> Optional[Path]:
    found = []
    for p in folder.glob("ckpt.*.pth"):
        try:
            found.append((int(p.name.split(".")[1]), p))
        except ValueError:
            continue
    return max(found)[1] if found else None


def read_eval_output(out_dir: Path, split: str) -> dict[str, Any]:
    """The evaluation's ``stats_ckpt<id>_<split>.json`` and its per-episode records: ``episodes_ckpt<id>_<split>
    .jsonl`` and every local rank's ``.rank<r>.jsonl`` beside it, those written under the stats' settings."""
    from cm2_habitat.evaluation import read_rank_files

    stats_files = sorted(out_dir.glob(f"stats_ckpt*_{split}.json"))
    if not stats_files:
        raise StageError(f"no stats_ckpt*_{split}.json in {out_dir}")
    stats = json.loads(stats_files[-1].read_text())
    ckpt_id = stats.get("checkpoint_id", stats_files[-1].name.split("_")[1][4:])
    records = read_rank_files(
        out_dir / f"episodes_ckpt{ckpt_id}_{split}.jsonl", "metrics", stats.get("settings_key")
    )
    episodes = [{"episode_id": str(k), "metrics": v} for k, v in records.items()]
    return {"stats": stats, "episodes": episodes}


def learning_curves(tb_dir: Path, batch_size: int) -> dict[str, list[list[float]]]:
    """Scalars of the trainer's TensorBoard event files as ``{tag: [[samples, value], ...]}``; falls back to
    ``losses.jsonl`` (losses only) when TensorBoard cannot be read."""
    curves: dict[str, list[list[float]]] = {}
    try:
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        acc = EventAccumulator(str(tb_dir), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags().get("scalars", []):
            curves[tag] = [[float((e.step + 1) * batch_size), float(e.value)] for e in acc.Scalars(tag)]
    except Exception:
        curves = {}
    jsonl = tb_dir / "losses.jsonl"
    if not curves and jsonl.is_file():
        for line in jsonl.read_text().splitlines():
            if not line.strip():
                continue
            rec = json.loads(line)
            for k, v in rec.items():
                if k != "update":
                    curves.setdefault(f"train/{k}", []).append(
                        [float((rec["update"] + 1) * batch_size), float(v)]
                    )
    # Thin long curves so the result JSON stays small (the plot does not need every update).
    for tag, pts in curves.items():
        if len(pts) > 400:
            step = math.ceil(len(pts) / 400)
            curves[tag] = pts[::step] + ([pts[-1]] if (len(pts) - 1) % step else [])
    return curves


def map_metrics(
    store_path: Path, checkpoint_path: Path, batch_size: int = 4, max_samples: int = -1
) -> dict[str, Any]:
    """Table 3: semantic IoU / F1 (27 classes, means over present classes) and PCW of a trained CM2 model on
    the samples of a collected validation store, and each episode's counts (``per_episode``: per-class true /
    false positives and false negatives, correct and counted waypoints) for intervals that resample episodes.
    A CM2-GT model reads the store's GT maps and has PCW only (its map metrics are None)."""
    import torch

    from cm2_habitat.checkpoints import model_from_checkpoint
    from cm2_habitat.configs import ControllerConfig
    from cm2_habitat.data.dataset import CM2SampleDataset, collate
    from cm2_habitat.models import ConfusionMatrix, GoalConfidenceMeter, PCWMeter, decode_waypoints
    from cm2_habitat.models.metrics import waypoints_correct
    from experiments.map_intervals import EpisodeMapCounts
    from habitat_extensions.conventions import NUM_OCCUPANCY_CLASSES
    from habitat_extensions.semantics import NUM_CM2_CLASSES

    model = model_from_checkpoint(str(checkpoint_path))
    geometry = model.config.geometry
    dataset = CM2SampleDataset(str(store_path), geometry, model.config.variant)
    sem, occ = ConfusionMatrix(NUM_CM2_CLASSES), ConfusionMatrix(NUM_OCCUPANCY_CLASSES)
    pcw = PCWMeter(model.config.num_waypoints, geometry)
    goal = GoalConfidenceMeter(ControllerConfig.gamma, geometry=geometry)
    # Evenly spaced samples when capped (a CPU forward pass of the whole model costs seconds).
    has_map = model.config.variant == "cm2"  # CM2-GT reads the GT map: no map predictions to score
    order = list(range(len(dataset)))
    if 0 < max_samples < len(order):
        order = sorted({round(float(x)) for x in np.linspace(0, len(order) - 1, max_samples)})
    episodes: dict[
        str, EpisodeMapCounts
    ] = {}  # for intervals that resample episodes (experiments.map_intervals)
    with torch.no_grad():
        for start in range(0, len(order), batch_size):
            indices = order[start : start + batch_size]
            batch = collate([dataset[i] for i in indices])
            out = model(batch)
            if has_map:
                sem.update(out["semantic_logits"], batch["semantic_target"])
                occ.update(out["occupancy_logits"], batch["occupancy_target"])
            decoded = decode_waypoints(out["waypoint_heatmaps"], geometry)
            pcw.update(decoded.heatmap_rc, batch["waypoint_rc"], batch["waypoint_visible"])
            goal.update(decoded.confidence, batch["waypoint_rc"], batch["waypoint_visible"])
            for b, i in enumerate(indices):
                counts = episodes.setdefault(str(dataset.index[i][0]), EpisodeMapCounts(NUM_CM2_CLASSES))
                if has_map:
                    counts.add_map(out["semantic_logits"][b], batch["semantic_target"][b])
                counts.add_waypoints(
                    waypoints_correct(
                        decoded.heatmap_rc[b : b + 1], batch["waypoint_rc"][b : b + 1], geometry
                    ),
                    batch["waypoint_visible"][b : b + 1],
                )
    p = pcw.compute()
    per_wp = p.get("pcw_per_waypoint")
    s, o = (sem.compute(), occ.compute()) if has_map else ({}, {})
    return {
        "IoU": float(s["mean_iou"]) if has_map else None,
        "F1": float(s["mean_f1"]) if has_map else None,
        "PCW": float(p["pcw"]),
        "occupancy_IoU": float(o["mean_iou"]) if has_map else None,
        "occupancy_F1": float(o["mean_f1"]) if has_map else None,
        "per_class_F1": [float(v) for v in s["f1"]] if has_map else None,
        "per_waypoint_PCW": [float(v) for v in per_wp] if per_wp is not None else None,
        "num_samples": len(order),
        # The stop rule's input where stopping is due: goal confidence within 1 m of the goal (vs gamma).
        "goal_confidence_near_goal": goal.compute(),
        "per_episode": {key: counts.to_dict(has_map) for key, counts in sorted(episodes.items())},
    }


def save_png(path: Path, image: np.ndarray) -> None:
    import io

    import imageio.v2 as imageio

    buf = io.BytesIO()
    imageio.imwrite(buf, np.asarray(image, dtype=np.uint8), format="png")
    atomic_write_bytes(path, buf.getvalue())
