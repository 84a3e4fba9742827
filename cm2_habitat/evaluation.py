"""Evaluation of CM2 checkpoints over VectorEnvs, and leaderboard inference.

- :func:`evaluate_checkpoints`: ``habitat_baselines.eval_ckpt_path_dir`` is one checkpoint or a folder of
  ``ckpt.<id>.pth`` (every one is evaluated, in id order; with ``cm2.eval.poll_new_checkpoints`` the loop waits
  for new ones until ``habitat_baselines.num_checkpoints`` are done, else it exits when none is left).
  Resumable: per-episode metrics are appended to ``episodes_ckpt<id>_<split>.jsonl`` as episodes finish
  (a restart skips them) and a checkpoint whose ``stats_ckpt<id>_<split>.json`` exists is skipped.
  Aggregates (TL, NE, OS, SR, SPL, nDTW, SDTW, PCW) go to that JSON (atomic) and to TensorBoard.
- :func:`run_inference`: a split without goals (``test``) -> the VLN-CE leaderboard predictions file
  ``{episode_id: [{"position", "heading", "stop"}, ...]}``; element 0 is the start state, then one per step.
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
import tqdm
from habitat import logger
from habitat.config import read_write
from habitat_baselines.common.tensorboard_utils import TensorboardWriter, get_writer
from habitat_baselines.utils.common import batch_obs
from omegaconf import OmegaConf

from cm2_habitat.data.collect import split_config
from cm2_habitat.envs import AGENT_STATE_KEY, construct_envs, dataset_episodes
from cm2_habitat.policy import CM2Policy, episode_to_world_xyz
from cm2_habitat.trainer import list_checkpoints, load_checkpoint_file
from habitat_extensions.conventions import Action, MapGeometry, heading_from_yaw, yaw_from_quaternion_coeffs
from habitat_extensions.semantics import CM2_CLASS_COLORS
from habitat_extensions.utils import atomic_write_json

# Reported name -> habitat measure uuid.
METRICS = {
    "TL": "path_length",
    "NE": "distance_to_goal",
    "OS": "oracle_success",
    "SR": "success",
    "SPL": "spl",
    "nDTW": "ndtw",
    "SDTW": "sdtw",
    "PCW": "pcw",
    "steps": "steps_taken",
    "oracle_NE": "oracle_navigation_error",
}
# Lab sensors the policy itself needs (the others only feed training).
POLICY_SENSORS = ("relative_pose", "instruction_tokens")


def _scalar_metrics(info: dict) -> dict[str, float]:
    out = {}
    for k, v in info.items():
        if isinstance(v, (int, float, np.floating, np.integer, bool)):
            out[k] = float(v)
    return out


def aggregate(episodes: list[dict[str, float]]) -> dict[str, Any]:
    """Means of the per-episode metrics (NaN/inf values are excluded and counted, never averaged in)."""
    stats: dict[str, Any] = {"num_episodes": len(episodes)}
    for name, uuid in METRICS.items():
        values = np.array([e[uuid] for e in episodes if uuid in e], dtype=np.float64)
        if values.size == 0:
            continue
        finite = np.isfinite(values)
        stats[name] = float(values[finite].mean()) if finite.any() else float("nan")
        if (~finite).any():
            stats[f"{name}_nonfinite_episodes"] = int((~finite).sum())
    return stats


def _eval_config(config: Any, split: str, policy_only: bool) -> Any:
    cfg = split_config(config, split)
    with read_write(cfg):
        if policy_only:
            needed = set(POLICY_SENSORS)
            if config.cm2.model.variant == "cm2_gt":
                needed.add("gt_semantic_map")
            if config.cm2.segmenter.use_gt_semantics:
                needed.add("projected_semantics")
            cfg.habitat.task.lab_sensors = {
                k: v for k, v in cfg.habitat.task.lab_sensors.items() if k in needed
            }
    return cfg


def _policy_for(config: Any, checkpoint: dict, num_envs: int, device: torch.device) -> Any:
    """The policy built with the checkpoint's model settings (``habitat_baselines.eval.use_ckpt_config``)."""
    cfg = config
    if config.habitat_baselines.eval.use_ckpt_config and "cm2" in checkpoint["config"]:
        cfg = config.copy()
        with read_write(cfg):
            cfg.cm2.model = OmegaConf.merge(cfg.cm2.model, checkpoint["config"]["cm2"]["model"])
    return CM2Policy.from_config(cfg, device=device, num_envs=num_envs)


class _Frames:
    """Per-episode pictures: RGB | predicted semantic map + waypoints | cross-modal attention | top-down path."""

    def __init__(self, out_dir: Path, max_episodes: int, fps: int) -> None:
        self.out_dir, self.max_episodes, self.fps = out_dir, max_episodes, fps
        self.frames: dict[str, list[np.ndarray]] = {}
        self.done = 0

    def add(self, episode_id: str, image: np.ndarray) -> None:
        if self.done < self.max_episodes:
            self.frames.setdefault(episode_id, []).append(image)

    def finish(self, episode_id: str, writer: TensorboardWriter, step: int, video_option: list[str]) -> None:
        frames = self.frames.pop(episode_id, None)
        if not frames:
            return
        import imageio.v2 as imageio

        self.done += 1
        if "disk" in video_option or not video_option:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            imageio.mimsave(self.out_dir / f"episode_{episode_id}.gif", frames, duration=1.0 / self.fps)
            imageio.imwrite(self.out_dir / f"episode_{episode_id}_last.png", frames[-1])
        if "tensorboard" in video_option:
            writer.add_video_from_np_images(f"episode_{episode_id}", step, frames, fps=self.fps)


def _colorize(ids: np.ndarray) -> np.ndarray:
    return CM2_CLASS_COLORS[np.clip(ids, 0, len(CM2_CLASS_COLORS) - 1)]


def _draw_points(image: np.ndarray, rc: np.ndarray, color: tuple[int, int, int], radius: int = 2) -> None:
    h, w = image.shape[:2]
    for r, c in np.asarray(rc).reshape(-1, 2):
        if not (math.isfinite(r) and math.isfinite(c)):
            continue
        r0, c0 = int(r), int(c)
        image[
            max(r0 - radius, 0) : min(r0 + radius + 1, h), max(c0 - radius, 0) : min(c0 + radius + 1, w)
        ] = color


def step_picture(
    rgb: np.ndarray,
    outputs: dict,
    decoded: Any,
    index: int,
    geometry: MapGeometry,
    gt_waypoints: np.ndarray | None,
    trajectory_episode: list[np.ndarray],
) -> np.ndarray:
    """One frame (uint8 HxWx3) for the episode pictures."""
    size = geometry.size
    if "semantic_logits" in outputs:
        sem = _colorize(outputs["semantic_logits"][index].argmax(0).cpu().numpy())
    else:
        sem = np.full((size, size, 3), 255, dtype=np.uint8)
    sem = sem.copy()
    _draw_points(sem, decoded.map_rc[index].cpu().numpy(), (220, 20, 20))
    if gt_waypoints is not None:
        _draw_points(sem, gt_waypoints[:, :2], (20, 200, 20), radius=1)
    _draw_points(sem, np.array([[size / 2, size / 2]]), (0, 0, 0), radius=2)
    attention = outputs.get("path_attention")
    if attention is not None:
        att = attention[index].mean(-1).cpu().numpy()  # (N,) mean over instruction tokens
        side = round(math.sqrt(att.size))
        att = att.reshape(side, side)
        att = (att - att.min()) / max(att.max() - att.min(), 1e-9)
        att = np.kron(att, np.ones((size // side, size // side)))
        att_img = (np.stack([att, att * 0.3, 1 - att], -1) * 255).astype(np.uint8)
    else:
        att_img = np.zeros((size, size, 3), dtype=np.uint8)
    # Top-down path in the episode frame (start at the centre, 10 cm per pixel).
    top = np.full((size, size, 3), 255, dtype=np.uint8)
    if trajectory_episode:
        xz = np.stack(trajectory_episode)
        _draw_points(
            top, np.stack([size / 2 + xz[:, 1] / 0.1, size / 2 + xz[:, 0] / 0.1], 1), (30, 30, 200), 1
        )
    tiles = [sem, att_img, top]
    rgb_img = np.asarray(rgb, dtype=np.uint8)
    if rgb_img.shape[0] != size:
        idx = (np.arange(size) * rgb_img.shape[0] / size).astype(int)
        jdx = (np.arange(size) * rgb_img.shape[1] / size).astype(int)
        rgb_img = rgb_img[idx][:, jdx]
    return np.concatenate([rgb_img[..., :3], *tiles], axis=1)


def training_example_image(batch: dict, outputs: dict, geometry: MapGeometry) -> np.ndarray:
    """TensorBoard picture of the first training sample: GT map | predicted map | predicted vs GT waypoints."""
    from cm2_habitat.models import decode_waypoints

    gt = _colorize(batch["semantic_target"][0].cpu().numpy())
    if "semantic_logits" in outputs:
        pred = _colorize(outputs["semantic_logits"][0].detach().argmax(0).cpu().numpy())
    else:
        pred = gt.copy()
    pred = pred.copy()
    decoded = decode_waypoints(outputs["waypoint_heatmaps"][:1].detach(), geometry)
    _draw_points(pred, decoded.map_rc[0].cpu().numpy(), (220, 20, 20))
    _draw_points(pred, batch["waypoint_rc"][0].cpu().numpy() * geometry.heatmap_downsample, (20, 200, 20), 1)
    return np.concatenate([gt, pred], axis=1)


def _start_state(episode: Any) -> dict:
    return {
        "position": [float(v) for v in episode.start_position],
        "rotation": [float(v) for v in episode.start_rotation],
    }


def run_episodes(
    config: Any,
    policy: CM2Policy,
    cfg: Any,
    episode_ids: list[str],
    on_episode,
    record_states: bool = False,
    frames: _Frames | None = None,
    desc: str = "eval",
) -> None:
    """Run every episode in ``episode_ids`` once with the policy; ``on_episode(id, info, states, stopped)``.

    states (with ``record_states``): the start state, then the agent state after every step (from the step's
    info, taken in the worker before its auto-reset).
    """
    envs = construct_envs(cfg, episode_ids=episode_ids, shuffle_scenes=False)
    try:
        remaining = list(envs.number_of_episodes)
        if policy.num_envs != envs.num_envs:
            policy.pause(list(range(envs.num_envs)))
        observations = envs.reset()
        not_done = torch.zeros(envs.num_envs, 1, dtype=torch.bool)
        full = envs.call(["current_episode"] * envs.num_envs, [{"all_info": True}] * envs.num_envs)
        states = [[_start_state(e)] for e in full]
        trajectories: list[list[np.ndarray]] = [[] for _ in range(envs.num_envs)]
        bar = tqdm.tqdm(total=sum(remaining), desc=desc, dynamic_ncols=True)
        while envs.num_envs > 0:
            batch = batch_obs(observations)
            out = policy.act(batch, masks=not_done)
            actions = []
            for i in range(envs.num_envs):
                world = episode_to_world_xyz(
                    out.waypoints_episode_xz[i], full[i].start_position, full[i].start_rotation
                )
                actions.append(
                    {
                        "action": int(out.actions[i]),
                        "action_args": {"predicted_waypoints": world.astype(np.float32)},
                    }
                )
                trajectories[i].append(batch["relative_pose"][i, :2].cpu().numpy())
                if frames is not None and "rgb" in batch:
                    gt = (
                        batch["reference_waypoints"][i].cpu().numpy()
                        if "reference_waypoints" in batch
                        else None
                    )
                    frames.add(
                        str(full[i].episode_id),
                        step_picture(
                            batch["rgb"][i].cpu().numpy(),
                            out.extras["outputs"],
                            out.extras["decoded"],
                            i,
                            policy.geometry,
                            gt,
                            trajectories[i],
                        ),
                    )
            results = envs.step(actions)
            observations = [r[0] for r in results]
            dones = [bool(r[2]) for r in results]
            not_done = torch.tensor([[not d] for d in dones], dtype=torch.bool)
            if record_states:
                for i, r in enumerate(results):
                    states[i].append(r[3][AGENT_STATE_KEY])
            finished = [i for i, d in enumerate(dones) if d]
            for i in finished:
                info = {k: v for k, v in results[i][3].items() if k != AGENT_STATE_KEY}
                stopped = int(actions[i]["action"]) == int(Action.STOP)
                on_episode(str(full[i].episode_id), info, states[i], stopped)
                remaining[i] -= 1
                bar.update(1)
            if finished:
                new_full = envs.call(
                    ["current_episode"] * envs.num_envs, [{"all_info": True}] * envs.num_envs
                )
                for i in finished:
                    full[i], trajectories[i], states[i] = new_full[i], [], [_start_state(new_full[i])]
                for i in sorted((i for i in finished if remaining[i] <= 0), reverse=True):
                    envs.pause_at(i)
                    keep = [j for j in range(len(remaining)) if j != i]
                    policy.pause(keep)
                    for lst in (remaining, full, states, trajectories, observations):
                        del lst[i]
                    not_done = not_done[keep]
        bar.close()
    finally:
        envs.close()


def _split_episode_ids(cfg: Any, limit: int) -> list[str]:
    ids = sorted(str(e.episode_id) for e in dataset_episodes(cfg))
    if not ids:
        raise ValueError(
            f"split {cfg.habitat.dataset.split!r} of {cfg.habitat.dataset.data_path} has no episodes"
        )
    return ids[:limit] if limit > 0 else ids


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
    cfg = _eval_config(config, split, policy_only=not config.cm2.eval.save_frames)
    wanted = _split_episode_ids(cfg, int(hb.test_episode_count))
    done: dict[str, dict] = {}
    if episodes_path.is_file():
        for line in episodes_path.read_text().splitlines():
            if line.strip():
                record = json.loads(line)
                done[record["episode_id"]] = record["metrics"]
    todo = [e for e in wanted if e not in done]
    out_dir.mkdir(parents=True, exist_ok=True)
    if todo:
        n_env = min(int(hb.num_environments), len({e.scene_id for e in dataset_episodes(cfg)}), len(todo))
        policy = _policy_for(config, checkpoint, max(n_env, 1), device)
        policy.load_checkpoint(checkpoint_path)
        frames = None
        if config.cm2.eval.save_frames:
            frames = _Frames(
                Path(hb.video_dir) / f"ckpt{ckpt_id}_{split}",
                int(config.cm2.eval.max_frame_episodes),
                int(hb.video_fps),
            )

        def on_episode(episode_id: str, info: dict, states: list, stopped: bool) -> None:
            metrics = _scalar_metrics(info)
            done[episode_id] = metrics
            with open(episodes_path, "a") as f:  # one line per finished episode: what a resume skips
                f.write(json.dumps({"episode_id": episode_id, "metrics": metrics}) + "\n")
            if frames is not None:
                frames.finish(episode_id, writer, ckpt_id, list(hb.eval.video_option))

        t0 = time.time()
        run_episodes(config, policy, cfg, todo, on_episode, frames=frames, desc=f"eval ckpt {ckpt_id}")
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
    for name in METRICS:
        if name in stats and math.isfinite(stats[name]):
            writer.add_scalar(f"eval_{split}/{name}", stats[name], step)
    logger.info(
        f"{checkpoint_path} on {split}: " + ", ".join(f"{k} {stats[k]:.3f}" for k in METRICS if k in stats)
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


def run_inference(config: Any, device: torch.device) -> str:
    """Write the VLN-CE leaderboard predictions of ``cm2.inference.split`` (resumable per episode)."""
    inf = config.cm2.inference
    ckpt_path = inf.ckpt_path or config.habitat_baselines.eval_ckpt_path_dir
    if os.path.isdir(ckpt_path):
        found = list_checkpoints(ckpt_path)
        if not found:
            raise FileNotFoundError(f"no ckpt.<id>.pth checkpoints in {ckpt_path!r} for inference")
        ckpt_path = found[-1]
    checkpoint = load_checkpoint_file(ckpt_path)
    cfg = _eval_config(config, inf.split, policy_only=True)
    with read_write(cfg):
        # Test episodes have no goals: keep only measures that do not need them.
        cfg.habitat.task.measurements = {
            k: v for k, v in cfg.habitat.task.measurements.items() if k in ("steps_taken",)
        }
    out_path = Path(inf.predictions_file.format(split=inf.split))
    partial = out_path.with_name(out_path.name + ".partial.jsonl")
    predictions: dict[str, list[dict]] = {}
    if partial.is_file():
        for line in partial.read_text().splitlines():
            if line.strip():
                record = json.loads(line)
                predictions[record["episode_id"]] = record["path"]
    wanted = _split_episode_ids(cfg, int(config.habitat_baselines.test_episode_count))
    todo = [e for e in wanted if e not in predictions]
    if todo:
        n_env = min(int(config.habitat_baselines.num_environments), len(todo))
        policy = _policy_for(config, checkpoint, max(n_env, 1), device)
        policy.load_checkpoint(ckpt_path)
        partial.parent.mkdir(parents=True, exist_ok=True)

        def on_episode(episode_id: str, info: dict, states: list, stopped: bool) -> None:
            path = leaderboard_path(states, stopped)
            predictions[episode_id] = path
            with open(partial, "a") as f:
                f.write(json.dumps({"episode_id": episode_id, "path": path}) + "\n")

        run_episodes(config, policy, cfg, todo, on_episode, record_states=True, desc=f"inference {inf.split}")
    atomic_write_json(out_path, {e: predictions[e] for e in wanted if e in predictions}, sort_keys=True)
    partial.unlink(missing_ok=True)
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
