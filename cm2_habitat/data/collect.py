"""Training-data collection along the reference paths, in parallel habitat VectorEnvs.

Each train episode is replayed with the actions of ``{split}_gt.json.gz`` (``cm2.data.path_source=gt_actions``)
or driven by the greedy geodesic follower along its reference path (``follower``). Per env a
:class:`~habitat_extensions.task.mapping.GlobalMap` accumulates the occupancy input; chi_hat comes from the pretrained
RGB segmenter, in the env workers or in this process (``cm2.segmenter.runs_in``), or the GT projected semantics
with ``cm2.segmenter.use_gt_semantics``. Whole episodes are written
with their completion records in one LMDB transaction (:class:`~cm2_habitat.data.store.SampleStore`), so a
killed collection resumes where it stopped. Also: RGB + semantic frames for the segmenter pretraining.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from habitat import VectorEnv, logger

from cm2_habitat.configs import check_geometry, check_sensor_geometry
from cm2_habitat.episodes import EpisodeAgent, data_episodes, run_episodes, split_config, split_episode_ids
from cm2_habitat.observations import (
    GT_OCCUPANCY_MAP,
    GT_SEMANTIC_MAP,
    INSTRUCTION,
    REFERENCE_WAYPOINTS,
    RELATIVE_POSE,
    SEMANTIC_FRAME,
    ObservationMapper,
    camera_of,
    chi_hat_observation,
    keep_observations,
    main_process_segmenter,
    policy_observations,
    projection_rule,
)
from cm2_habitat.sensors import add_segmenter_sensor
from habitat_extensions.conventions import Action, MapGeometry
from habitat_extensions.utils import folder_lock, lock_file_of

from .dataset import gt_sample_arrays, instruction_arrays
from .ground_truth import load_gt_actions, reference_action
from .store import SampleStore, describe, store_geometry
from .store_settings import check_store_for_collection

# The lab sensors a sample's training targets come from (beside the policy's inputs).
TRAINING_TARGETS = {GT_SEMANTIC_MAP, GT_OCCUPANCY_MAP, REFERENCE_WAYPOINTS}


class ReferencePathDriver:
    """Chooses the reference-path action of every env: the replayed GT actions (``gt_actions``) or the greedy
    follower (``follower``); STOP once an episode reaches ``max_steps``."""

    def __init__(self, config: Any, split: str, source: str, max_steps: int) -> None:
        if source not in ("gt_actions", "follower"):
            raise ValueError(f"cm2.data.path_source must be 'gt_actions' or 'follower', got {source!r}")
        self.source, self.max_steps = source, max_steps
        self.gt = load_gt_actions(config, split) if source == "gt_actions" else None

    def known_actions(self, episodes: list[Any], steps: list[int]) -> list[int] | None:
        """The replayed GT actions, known before the step's observations; None for the follower."""
        if self.gt is None:
            return None
        return [
            reference_action(self.gt[str(e.episode_id)], t, self.max_steps) for e, t in zip(episodes, steps)
        ]

    def actions(self, envs: VectorEnv, episodes: list[Any], steps: list[int]) -> list[int]:
        known = self.known_actions(episodes, steps)
        if known is not None:
            return known
        out = envs.call(["follower_action"] * envs.num_envs)
        return [int(Action.STOP) if t + 1 >= self.max_steps else a for a, t in zip(out, steps)]


class ReferencePathAgent(EpisodeAgent):
    """An agent driven along the reference paths by ``self.driver`` (a :class:`ReferencePathDriver`): replayed
    actions are planned (the loop steps the envs while :meth:`observe` runs), the follower's are asked for after
    observing."""

    driver: ReferencePathDriver
    envs: VectorEnv | None

    def planned_actions(self, episodes: list[Any], steps: list[int]) -> list[Any] | None:
        return self.driver.known_actions(episodes, steps)

    def act(
        self, observations: dict, episodes: list[Any], steps: list[int], first: torch.Tensor
    ) -> list[Any]:
        self.observe(observations, episodes, steps, first)
        return [] if self.should_stop() else self.driver.actions(self.envs, episodes, steps)


class SampleCollector(ReferencePathAgent):
    """Drives the envs along the reference paths and keeps one training sample every ``every_n_steps``; whole
    episodes go to the store ``episodes_per_commit`` at a time."""

    def __init__(
        self,
        config: Any,
        geometry: MapGeometry,
        store: SampleStore,
        segmenter: torch.nn.Module | None,
        device: torch.device,
    ) -> None:
        dc = config.cm2.data
        self.config, self.geometry, self.store = config, geometry, store
        self.segmenter, self.device = segmenter, device
        self.variant, self.every = config.cm2.model.variant, int(dc.every_n_steps)
        self.per_commit = int(dc.episodes_per_commit)
        self.driver = ReferencePathDriver(config, dc.split, dc.path_source, int(dc.max_steps_per_episode))
        self.envs: VectorEnv | None = None
        self.mapper: ObservationMapper | None = None
        self.per_env: list[dict[str, Any]] = []
        self.pending: list[tuple] = []
        self.samples = self.bytes = 0

    def begin(self, envs: VectorEnv) -> None:
        self.envs = envs
        self.mapper = ObservationMapper(
            envs.num_envs,
            camera_of(self.config),
            self.geometry,
            self.segmenter,
            chi_hat_observation(self.config.cm2),
            self.device,
            segmenter_downsample=int(self.config.cm2.segmenter.input_downsample),
            semantic_projection=self.variant == "cm2",
            projection=projection_rule(self.config.cm2),
        )
        self.per_env = [{"samples": [], "episode": None} for _ in range(envs.num_envs)]

    def observe(self, observations: dict, episodes: list[Any], steps: list[int], first: torch.Tensor) -> None:
        if self.mapper.num_envs != len(episodes):  # paused envs' state is dropped in drop_env
            raise RuntimeError("mapping state out of sync with the vector env")
        maps = self.mapper.step(observations, first)
        for i, t in enumerate(steps):
            if first[i]:
                self.per_env[i] = {"samples": [], "episode": self._episode_arrays(observations, i)}
            if t % self.every == 0:
                self.per_env[i]["samples"].append(self._sample(observations, maps, i))

    @staticmethod
    def _episode_arrays(observations: dict, i: int) -> dict[str, np.ndarray]:
        return instruction_arrays(observations[INSTRUCTION][i].cpu().numpy())

    def _sample(self, observations: dict, maps: dict, i: int) -> dict[str, np.ndarray]:
        sample = gt_sample_arrays(
            *(
                observations[k][i].cpu().numpy()
                for k in (GT_SEMANTIC_MAP, GT_OCCUPANCY_MAP, REFERENCE_WAYPOINTS, RELATIVE_POSE)
            )
        )
        if self.variant == "cm2":
            sample["occupancy_input"] = maps["occupancy_input"][i].cpu().numpy()
            sample["semantic_projection"] = maps["semantic_projection"][i].cpu().numpy()
        return sample

    def end_episode(self, i: int, episode: Any, info: dict, stopped: bool) -> None:
        state = self.per_env[i]
        if state["episode"] is None or not state["samples"]:
            return
        self.samples += len(state["samples"])
        success = {"success": float(info.get("success", float("nan")))}
        self.pending.append((str(episode.episode_id), state["episode"], state["samples"], success))
        self.per_env[i] = {"samples": [], "episode": None}
        if len(self.pending) >= self.per_commit:
            self.flush()

    def drop_env(self, i: int) -> None:
        del self.per_env[i]
        self.mapper.keep([j for j in range(self.mapper.num_envs) if j != i])

    def flush(self) -> None:
        if self.pending:
            self.bytes += self.store.write_episodes(self.pending)
            self.pending.clear()


def collect_training_data(config: Any) -> dict[str, Any]:
    """Fill ``cm2.data.store_path`` with the samples of every (remaining) episode of ``cm2.data.split``; one
    collection at a time per store (a second gets a clear error; a killed one's lock is taken over)."""
    path = config.cm2.data.store_path
    with folder_lock(lock_file_of(path), f"sample store {path} (cm2.data.store_path)"):
        return _collect_training_data(config)


def _collect_training_data(config: Any) -> dict[str, Any]:
    dc = config.cm2.data
    geometry = check_sensor_geometry(config)  # validates the model settings before any collecting
    wanted = [str(e.episode_id) for e in data_episodes(config)]
    store = SampleStore(
        dc.store_path, map_size_gb=float(dc.lmdb_map_size_gb), compression_level=int(dc.compression_level)
    )
    meta = store.meta()
    recorded = store_geometry(meta)
    try:  # resuming: never append samples of another geometry or other settings
        if recorded is not None:
            check_geometry(recorded, geometry, f"sample store {dc.store_path}", "cm2.model's")
        settings = check_store_for_collection(meta.get("settings"), config, dc.store_path)
    except ValueError:
        store.close()
        raise
    done = store.completed()
    todo = [e for e in wanted if e not in done]
    if not todo:
        store.close()
        stats = describe(dc.store_path)
        logger.info(f"sample store {dc.store_path} is complete: {stats}")
        return stats
    device = collection_device(config)
    segmenter = main_process_segmenter(config.cm2, device)
    store.write_meta({"settings": settings})  # geometry, semantics source, episodes, sampling
    logger.info(f"collecting {len(todo)} episodes ({len(done)} already stored) into {dc.store_path}")
    collector = SampleCollector(config, geometry, store, segmenter, device)
    t0 = time.time()
    try:
        run_episodes(collection_config(config), todo, collector, desc="collect")
    finally:
        collector.flush()
        store.close()
    elapsed = time.time() - t0
    stats = describe(dc.store_path)
    stats["samples_per_s"] = collector.samples / max(elapsed, 1e-9)
    stats["collected_samples"] = collector.samples
    logger.info(
        f"collected {collector.samples} samples in {elapsed:.1f} s ({stats['samples_per_s']:.1f}/s); "
        f"store: {stats}"
    )
    return stats


def collection_device(config: Any) -> torch.device:
    """Where collection's main process runs the segmenter: GPU ``habitat_baselines.torch_gpu_id``, else the CPU."""
    if torch.cuda.is_available():
        return torch.device("cuda", int(config.habitat_baselines.torch_gpu_id))
    return torch.device("cpu")


def collection_config(config: Any) -> Any:
    """The environments' config for collecting samples of ``cm2.data.split``: the lab sensors and cameras the
    samples are made of (the policy's, :func:`~cm2_habitat.observations.policy_observations`, and the
    training targets'), with ``segmented_semantics`` when the segmenter runs in the workers. The others are
    neither rendered nor computed (with the segmenter: no semantic camera, no ``projected_semantics``)."""
    cfg = add_segmenter_sensor(split_config(config, config.cm2.data.split))
    lab, cameras = policy_observations(config.cm2)
    keep_observations(cfg, lab | TRAINING_TARGETS, cameras)
    return cfg


class FrameCollector(ReferencePathAgent):
    """RGB (+ depth) frames with per-pixel class ids every ``every`` steps, until the store holds ``budget``."""

    def __init__(self, config: Any, store: SampleStore, have: int) -> None:
        seg, dc = config.cm2.segmenter, config.cm2.data
        self.store, self.count, self.budget = store, have, int(seg.num_frames)
        self.every, self.use_depth = max(1, int(seg.frame_every_n_steps)), bool(seg.use_depth)
        self.driver = ReferencePathDriver(config, dc.split, dc.path_source, int(dc.max_steps_per_episode))
        self.envs: VectorEnv | None = None
        self.per_env: list[list[dict]] = []

    def begin(self, envs: VectorEnv) -> None:
        envs.call(["enable_semantic_frames"] * envs.num_envs)
        self.envs, self.per_env = envs, [[] for _ in range(envs.num_envs)]

    def observe(self, observations: dict, episodes: list[Any], steps: list[int], first: torch.Tensor) -> None:
        if SEMANTIC_FRAME not in observations:
            raise KeyError(
                f"segmenter frames need the {SEMANTIC_FRAME!r} observation (cm2_habitat.envs.CM2Env)"
            )
        for i, t in enumerate(steps):
            if first[i]:
                self.per_env[i] = []
            if t % self.every == 0 and self.count < self.budget:
                frame = {
                    "rgb": observations["rgb"][i].cpu().numpy().astype(np.uint8),
                    "label": observations[SEMANTIC_FRAME][i].cpu().numpy().astype(np.uint8).squeeze(),
                }
                if self.use_depth:
                    frame["depth"] = observations["depth"][i].cpu().numpy().astype(np.float16)
                self.per_env[i].append(frame)
                self.count += 1

    def should_stop(self) -> bool:
        return self.count >= self.budget  # enough frames: the loop ends the in-flight episodes

    def end_episode(self, i: int, episode: Any, info: dict, stopped: bool) -> None:
        if self.per_env[i]:
            self.store.write_episodes([(str(episode.episode_id), {}, self.per_env[i], {})])
        self.per_env[i] = []

    def drop_env(self, i: int) -> None:
        del self.per_env[i]


def collect_frames(config: Any) -> dict[str, Any]:
    """RGB (+ depth) frames with per-pixel CM2 class ids along train reference paths, for the segmenter."""
    seg, dc = config.cm2.segmenter, config.cm2.data
    store = SampleStore(seg.frames_path, map_size_gb=float(dc.lmdb_map_size_gb))
    done = store.completed()
    have = sum(r["num_samples"] for r in done.values())
    if have >= int(seg.num_frames):
        store.close()
        return describe(seg.frames_path)
    cfg = split_config(config, dc.split)
    todo = [e for e in split_episode_ids(cfg) if e not in done]
    # Frames are cheap to skip past: run only as many episodes as the budget needs (~episode length / every).
    every = max(1, int(seg.frame_every_n_steps))
    needed = max(1, int(np.ceil((int(seg.num_frames) - have) / max(1, 60 // every))))
    try:
        run_episodes(cfg, todo[:needed], FrameCollector(config, store, have), desc="frames")
    finally:
        store.close()
    return describe(seg.frames_path)


__all__ = [
    "FrameCollector",
    "ReferencePathAgent",
    "ReferencePathDriver",
    "SampleCollector",
    "collect_frames",
    "collect_training_data",
    "collection_config",
    "collection_device",
    "load_gt_actions",
]
