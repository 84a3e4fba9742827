"""Training-data collection along the reference paths, in parallel habitat VectorEnvs.

Each train episode is replayed with the actions of ``{split}_gt.json.gz`` (``cm2.data.path_source=gt_actions``)
or driven by the greedy geodesic follower along its reference path (``follower``). Per env a
:class:`~habitat_extensions.task.mapping.GlobalMap` accumulates the occupancy input; chi_hat comes from the pretrained
RGB segmenter (or the GT projected semantics with ``cm2.segmenter.use_gt_semantics``). Whole episodes are written
with their completion records in one LMDB transaction (:class:`~cm2_habitat.data.store.SampleStore`), so a
killed collection resumes where it stopped. Also: RGB + semantic frames for the segmenter pretraining.
"""

from __future__ import annotations

import gzip
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tqdm
from habitat import logger
from habitat.config import read_write
from habitat_baselines.utils.common import batch_obs
from omegaconf import OmegaConf

from cm2_habitat.envs import construct_envs, dataset_episodes
from cm2_habitat.policy import (
    GT_OCCUPANCY_MAP,
    GT_SEMANTIC_MAP,
    INSTRUCTION,
    REFERENCE_WAYPOINTS,
    RELATIVE_POSE,
    ObservationMapper,
    load_segmenter,
)
from habitat_extensions.conventions import Action, MapGeometry
from habitat_extensions.task.mapping import CameraIntrinsics

from .store import SampleStore, describe

SEMANTIC_FRAME = (
    "semantic_frame"  # per-pixel CM2 class ids of the semantic camera (habitat_extensions.task.sensors)
)


def split_config(config: Any, split: str) -> Any:
    """A copy of ``config`` on ``split``, with a fixed, non-repeating episode order (no shuffling, no scene
    switching by step count): collection and evaluation each run every episode exactly once."""
    cfg = config.copy()
    with read_write(cfg):
        cfg.habitat.dataset.split = split
        # Workers see only ``habitat.*`` (RLEnv takes that subtree): resolve ${cm2.*} interpolations here
        # (after setting the split, which measures such as ndtw interpolate).
        OmegaConf.resolve(cfg)
        it = cfg.habitat.environment.iterator_options
        it.shuffle = False
        it.group_by_scene = True
        it.max_scene_repeat_episodes = -1
        it.max_scene_repeat_steps = -1
        # habitat's InstructionSensor returns a raw string that batch_obs cannot batch; instruction_tokens
        # carries the instruction instead.
        cfg.habitat.task.lab_sensors = {
            k: v for k, v in cfg.habitat.task.lab_sensors.items() if v.type != "InstructionSensor"
        }
    return cfg


def gt_file_path(config: Any, split: str) -> Path:
    data_path = config.habitat.dataset.data_path.format(split=split)
    return Path(data_path.replace(".json.gz", "_gt.json.gz"))


def load_gt_actions(config: Any, split: str) -> dict[str, list[int]]:
    path = gt_file_path(config, split)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} (the reference actions of split {split!r}) does not exist; use "
            "cm2.data.path_source=follower to follow the reference paths with the greedy follower instead"
        )
    with gzip.open(path, "rt") as f:
        gt = json.load(f)
    return {str(k): [int(a) for a in v["actions"]] for k, v in gt.items()}


def camera_of(config: Any) -> CameraIntrinsics:
    return CameraIntrinsics.from_sensor_config(
        config.habitat.simulator.agents.main_agent.sim_sensors.depth_sensor
    )


def _select_episodes(config: Any, split: str, num_episodes: int) -> list[str]:
    ids = sorted(str(e.episode_id) for e in dataset_episodes(split_config(config, split)))
    return ids[:num_episodes] if num_episodes > 0 else ids


class _Driver:
    """Chooses the reference-path action of every env (replayed GT actions or the follower)."""

    def __init__(self, source: str, gt: dict[str, list[int]] | None) -> None:
        if source not in ("gt_actions", "follower"):
            raise ValueError(f"cm2.data.path_source must be 'gt_actions' or 'follower', got {source!r}")
        self.source, self.gt = source, gt

    def actions(self, envs: Any, episode_ids: list[str], steps: list[int], max_steps: int) -> list[int]:
        if self.source == "follower":
            out = envs.call(["follower_action"] * envs.num_envs)
        else:
            out = []
            for eid, t in zip(episode_ids, steps):
                acts = self.gt[eid]
                out.append(acts[t] if t < len(acts) else int(Action.STOP))
        return [int(Action.STOP) if t + 1 >= max_steps else a for a, t in zip(out, steps)]


def _run_episodes(
    config: Any,
    split: str,
    episode_ids: list[str],
    on_step,
    on_episode_end,
    max_steps: int,
    source: str,
    desc: str,
    setup=None,
    stop=None,
) -> None:
    """Drive every episode of ``episode_ids`` once along its reference path; callbacks get batched observations."""
    gt = load_gt_actions(config, split) if source == "gt_actions" else None
    cfg = split_config(config, split)
    envs = construct_envs(cfg, episode_ids=episode_ids, shuffle_scenes=False)
    try:
        if setup is not None:
            setup(envs)
        remaining = list(envs.number_of_episodes)
        driver = _Driver(source, gt)
        observations = envs.reset()
        current = [str(e.episode_id) for e in envs.current_episodes()]
        steps = [0] * envs.num_envs
        first = [True] * envs.num_envs
        bar = tqdm.tqdm(total=sum(remaining), desc=desc, dynamic_ncols=True)
        while envs.num_envs > 0:
            batch = batch_obs(observations)
            on_step(batch, current, steps, torch.tensor(first))
            if stop is not None and stop():  # enough collected: end the in-flight episodes here
                for i in range(envs.num_envs):
                    on_episode_end(i, current[i], {})
                break
            actions = driver.actions(envs, current, steps, max_steps)
            outputs = envs.step(actions)
            observations = [o[0] for o in outputs]
            dones = [o[2] for o in outputs]
            first = list(dones)
            steps = [0 if d else t + 1 for d, t in zip(dones, steps)]
            finished = [i for i, d in enumerate(dones) if d]
            if finished:
                for i in finished:
                    on_episode_end(i, current[i], outputs[i][3])
                    remaining[i] -= 1
                    bar.update(1)
                new = [str(e.episode_id) for e in envs.current_episodes()]
                current = [new[i] if dones[i] else current[i] for i in range(len(current))]
                for i in sorted((i for i in finished if remaining[i] <= 0), reverse=True):
                    envs.pause_at(i)
                    on_episode_end(i, None, None)  # tells the caller to drop env i's state
                    for lst in (remaining, current, steps, first, observations):
                        del lst[i]
        bar.close()
    finally:
        envs.close()


def collect_training_data(config: Any) -> dict[str, Any]:
    """Fill ``cm2.data.store_path`` with the samples of every (remaining) episode of ``cm2.data.split``."""
    from cm2_habitat.configs import model_config

    dc, variant = config.cm2.data, config.cm2.model.variant
    geometry = MapGeometry(size=int(config.cm2.model.map_size))
    model_config(config.cm2)  # validates the model settings before any collecting
    wanted = _select_episodes(config, dc.split, int(dc.num_episodes))
    store = SampleStore(
        dc.store_path, map_size_gb=float(dc.lmdb_map_size_gb), compression_level=int(dc.compression_level)
    )
    done = store.completed()
    todo = [e for e in wanted if e not in done]
    if not todo:
        store.close()
        stats = describe(dc.store_path)
        logger.info(f"sample store {dc.store_path} is complete: {stats}")
        return stats
    use_gt = bool(config.cm2.segmenter.use_gt_semantics) or variant == "cm2_gt"
    device = torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")
    segmenter = None if use_gt else load_segmenter(config.cm2, device)
    store.write_meta(
        {
            "split": dc.split,
            "variant": variant,
            "use_gt_semantics": use_gt,
            "map_size": geometry.size,
            "path_source": dc.path_source,
            "every_n_steps": int(dc.every_n_steps),
        }
    )
    logger.info(f"collecting {len(todo)} episodes ({len(done)} already stored) into {dc.store_path}")
    mapper: ObservationMapper | None = None  # made on the first step, once the number of workers is known
    per_env: list[dict[str, Any]] = []
    pending: list[tuple] = []
    totals = {"samples": 0, "bytes": 0, "t0": time.time()}

    def on_step(batch: dict, current: list[str], steps: list[int], first: torch.Tensor) -> None:
        nonlocal mapper
        if mapper is None:
            mapper = ObservationMapper(
                len(current),
                camera_of(config),
                geometry,
                segmenter,
                use_gt,
                device,
                segmenter_downsample=int(config.cm2.segmenter.input_downsample),
            )
            per_env.extend({"samples": [], "episode": None} for _ in current)
        if mapper.global_map.num_envs != len(current):  # paused envs' state is dropped in on_episode_end
            raise RuntimeError("mapping state out of sync with the vector env")
        maps = mapper.step(batch, first)
        for i, t in enumerate(steps):
            if first[i]:
                tokens = batch[INSTRUCTION][i].cpu().numpy()
                n = int(tokens[1].sum())
                per_env[i] = {
                    "samples": [],
                    "episode": {
                        "instruction_ids": tokens[0, :n].astype(np.int64),
                        "instruction_mask": tokens[1, :n].astype(np.uint8),
                    },
                }
            if t % int(dc.every_n_steps):
                continue
            sample = {
                "gt_semantic": batch[GT_SEMANTIC_MAP][i].cpu().numpy().astype(np.uint8),
                "gt_occupancy": batch[GT_OCCUPANCY_MAP][i].cpu().numpy().astype(np.uint8),
                "waypoints": batch[REFERENCE_WAYPOINTS][i].cpu().numpy().astype(np.float32),
                "relative_pose": batch[RELATIVE_POSE][i].cpu().numpy().astype(np.float32),
            }
            if variant == "cm2":
                sample["occupancy_input"] = maps["occupancy_input"][i].cpu().numpy()
                sample["semantic_projection"] = maps["semantic_projection"][i].cpu().numpy()
            per_env[i]["samples"].append(sample)

    def flush() -> None:
        if pending:
            totals["bytes"] += store.write_episodes(pending)
            pending.clear()

    def on_episode_end(i: int, episode_id: str | None, info: dict | None) -> None:
        if episode_id is None:  # env i paused
            del per_env[i]
            keep = [j for j in range(mapper.global_map.num_envs) if j != i]
            mapper.global_map.occupancy = mapper.global_map.occupancy[keep]
            mapper.global_map.num_envs = len(keep)
            return
        state = per_env[i]
        if state["episode"] is None or not state["samples"]:
            return
        totals["samples"] += len(state["samples"])
        pending.append(
            (
                episode_id,
                state["episode"],
                state["samples"],
                {"success": float((info or {}).get("success", float("nan")))},
            )
        )
        per_env[i] = {"samples": [], "episode": None}
        if len(pending) >= int(dc.episodes_per_commit):
            flush()

    try:
        _run_episodes(
            config,
            dc.split,
            todo,
            on_step,
            on_episode_end,
            int(dc.max_steps_per_episode),
            dc.path_source,
            "collect",
        )
    finally:
        flush()
        store.close()
    elapsed = time.time() - totals["t0"]
    stats = describe(dc.store_path)
    stats["samples_per_s"] = totals["samples"] / max(elapsed, 1e-9)
    stats["collected_samples"] = totals["samples"]
    logger.info(
        f"collected {totals['samples']} samples in {elapsed:.1f} s ({stats['samples_per_s']:.1f}/s); "
        f"store: {stats}"
    )
    return stats


def collect_frames(config: Any) -> dict[str, Any]:
    """RGB (+ depth) frames with per-pixel CM2 class ids along train reference paths, for the segmenter."""
    seg, dc = config.cm2.segmenter, config.cm2.data
    store = SampleStore(seg.frames_path, map_size_gb=float(dc.lmdb_map_size_gb))
    done = store.completed()
    have = sum(r["num_samples"] for r in done.values())
    if have >= int(seg.num_frames):
        store.close()
        return describe(seg.frames_path)
    every = max(1, int(seg.frame_every_n_steps))
    ids = _select_episodes(config, dc.split, -1)
    # Spread the frame budget over episodes: about num_frames / (frames per episode) of them.
    todo = [e for e in ids if e not in done]
    per_env: dict[int, list] = {}
    count = {"frames": have}

    def on_step(batch: dict, current: list[str], steps: list[int], first: torch.Tensor) -> None:
        if SEMANTIC_FRAME not in batch:
            raise KeyError(
                f"segmenter frames need the {SEMANTIC_FRAME!r} observation (habitat_extensions.task.sensors)"
            )
        for i, t in enumerate(steps):
            if first[i]:
                per_env[i] = []
            if t % every == 0 and count["frames"] < int(seg.num_frames):
                frame = {
                    "rgb": batch["rgb"][i].cpu().numpy().astype(np.uint8),
                    "label": batch[SEMANTIC_FRAME][i].cpu().numpy().astype(np.uint8).squeeze(),
                }
                if seg.use_depth:
                    frame["depth"] = batch["depth"][i].cpu().numpy().astype(np.float16)
                per_env[i].append(frame)
                count["frames"] += 1

    def on_episode_end(i: int, episode_id: str | None, info: dict | None) -> None:
        if episode_id is None:
            keys = sorted(per_env)
            for k in keys:
                if k > i:
                    per_env[k - 1] = per_env.pop(k)
                elif k == i:
                    per_env.pop(k)
            return
        frames = per_env.get(i) or []
        if frames:
            store.write_episodes([(episode_id, {}, frames, {})])
        per_env[i] = []

    # Frames are cheap to skip past: run only as many episodes as the budget needs (~episode length / every).
    needed = max(1, int(np.ceil((int(seg.num_frames) - have) / max(1, 60 // every))))
    try:
        _run_episodes(
            config,
            dc.split,
            todo[:needed],
            on_step,
            on_episode_end,
            int(dc.max_steps_per_episode),
            dc.path_source,
            "frames",
            setup=lambda envs: envs.call(["enable_semantic_frames"] * envs.num_envs),
            stop=lambda: count["frames"] >= int(seg.num_frames),
        )
    finally:
        store.close()
    return describe(seg.frames_path)


__all__ = ["collect_frames", "collect_training_data", "load_gt_actions", "split_config"]
