"""Leaderboard inference: a split without goals (``test``) -> the VLN-CE predictions file
``{episode_id: [{"position", "heading", "stop"}, ...]}``; element 0 is the start state, then one per step.
Resumable per episode (``<predictions>.partial.jsonl``). Under torchrun / SLURM each rank runs its share of the
episodes (its own ``.partial.rank<r>.jsonl``) and rank 0 writes the one predictions file."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from habitat import logger
from habitat.config import read_write

from cm2_habitat.checkpoints import list_checkpoints, load_checkpoint_file
from cm2_habitat.configs import check_sensor_geometry
from cm2_habitat.episodes import (
    distributed_ranks,
    episode_share,
    from_rank0,
    gather_episode_results,
    run_episodes,
    split_episode_ids,
)
from cm2_habitat.evaluation import (
    PolicyAgent,
    eval_config,
    evaluation_settings,
    rank_file,
    read_rank_files,
    settings_key,
    with_checkpoint_model,
)
from cm2_habitat.policy import CM2Policy
from habitat_extensions.conventions import heading_from_yaw, yaw_from_quaternion_coeffs
from habitat_extensions.utils import atomic_write_json


class InferenceAgent(PolicyAgent):
    """Appends each finished episode's leaderboard path to the partial file, under the run's settings key."""

    def __init__(
        self, policy: CM2Policy, partial: Path, predictions: dict[str, list[dict]], settings_key: str
    ) -> None:
        super().__init__(policy, record_states=True)
        self.partial, self.predictions, self.settings_key = partial, predictions, settings_key

    def finished(self, episode_id: str, info: dict, states: list[dict], stopped: bool) -> None:
        path = leaderboard_path(states, stopped)
        self.predictions[episode_id] = path
        record = {"episode_id": episode_id, "path": path, "settings_key": self.settings_key}
        with open(self.partial, "a") as f:
            f.write(json.dumps(record) + "\n")


def run_inference(config: Any, device: torch.device) -> str:
    """Write the VLN-CE leaderboard predictions of ``cm2.inference.split`` (resumable per episode) with the
    checkpoint ``cm2.inference.ckpt_path`` (else ``habitat_baselines.eval_ckpt_path_dir``); a folder means its
    newest checkpoint, not the best one on val_unseen: name that one (from the evaluation's stats files) to
    submit it."""
    inf = config.cm2.inference
    ckpt_path = inf.ckpt_path or config.habitat_baselines.eval_ckpt_path_dir
    if os.path.isdir(ckpt_path):
        found = from_rank0(list_checkpoints(ckpt_path))  # one listing for every rank
        if not found:
            raise FileNotFoundError(f"no ckpt.<id>.pth checkpoints in {ckpt_path!r} for inference")
        ckpt_path = found[-1]
        logger.info(f"leaderboard inference with the newest checkpoint of the folder: {ckpt_path}")
    checkpoint = load_checkpoint_file(ckpt_path)
    config = with_checkpoint_model(config, checkpoint)
    cfg = eval_config(config, inf.split, policy_only=True)
    check_sensor_geometry(cfg)
    with read_write(cfg):
        # Test episodes have no goals: keep only measures that do not need them.
        cfg.habitat.task.measurements = {
            k: v for k, v in cfg.habitat.task.measurements.items() if k in ("steps_taken",)
        }
    out_path = Path(inf.predictions_file.format(split=inf.split))
    partial = out_path.with_name(out_path.name + ".partial.jsonl")
    # A resume keeps only the paths made with the same checkpoint content, split, step budget, controller,
    # model and precision: paths of other settings are made again (as evaluation's per-episode records).
    settings = {**evaluation_settings(config, ckpt_path, checkpoint, device), "split": str(inf.split)}
    key = settings_key(settings)
    predictions: dict[str, list[dict]] = read_rank_files(partial, "path", key)
    wanted = split_episode_ids(cfg, int(config.habitat_baselines.test_episode_count))
    rank, world_size = distributed_ranks()
    todo = [e for e in episode_share(wanted, rank, world_size) if e not in predictions]
    if todo:
        n_env = min(int(config.habitat_baselines.num_environments), len(todo))
        policy = CM2Policy.from_config(config, device=device, num_envs=max(n_env, 1))
        policy.load_checkpoint(ckpt_path, checkpoint)
        partial.parent.mkdir(parents=True, exist_ok=True)
        agent = InferenceAgent(policy, rank_file(partial, rank, world_size), predictions, key)
        run_episodes(cfg, todo, agent, desc=f"inference {inf.split}")
    predictions = gather_episode_results(predictions)
    if rank != 0:
        return str(out_path)
    atomic_write_json(out_path, {e: predictions[e] for e in wanted if e in predictions}, sort_keys=True)
    for part in [partial, *partial.parent.glob(f"{partial.stem}.rank*{partial.suffix}")]:
        part.unlink(missing_ok=True)
    logger.info(f"wrote {len(predictions)} episode paths to {out_path}")
    return str(out_path)


def leaderboard_path(states: list[dict], stopped: bool) -> list[dict]:
    """Agent states (start + one per step) -> VLN-CE entries; ``stop`` only on the last and only if STOP."""
    path = []
    for n, s in enumerate(states):
        yaw = yaw_from_quaternion_coeffs(np.asarray(s["rotation"], dtype=np.float64))
        path.append(
            {
                "position": [float(v) for v in s["position"]],
                "heading": float(heading_from_yaw(yaw)),
                "stop": bool(stopped and n == len(states) - 1),
            }
        )
    return path


__all__ = ["InferenceAgent", "leaderboard_path", "run_inference"]
