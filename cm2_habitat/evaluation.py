"""Evaluation of CM2 checkpoints over VectorEnvs.

:func:`evaluate_checkpoints`: ``habitat_baselines.eval_ckpt_path_dir`` is one checkpoint or a folder of
``ckpt.<id>.pth`` (every one is evaluated, in id order; with ``cm2.eval.poll_new_checkpoints`` the loop waits for
new ones until ``habitat_baselines.num_checkpoints`` are done, else it exits when none is left). Resumable:
per-episode metrics are appended to ``episodes_ckpt<id>_<split>.jsonl`` as episodes finish (a restart skips them)
and a checkpoint whose ``stats_ckpt<id>_<split>.json`` exists is skipped. Aggregates (TL, NE, OS, SR, SPL, nDTW,
SDTW, PCW; :mod:`cm2_habitat.episode_metrics`) go to that JSON (atomic) and to TensorBoard.

:class:`PolicyAgent` drives the policy in :func:`~cm2_habitat.episodes.run_episodes`; evaluation and leaderboard
inference (:mod:`cm2_habitat.inference`) each subclass it for what they keep of a finished episode.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from habitat import VectorEnv, logger
from habitat.config import read_write
from habitat_baselines.common.tensorboard_utils import TensorboardWriter, get_writer
from omegaconf import OmegaConf

from cm2_habitat.checkpoints import list_checkpoints, load_checkpoint_file
from cm2_habitat.configs import check_sensor_geometry
from cm2_habitat.envs import AGENT_STATE_KEY, dataset_episodes
from cm2_habitat.episode_metrics import EPISODE_KEYS, aggregate, scalar_metrics
from cm2_habitat.episodes import EpisodeAgent, run_episodes, split_config, split_episode_ids
from cm2_habitat.observations import (
    GT_SEMANTIC_MAP,
    POLICY_SENSORS,
    PROJECTED_SEMANTICS,
    REFERENCE_WAYPOINTS,
    RELATIVE_POSE,
    RGB,
)
from cm2_habitat.pictures import EpisodeFrames, step_picture
from cm2_habitat.policy import CM2Policy, episode_to_world_xyz
from habitat_extensions.utils import atomic_write_json


def with_checkpoint_model(config: Any, checkpoint: dict) -> Any:
    """``config`` with the checkpoint's ``cm2.model`` merged in (``habitat_baselines.eval.use_ckpt_config``),
    before any interpolation is resolved, so that the sensors' map geometry follows the model's."""
    if not (config.habitat_baselines.eval.use_ckpt_config and "cm2" in checkpoint["config"]):
        return config
    cfg = config.copy()
    with read_write(cfg):
        cfg.cm2.model = OmegaConf.merge(cfg.cm2.model, checkpoint["config"]["cm2"]["model"])
    return cfg


def eval_config(config: Any, split: str, policy_only: bool) -> Any:
    """The environments' config on ``split``; with ``policy_only`` only the lab sensors the policy reads."""
    cfg = split_config(config, split)
    with read_write(cfg):
        if policy_only:
            needed = set(POLICY_SENSORS)
            if config.cm2.model.variant == "cm2_gt":
                needed.add(GT_SEMANTIC_MAP)
            if config.cm2.segmenter.use_gt_semantics:
                needed.add(PROJECTED_SEMANTICS)
            cfg.habitat.task.lab_sensors = {
                k: v for k, v in cfg.habitat.task.lab_sensors.items() if k in needed
            }
    return cfg


def _start_state(episode: Any) -> dict:
    return {
        "position": [float(v) for v in episode.start_position],
        "rotation": [float(v) for v in episode.start_rotation],
    }


class PolicyAgent(EpisodeAgent):
    """The policy in the episode loop: actions with the predicted waypoints (for the PCW measure), the episode
    pictures (``frames``), and with ``record_states`` the agent state after every step (start state first)."""

    def __init__(
        self, policy: CM2Policy, frames: EpisodeFrames | None = None, record_states: bool = False
    ) -> None:
        self.policy, self.frames, self.record_states = policy, frames, record_states
        self.states: list[list[dict]] = []
        self.trajectories: list[list[np.ndarray]] = []

    def begin(self, envs: VectorEnv) -> None:
        if self.policy.num_envs != envs.num_envs:
            self.policy.pause(list(range(envs.num_envs)))
        self.states = [[] for _ in range(envs.num_envs)]
        self.trajectories = [[] for _ in range(envs.num_envs)]

    def act(
        self, observations: dict, episodes: list[Any], steps: list[int], first: torch.Tensor
    ) -> list[Any]:
        out = self.policy.act(observations, masks=~first.reshape(-1, 1))
        actions = []
        for i, episode in enumerate(episodes):
            if first[i]:
                self.states[i], self.trajectories[i] = [_start_state(episode)], []
            world = episode_to_world_xyz(
                out.waypoints_episode_xz[i], episode.start_position, episode.start_rotation
            )
            actions.append(
                {
                    "action": int(out.actions[i]),
                    "action_args": {"predicted_waypoints": world.astype(np.float32)},
                }
            )
            self.trajectories[i].append(observations[RELATIVE_POSE][i, :2].cpu().numpy())
            if self.frames is not None and RGB in observations:
                self._picture(observations, out, i, str(episode.episode_id))
        return actions

    def _picture(self, observations: dict, out: Any, i: int, episode_id: str) -> None:
        gt = (
            observations[REFERENCE_WAYPOINTS][i].cpu().numpy()
            if REFERENCE_WAYPOINTS in observations
            else None
        )
        image = step_picture(
            observations[RGB][i].cpu().numpy(),
            out.extras["outputs"],
            out.extras["decoded"],
            i,
            self.policy.geometry,
            gt,
            self.trajectories[i],
        )
        self.frames.add(episode_id, image)

    def after_step(self, infos: list[dict]) -> None:
        if self.record_states:
            for i, info in enumerate(infos):
                self.states[i].append(info[AGENT_STATE_KEY])

    def end_episode(self, i: int, episode: Any, info: dict, stopped: bool) -> None:
        info = {k: v for k, v in info.items() if k != AGENT_STATE_KEY}
        self.finished(str(episode.episode_id), info, self.states[i], stopped)

    def finished(self, episode_id: str, info: dict, states: list[dict], stopped: bool) -> None:
        """What to keep of a finished episode (subclasses)."""

    def drop_env(self, i: int) -> None:
        self.policy.pause([j for j in range(self.policy.num_envs) if j != i])
        del self.states[i], self.trajectories[i]


class EvaluationAgent(PolicyAgent):
    """Appends each finished episode's metrics to the checkpoint's ``episodes_*.jsonl`` (what a resume skips)."""

    def __init__(
        self,
        policy: CM2Policy,
        episodes_path: Path,
        done: dict[str, dict],
        frames: EpisodeFrames | None,
        writer: TensorboardWriter,
        ckpt_id: int,
        video_option: list[str],
    ) -> None:
        super().__init__(policy, frames)
        self.episodes_path, self.done = episodes_path, done
        self.writer, self.ckpt_id, self.video_option = writer, ckpt_id, video_option

    def finished(self, episode_id: str, info: dict, states: list[dict], stopped: bool) -> None:
        metrics = scalar_metrics(info)
        self.done[episode_id] = metrics
        with open(self.episodes_path, "a") as f:
            f.write(json.dumps({"episode_id": episode_id, "metrics": metrics}) + "\n")
        if self.frames is not None:
            self.frames.finish(episode_id, self.writer, self.ckpt_id, self.video_option)


def read_jsonl(path: Path, key: str) -> dict[str, Any]:
    """``{record["episode_id"]: record[key]}`` of a per-episode jsonl file (empty when it does not exist)."""
    out: dict[str, Any] = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            if line.strip():
                record = json.loads(line)
                out[record["episode_id"]] = record[key]
    return out


def evaluate_checkpoint(
    config: Any, checkpoint_path: str, writer: TensorboardWriter, device: torch.device
) -> dict[str, Any]:
    hb = config.habitat_baselines
    split = hb.eval.split
    checkpoint = load_checkpoint_file(checkpoint_path)
    extra = checkpoint["extra_state"]
    ckpt_id = int(extra.get("checkpoint_id", 0))
    out_dir = Path(config.cm2.eval.output_dir)
    stats_path = out_dir / f"stats_ckpt{ckpt_id}_{split}.json"
    episodes_path = out_dir / f"episodes_ckpt{ckpt_id}_{split}.jsonl"
    if stats_path.is_file():
        logger.info(f"{checkpoint_path}: already evaluated ({stats_path})")
        return json.loads(stats_path.read_text())
    config = with_checkpoint_model(config, checkpoint)
    cfg = eval_config(config, split, policy_only=not config.cm2.eval.save_frames)
    check_sensor_geometry(cfg)
    wanted = split_episode_ids(cfg, int(hb.test_episode_count))
    done = read_jsonl(episodes_path, "metrics")
    todo = [e for e in wanted if e not in done]
    out_dir.mkdir(parents=True, exist_ok=True)
    if todo:
        n_env = min(int(hb.num_environments), len({e.scene_id for e in dataset_episodes(cfg)}), len(todo))
        policy = CM2Policy.from_config(config, device=device, num_envs=max(n_env, 1))
        policy.load_checkpoint(checkpoint_path)
        frames = None
        if config.cm2.eval.save_frames:
            frames = EpisodeFrames(
                Path(hb.video_dir) / f"ckpt{ckpt_id}_{split}",
                int(config.cm2.eval.max_frame_episodes),
                int(hb.video_fps),
            )
        agent = EvaluationAgent(
            policy, episodes_path, done, frames, writer, ckpt_id, list(hb.eval.video_option)
        )
        t0 = time.time()
        run_episodes(cfg, todo, agent, desc=f"eval ckpt {ckpt_id}")
        logger.info(f"evaluated {len(todo)} episodes in {time.time() - t0:.1f} s")
    stats = aggregate([done[e] for e in wanted if e in done])
    stats.update(
        {
            "checkpoint": checkpoint_path,
            "checkpoint_id": ckpt_id,
            "update": int(extra.get("update", 0)),
            "split": split,
        }
    )
    atomic_write_json(stats_path, stats, sort_keys=True)
    step = int(extra.get("update", ckpt_id))
    for name in EPISODE_KEYS:
        if name in stats and math.isfinite(stats[name]):
            writer.add_scalar(f"eval_{split}/{name}", stats[name], step)
    logger.info(
        f"{checkpoint_path} on {split}: "
        + ", ".join(f"{k} {stats[k]:.3f}" for k in EPISODE_KEYS if k in stats)
    )
    return stats


def evaluate_checkpoints(config: Any, device: torch.device) -> list[dict[str, Any]]:
    hb = config.habitat_baselines
    path = hb.eval_ckpt_path_dir
    results = []
    with get_writer(config, flush_secs=30) as writer:
        if os.path.isfile(path):
            return [evaluate_checkpoint(config, path, writer, device)]
        if not os.path.isdir(path):
            raise FileNotFoundError(
                f"habitat_baselines.eval_ckpt_path_dir {path!r} is neither a checkpoint nor a "
                "folder of checkpoints"
            )
        evaluated: set[str] = set()
        while True:
            pending = [p for p in list_checkpoints(path) if p not in evaluated]
            for p in pending:
                results.append(evaluate_checkpoint(config, p, writer, device))
                evaluated.add(p)
            if not config.cm2.eval.poll_new_checkpoints or len(evaluated) >= int(hb.num_checkpoints):
                break
            time.sleep(10)
        if not evaluated:
            raise FileNotFoundError(
                f"no ckpt.<id>.pth checkpoints in {path!r} (habitat_baselines.eval_ckpt_path_dir)"
            )
    return results


__all__ = [
    "EvaluationAgent",
    "PolicyAgent",
    "eval_config",
    "evaluate_checkpoint",
    "evaluate_checkpoints",
    "with_checkpoint_model",
]
