"""Evaluation of CM2 checkpoints over VectorEnvs.

:func:`evaluate_checkpoints`: ``habitat_baselines.eval_ckpt_path_dir`` is one checkpoint or a folder of
``ckpt.<id>.pth`` (every one is evaluated, in id order; with ``cm2.eval.poll_new_checkpoints`` the loop waits for
new ones until ``habitat_baselines.num_checkpoints`` are done, else it exits when none is left). Resumable:
per-episode metrics are appended to ``episodes_ckpt<id>_<split>.jsonl`` as episodes finish (a restart skips them)
and a checkpoint whose ``stats_ckpt<id>_<split>.json`` exists *for the same settings* is skipped. The settings are
everything that changes the numbers (:func:`evaluation_settings`: the checkpoint's content, split, episode count
and cap, controller, precision, model, semantics source); the stats file and every episode record carry their
key, so a rerun with other settings evaluates again (the earlier stats file is kept beside, renamed with its key).
Aggregates (TL, NE, OS, SR, SPL, nDTW, SDTW, PCW; :mod:`cm2_habitat.episode_metrics`) go to that JSON (atomic) and
to TensorBoard. A folder evaluation reports a damaged checkpoint and goes on with the next, then fails at the end
naming every one it skipped. One evaluation at a time per output folder (:func:`~habitat_extensions.utils.folder_lock`).

:class:`PolicyAgent` drives the policy in :func:`~cm2_habitat.episodes.run_episodes`; evaluation and leaderboard
inference (:mod:`cm2_habitat.inference`) each subclass it for what they keep of a finished episode.
"""

from __future__ import annotations

import hashlib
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

from cm2_habitat.checkpoints import CheckpointError, list_checkpoints, load_checkpoint_file, weights_sha256
from cm2_habitat.configs import check_sensor_geometry
from cm2_habitat.data.store_settings import semantics_source
from cm2_habitat.envs import AGENT_STATE_KEY, dataset_episodes
from cm2_habitat.episode_metrics import EPISODE_KEYS, aggregate, scalar_metrics
from cm2_habitat.episodes import (
    EpisodeAgent,
    distributed_ranks,
    episode_share,
    from_rank0,
    gather_episode_results,
    run_episodes,
    split_config,
    split_episode_ids,
)
from cm2_habitat.models.precision import resolve_precision
from cm2_habitat.observations import (
    GT_SEMANTIC_MAP,
    INSTRUCTION,
    REFERENCE_WAYPOINTS,
    RGB,
    keep_observations,
    policy_observations,
)
from cm2_habitat.pictures import EpisodeFrames, EpisodeView, step_picture
from cm2_habitat.policy import CM2Policy, episode_to_world_xyz
from cm2_habitat.sensors import add_segmenter_sensor
from habitat_extensions.conventions import yaw_from_quaternion_coeffs
from habitat_extensions.task.sensors import get_tokenizer
from habitat_extensions.utils import atomic_write_json, folder_lock, lock_file_of


def with_checkpoint_model(config: Any, checkpoint: dict) -> Any:
    """``config`` with the checkpoint's ``cm2.model`` merged in (``habitat_baselines.eval.use_ckpt_config``),
    before any interpolation is resolved, so that the sensors' map geometry follows the model's."""
    if not (config.habitat_baselines.eval.use_ckpt_config and "cm2" in checkpoint["config"]):
        return config
    cfg = config.copy()
    trained = checkpoint["config"]["cm2"]["model"]
    with read_write(cfg):
        cfg.cm2.model = OmegaConf.merge(cfg.cm2.model, trained)
        # A checkpoint trained before the projection rule was a setting was trained on the plugin's inputs.
        if "projection" not in trained:
            cfg.cm2.model.projection = "plugin"
    return cfg


def eval_config(config: Any, split: str, policy_only: bool) -> Any:
    """The environments' config on ``split``, with ``segmented_semantics`` when the segmenter runs in the
    workers; with ``policy_only`` only the lab sensors and cameras the policy reads
    (:func:`~cm2_habitat.observations.policy_observations`): the workers neither compute, render nor ship
    the others (CM2-GT: 46 -> 14 ms per worker step, 800 -> 270 KB per observation)."""
    cfg = add_segmenter_sensor(split_config(config, split))
    if policy_only:
        keep_observations(cfg, *policy_observations(config.cm2))
    return cfg


def _start_state(episode: Any) -> dict:
    return {
        "position": [float(v) for v in episode.start_position],
        "rotation": [float(v) for v in episode.start_rotation],
    }


class PolicyAgent(EpisodeAgent):
    """The policy in the episode loop: actions with the predicted waypoints (for the PCW measure), the episode
    pictures (``frames``), and with ``record_states`` the agent state after every step (start state first)."""

    # The networks get every core: with 2 env workers on 2 cores, CM2-GT 12.3 -> 18.5 and CM2 4.0 -> 5.9 steps/s
    # in the episode loop (benchmarks/bench_eval_profile.py --main-threads 1 2), the same episodes.
    leaves_cores_to_workers = False

    def __init__(
        self, policy: CM2Policy, frames: EpisodeFrames | None = None, record_states: bool = False
    ) -> None:
        self.policy, self.frames, self.record_states = policy, frames, record_states
        self.states: list[list[dict]] = []
        self.views: list[EpisodeView | None] = []
        self.envs: VectorEnv | None = None

    def begin(self, envs: VectorEnv) -> None:
        if self.policy.num_envs != envs.num_envs:
            self.policy.pause(list(range(envs.num_envs)))
        self.envs = envs
        self.states = [[] for _ in range(envs.num_envs)]
        self.views = [None] * envs.num_envs

    def act(
        self, observations: dict, episodes: list[Any], steps: list[int], first: torch.Tensor
    ) -> list[Any]:
        out = self.policy.act(observations, masks=~first.reshape(-1, 1))
        actions = []
        for i, episode in enumerate(episodes):
            if first[i]:
                self.states[i] = [_start_state(episode)]
                self.views[i] = None
                if self.frames is not None and self.frames.accepting() and RGB in observations:
                    self.views[i] = self._episode_view(i, episode, observations)
            world = episode_to_world_xyz(
                out.waypoints_episode_xz[i], episode.start_position, episode.start_rotation
            )
            actions.append(
                {
                    "action": int(out.actions[i]),
                    "action_args": {"predicted_waypoints": world.astype(np.float32)},
                }
            )
            if self.views[i] is not None:
                self._picture(observations, out, i, str(episode.episode_id), steps[i])
        return actions

    def _episode_view(self, i: int, episode: Any, observations: dict) -> EpisodeView:
        """The episode's fixed picture parts: its house map (from env ``i``'s worker) and instruction tokens."""
        assert self.envs is not None
        ids, mask = observations[INSTRUCTION][i].cpu().numpy()
        tokenizer = get_tokenizer(self.policy.model.config.text_encoder_name_or_path)
        tokens = tokenizer.convert_ids_to_tokens(ids[mask.astype(bool)].tolist())
        return EpisodeView.of(self.envs.call_at(i, "scene_map"), episode, tokens)

    def _picture(self, observations: dict, out: Any, i: int, episode_id: str, step: int) -> None:
        gt = (
            observations[REFERENCE_WAYPOINTS][i].cpu().numpy()
            if REFERENCE_WAYPOINTS in observations
            else None
        )
        states = self.states[i]
        path = np.asarray([s["position"] for s in states], dtype=np.float64)
        yaw = yaw_from_quaternion_coeffs(np.asarray(states[-1]["rotation"], dtype=np.float64))
        pose = np.array([path[-1, 0], path[-1, 2], yaw])
        view = self.views[i]
        assert view is not None
        image = step_picture(
            observations[RGB][i].cpu().numpy(),
            out.extras["outputs"],
            out.extras["decoded"],
            i,
            self.policy.geometry,
            gt,
            view,
            path,
            pose,
            step,
            observations[GT_SEMANTIC_MAP][i].cpu().numpy() if GT_SEMANTIC_MAP in observations else None,
        )
        self.frames.add(episode_id, image)

    def after_step(self, infos: list[dict]) -> None:
        if self.record_states or self.frames is not None:
            for i, info in enumerate(infos):
                self.states[i].append(info[AGENT_STATE_KEY])

    def end_episode(self, i: int, episode: Any, info: dict, stopped: bool) -> None:
        info = {k: v for k, v in info.items() if k != AGENT_STATE_KEY}
        self.finished(str(episode.episode_id), info, self.states[i], stopped)

    def finished(self, episode_id: str, info: dict, states: list[dict], stopped: bool) -> None:
        """What to keep of a finished episode (subclasses)."""

    def drop_env(self, i: int) -> None:
        self.policy.pause([j for j in range(self.policy.num_envs) if j != i])
        del self.states[i], self.views[i]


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
        settings_key: str,
    ) -> None:
        super().__init__(policy, frames)
        self.episodes_path, self.done, self.settings_key = episodes_path, done, settings_key
        self.writer, self.ckpt_id, self.video_option = writer, ckpt_id, video_option

    def finished(self, episode_id: str, info: dict, states: list[dict], stopped: bool) -> None:
        metrics = scalar_metrics(info)
        self.done[episode_id] = metrics
        record = {"episode_id": episode_id, "metrics": metrics, "settings_key": self.settings_key}
        with open(self.episodes_path, "a") as f:
            f.write(json.dumps(record) + "\n")
        if self.frames is not None:
            self.frames.finish(episode_id, self.writer, self.ckpt_id, self.video_option)


def read_jsonl(path: Path, key: str, settings_key: str | None = None) -> dict[str, Any]:
    """``{record["episode_id"]: record[key]}`` of a per-episode jsonl file (empty when it does not exist); with
    ``settings_key`` only the records written under those settings."""
    out: dict[str, Any] = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            if line.strip():
                record = json.loads(line)
                if settings_key is None or record.get("settings_key") == settings_key:
                    out[record["episode_id"]] = record[key]
    return out


def rank_file(path: Path, rank: int, world_size: int) -> Path:
    """Where rank ``rank`` of a distributed run appends its per-episode records: ``path`` itself in a single
    process, ``<stem>.rank<r>.jsonl`` beside it otherwise (no two processes append to one file)."""
    return path if world_size == 1 else path.with_name(f"{path.stem}.rank{rank}{path.suffix}")


def read_rank_files(path: Path, key: str, settings_key: str | None = None) -> dict[str, Any]:
    """:func:`read_jsonl` of ``path`` and of every rank's file beside it (a run resumed with another number of
    processes still skips what any of them finished)."""
    out = read_jsonl(path, key, settings_key)
    for part in sorted(path.parent.glob(f"{path.stem}.rank*{path.suffix}")):
        out.update(read_jsonl(part, key, settings_key))
    return out


def evaluation_settings(config: Any, checkpoint_path: str, checkpoint: dict, device: torch.device) -> dict:
    """Everything an evaluation's numbers depend on besides the dataset (``config`` has the checkpoint's
    model merged in). Its hash (:func:`settings_key`) keys the stats file and the per-episode records."""
    hb, cm2 = config.habitat_baselines, config.cm2
    return {
        "checkpoint": {
            "file": os.path.basename(checkpoint_path),
            "weights_sha256": weights_sha256(checkpoint),
        },
        "split": str(hb.eval.split),
        "test_episode_count": int(hb.test_episode_count),
        "max_episode_steps": int(config.habitat.environment.max_episode_steps),
        "controller": OmegaConf.to_container(cm2.controller, resolve=True),
        "precision": str(resolve_precision(cm2.eval.precision, device, "cm2.eval.precision")),
        "model": OmegaConf.to_container(cm2.model, resolve=True),
        "semantics": semantics_source(config),
    }


def settings_key(settings: dict) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]


def _set_aside(stats_path: Path, stats: dict, settings: dict) -> None:
    """Keep the stats of other settings beside, under their own key, before they are evaluated again."""
    aside = stats_path.with_name(f"{stats_path.stem}.settings-{stats.get('settings_key', 'unknown')}.json")
    os.replace(stats_path, aside)
    before = stats.get("settings", {})
    changed = sorted(k for k in settings if before.get(k) != settings[k])
    logger.info(
        f"{stats_path}: other evaluation settings than before; the earlier stats are in {aside} ({changed})"
    )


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
    config = with_checkpoint_model(config, checkpoint)
    settings = evaluation_settings(config, checkpoint_path, checkpoint, device)
    key = settings_key(settings)
    # Distributed (torchrun / SLURM): each rank runs its share of the episodes; rank 0 decides, merges, writes.
    rank, world_size = distributed_ranks()
    previous = None
    if rank == 0 and stats_path.is_file():
        previous = json.loads(stats_path.read_text())
        if previous.get("settings_key") != key:
            _set_aside(stats_path, previous, settings)
            previous = None
    previous = from_rank0(previous)
    if previous is not None:
        if rank == 0:
            logger.info(f"{checkpoint_path}: already evaluated ({stats_path})")
        return previous
    cfg = eval_config(config, split, policy_only=not config.cm2.eval.save_frames)
    check_sensor_geometry(cfg)
    wanted = split_episode_ids(cfg, int(hb.test_episode_count))
    done = read_rank_files(episodes_path, "metrics", key)
    todo = [e for e in episode_share(wanted, rank, world_size) if e not in done]
    episodes_path = rank_file(episodes_path, rank, world_size)
    out_dir.mkdir(parents=True, exist_ok=True)
    if todo:
        n_env = min(int(hb.num_environments), len({e.scene_id for e in dataset_episodes(cfg)}), len(todo))
        policy = CM2Policy.from_config(config, device=device, num_envs=max(n_env, 1))
        policy.load_checkpoint(checkpoint_path, checkpoint)
        frames = None
        if config.cm2.eval.save_frames:
            frames = EpisodeFrames(
                Path(hb.video_dir) / f"ckpt{ckpt_id}_{split}",
                int(config.cm2.eval.max_frame_episodes),
                int(hb.video_fps),
            )
        agent = EvaluationAgent(
            policy, episodes_path, done, frames, writer, ckpt_id, list(hb.eval.video_option), key
        )
        t0 = time.time()
        run_episodes(cfg, todo, agent, desc=f"eval ckpt {ckpt_id}")
        logger.info(f"evaluated {len(todo)} episodes in {time.time() - t0:.1f} s")
    done = gather_episode_results(done)
    stats = aggregate([done[e] for e in wanted if e in done])
    stats.update(
        {
            "checkpoint": checkpoint_path,
            "checkpoint_id": ckpt_id,
            "update": int(extra.get("update", 0)),
            "split": split,
            "settings": settings,
            "settings_key": key,
        }
    )
    if rank != 0:
        return stats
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
    out_dir = Path(config.cm2.eval.output_dir)
    rank = distributed_ranks()[0]
    lock = lock_file_of(out_dir)  # beside the folder, as every output folder's; rank 0's excludes another run
    if rank > 0:
        lock = lock.with_name(f"{lock.name}.rank{rank}")
    with folder_lock(lock, f"evaluation output folder {out_dir} (cm2.eval.output_dir)"):
        return _evaluate_checkpoints_locked(config, device)


def _evaluate_checkpoints_locked(config: Any, device: torch.device) -> list[dict[str, Any]]:
    hb = config.habitat_baselines
    path = hb.eval_ckpt_path_dir
    results = []
    # TensorBoard: rank 0 alone (it has the merged numbers).
    rank = distributed_ranks()[0]
    with get_writer(config, flush_secs=30) if rank == 0 else TensorboardWriter("") as writer:
        if os.path.isfile(path):
            return [evaluate_checkpoint(config, path, writer, device)]
        if not os.path.isdir(path):
            raise FileNotFoundError(
                f"habitat_baselines.eval_ckpt_path_dir {path!r} is neither a checkpoint nor a "
                "folder of checkpoints"
            )
        evaluated: set[str] = set()
        damaged: list[str] = []
        while True:
            # Rank 0's listing on every rank: a checkpoint written while the ranks list the folder must not
            # give them different lists (and so different collectives).
            pending = from_rank0([p for p in list_checkpoints(path) if p not in evaluated])
            for p in pending:
                try:
                    results.append(evaluate_checkpoint(config, p, writer, device))
                except CheckpointError as err:  # one bad file must not cost the others their evaluation
                    logger.error(f"skipping {p}: {err}")
                    damaged.append(str(err))
                evaluated.add(p)
            if not config.cm2.eval.poll_new_checkpoints or len(evaluated) >= int(hb.num_checkpoints):
                break
            time.sleep(10)
        if not evaluated:
            raise FileNotFoundError(
                f"no ckpt.<id>.pth checkpoints in {path!r} (habitat_baselines.eval_ckpt_path_dir)"
            )
        if damaged:
            raise CheckpointError(
                f"{len(damaged)} of {len(evaluated)} checkpoints in {path!r} were skipped, the others were "
                "evaluated:\n  " + "\n  ".join(damaged)
            )
    return results


__all__ = [
    "EvaluationAgent",
    "PolicyAgent",
    "eval_config",
    "evaluate_checkpoint",
    "evaluate_checkpoints",
    "evaluation_settings",
    "settings_key",
    "with_checkpoint_model",
]
