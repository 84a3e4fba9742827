"""CM2-GT training samples made straight from the houses' ground truth: no camera renders, no sample store.

A cm2_gt sample -- the egocentric GT semantic / occupancy crops, the reference waypoints [row, col, visible,
traversed], the relative pose and the instruction tokens -- depends only on the agent's pose along the
replayed reference actions. :func:`replay_reference_poses` replays every episode's ``{split}_gt.json.gz``
actions through the task's own simulator built without any camera (the motion, sliding along walls included,
is the simulator's; nothing renders) and reads the task's own lab sensors the way habitat's task calls them
(waypoints at every step, so that their monotone progress is the collector's). It keeps the steps the
collector keeps (every ``cm2.data.every_n_steps``, up to the reference STOP or a step limit: the same
:func:`reference_action` drives both). :class:`GroundTruthSampleDataset` is then a map-style dataset over those
samples in the store's order, whose DataLoader workers crop the scene maps (built once per scene and floor by
the GT map sensors, kept in memory) at the recorded poses with the sensors' own crop; with
:class:`~cm2_habitat.data.dataset.ResumableBatchSampler` its batches are seeded and resumable like the store's,
and equal to them (tests/test_ground_truth_data.py). With ``cm2.data.ground_truth_cache`` the replayed poses are
kept on disk (:func:`cached_reference_poses`): a restarted training reads them back in seconds instead of
replaying every episode (~6 min for the large budget's 13,680 episodes).
"""

from __future__ import annotations

import gzip
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
import tqdm
from habitat import logger
from habitat.config import read_write
from habitat.core.registry import registry
from habitat.sims import make_sim
from omegaconf import OmegaConf
from torch.utils.data import Dataset

import habitat_extensions
from cm2_habitat.episodes import data_episodes, split_config
from habitat_extensions.conventions import Action, MapGeometry
from habitat_extensions.registration import register_all
from habitat_extensions.task.gt_maps import SceneMap
from habitat_extensions.utils import atomic_path, file_sha256

from .dataset import gt_sample_arrays, instruction_arrays, sample_to_tensors

# The lab sensors a cm2_gt sample reads, by their config ``type``.
_SENSOR_TYPES = {
    "gt_semantic": "GTSemanticMapSensor",
    "gt_occupancy": "GTOccupancyMapSensor",
    "waypoints": "ReferenceWaypointsSensor",
    "relative_pose": "RelativePoseSensor",
    "instruction": "InstructionTokensSensor",
}


def gt_file_path(config: Any, split: str) -> Path:
    data_path = config.habitat.dataset.data_path.format(split=split)
    return Path(data_path.replace(".json.gz", "_gt.json.gz"))


def load_gt_records(config: Any, split: str) -> dict[str, dict[str, Any]]:
    """The split's ``{split}_gt.json.gz``: per episode id its reference ``actions`` and recorded ``locations``."""
    path = gt_file_path(config, split)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} (the reference actions of split {split!r}) does not exist; use "
            "cm2.data.path_source=follower to follow the reference paths with the greedy follower instead"
        )
    with gzip.open(path, "rt") as f:
        return {str(k): v for k, v in json.load(f).items()}


def load_gt_actions(config: Any, split: str) -> dict[str, list[int]]:
    return {k: [int(a) for a in v["actions"]] for k, v in load_gt_records(config, split).items()}


# How far a replayed reference action may land from its recorded location by default (float32 positions; a
# dataset recorded with another motion model parts by decimetres): cm2.data.replay_tolerance_m.
REPLAY_TOLERANCE_M = 0.01
# What a replay that leaves its recorded path does (cm2.data.off_path_episodes): stop the run naming the
# episode, or leave the episode out of the training data and count it.
OFF_PATH_POLICIES = ("error", "skip")


def off_path_distance(t: int, position: Any, locations: list, tolerance_m: float) -> Optional[float]:
    """How far step ``t``'s replayed ``position`` is from its recorded location, when beyond ``tolerance_m``
    (None: on the path, or past the recorded locations)."""
    if t >= len(locations):
        return None
    off = float(
        np.linalg.norm(np.asarray(position, dtype=np.float64) - np.asarray(locations[t], dtype=np.float64))
    )
    return off if off > tolerance_m else None


def check_replayed_location(
    path: Path, key: str, t: int, position: Any, locations: list, tolerance_m: float = REPLAY_TOLERANCE_M
) -> None:
    """Refuse a replay that leaves the recorded reference path: its actions were recorded with another motion."""
    off = off_path_distance(t, position, locations, tolerance_m)
    if off is not None:
        raise ValueError(
            f"{path}: episode {key}'s reference actions do not replay to its recorded locations in this "
            f"simulator (step {t}: {off:.3f} m off, tolerance {tolerance_m} m). The dataset was recorded "
            "with another motion model (e.g. its scenes were rewritten in another house format, or its actions "
            "recorded with another habitat-sim): regenerate it, raise cm2.data.replay_tolerance_m, or leave "
            "such episodes out with cm2.data.off_path_episodes=skip"
        )


def reference_action(actions: list[int], t: int, max_steps: int) -> int:
    """The replayed action at step ``t``: the reference's, STOP past its end or once ``t + 1 >= max_steps``."""
    if t + 1 >= max_steps:
        return int(Action.STOP)
    return actions[t] if t < len(actions) else int(Action.STOP)


def last_step(actions: list[int], max_steps: int, max_episode_steps: int) -> int:
    """The last step at which a replayed episode is observed: its STOP, or habitat's step limit before it."""
    t = 0
    while reference_action(actions, t, max_steps) != int(Action.STOP):
        if 0 < max_episode_steps <= t + 1:  # habitat.Env ends the episode after this step
            break
        t += 1
    return t


@dataclass
class ReplayedPoses:
    """The kept samples of the replayed episodes, in the store's order (episode id, then step).

    keys[i] / steps[i]: episode id and sample index within it; map_index[i]: the scene map (of ``scene_maps``)
    under the agent; world_pose[i]: [x, z, yaw] (float64, what the GT map sensors crop at); waypoints[i]
    (k, 4) and relative_pose[i] (3,): the sensors' observations; episodes[key]: the instruction arrays;
    collisions: how many replayed forward steps the simulator shortened (slid along an obstacle)."""

    keys: list[str]
    steps: np.ndarray
    map_index: np.ndarray
    world_pose: np.ndarray
    waypoints: np.ndarray
    relative_pose: np.ndarray
    episodes: dict[str, dict[str, np.ndarray]]
    scene_maps: list[SceneMap]
    collisions: int = 0


def _lab_sensors(config: Any, sim: Any) -> dict[str, Any]:
    """The task's own lab sensors of a cm2_gt sample, built on ``sim`` (a KeyError names a missing one)."""
    by_type = {v.type: v for v in config.habitat.task.lab_sensors.values()}
    sensors = {}
    for name, sensor_type in _SENSOR_TYPES.items():
        if sensor_type not in by_type:
            raise KeyError(
                f"cm2.data.source=ground_truth needs the {sensor_type} lab sensor in habitat.task.lab_sensors"
            )
        sensors[name] = registry.get_sensor(sensor_type)(sim=sim, config=by_type[sensor_type])
    return sensors


def _cameraless_sim_config(config: Any) -> Any:
    sim_cfg = config.habitat.simulator.copy()
    with read_write(sim_cfg):
        for agent in sim_cfg.agents.values():
            agent.sim_sensors = {}
    return sim_cfg


def _start(sim: Any, sim_cfg: Any, episode: Any) -> None:
    """What habitat.Env.reset does to the simulator (NavigationTask.overwrite_sim_config, reconfigure, reset)."""
    with read_write(sim_cfg):
        sim_cfg.scene = episode.scene_id
        agent = sim_cfg.agents[sim_cfg.agents_order[sim_cfg.default_agent_id]]
        agent.start_position = list(episode.start_position)
        agent.start_rotation = [float(k) for k in episode.start_rotation]
        agent.is_set_start_state = True
    sim.reconfigure(sim_cfg, episode)
    sim.reset()


def replay_reference_poses(config: Any) -> ReplayedPoses:
    """Replay the reference actions of ``cm2.data.split`` (``num_episodes`` of it) without rendering."""
    dc = config.cm2.data
    if dc.path_source != "gt_actions":
        raise ValueError(
            f"cm2.data.source=ground_truth replays the reference actions (cm2.data.path_source=gt_actions), "
            f"got path_source={dc.path_source!r}"
        )
    register_all()
    cfg = split_config(config, dc.split)
    episodes = data_episodes(config)
    gt = load_gt_records(config, dc.split)
    gt_path = gt_file_path(config, dc.split)
    every, max_steps = int(dc.every_n_steps), int(dc.max_steps_per_episode)
    max_episode_steps = int(cfg.habitat.environment.max_episode_steps)
    tolerance, off_path = float(dc.replay_tolerance_m), str(dc.off_path_episodes)
    if off_path not in OFF_PATH_POLICIES:
        raise ValueError(f"cm2.data.off_path_episodes must be one of {OFF_PATH_POLICIES}, got {off_path!r}")
    sim_cfg = _cameraless_sim_config(cfg)
    # Scene by scene (each loads once), the records sorted into the store's order afterwards.
    order = sorted(
        range(len(episodes)), key=lambda i: (str(episodes[i].scene_id), str(episodes[i].episode_id))
    )
    with read_write(sim_cfg):
        sim_cfg.scene = episodes[order[0]].scene_id
    sim = make_sim(id_sim=sim_cfg.type, config=sim_cfg)
    records: dict[str, list[tuple]] = {}
    instructions: dict[str, dict[str, np.ndarray]] = {}
    maps: dict[int, int] = {}
    scene_maps: list[SceneMap] = []
    collisions = 0
    left_out: dict[str, float] = {}  # episode -> how far its replay left the path (off_path_episodes=skip)
    try:
        sensors = _lab_sensors(cfg, sim)
        for i in tqdm.tqdm(
            order, desc=f"replaying {dc.split} reference paths", unit="episode", mininterval=10
        ):
            episode = episodes[i]
            key = str(episode.episode_id)
            actions = [int(a) for a in gt[key]["actions"]]
            end = last_step(actions, max_steps, max_episode_steps)
            _start(sim, sim_cfg, episode)
            instructions[key] = instruction_arrays(sensors["instruction"].get_observation({}, episode))
            kept = []
            for t in range(end + 1):
                if t > 0:
                    action = reference_action(actions, t - 1, max_steps)
                    sim.step(action)
                    collisions += bool(getattr(sim, "previous_step_collided", False))
                    if action != Action.STOP:
                        position = sim.get_agent_state().position
                        locations = gt[key].get("locations", [])
                        if off_path == "error":
                            check_replayed_location(gt_path, key, t, position, locations, tolerance)
                        elif (off := off_path_distance(t, position, locations, tolerance)) is not None:
                            left_out[key] = off
                            break
                    waypoints = sensors["waypoints"].get_observation({}, episode, action={"action": action})
                else:
                    waypoints = sensors["waypoints"].get_observation({}, episode)
                if t % every:
                    continue
                scene_map, pose = sensors["gt_semantic"].scene_map(episode)
                m = maps.setdefault(id(scene_map), len(scene_maps))
                if m == len(scene_maps):
                    scene_maps.append(scene_map)
                relative = sensors["relative_pose"].get_observation({}, episode)
                kept.append((m, pose, waypoints, relative))
            if key in left_out:
                del instructions[key]
            else:
                records[key] = kept
    finally:
        sim.close()
    if left_out:
        logger.warning(
            f"left out {len(left_out)} of {len(episodes)} episodes whose reference actions leave their recorded "
            f"path by more than {tolerance} m in this simulator (cm2.data.off_path_episodes=skip; up to "
            f"{max(left_out.values()):.2f} m): {', '.join(sorted(left_out)[:20])}{' ...' if len(left_out) > 20 else ''}"
        )
    if not records:
        raise ValueError(f"{gt_path}: no episode of {dc.split} replays along its recorded path")
    keys, steps, rows = [], [], []
    for key in sorted(records):
        for t, row in enumerate(records[key]):
            keys.append(key)
            steps.append(t)
            rows.append(row)
    logger.info(
        f"replayed {len(records)} episodes ({collisions} forward steps slid along obstacles): {len(rows)} "
        f"ground-truth samples, {len(scene_maps)} scene maps"
    )
    return ReplayedPoses(
        keys=keys,
        steps=np.asarray(steps, dtype=np.int64),
        map_index=np.asarray([r[0] for r in rows], dtype=np.int64),
        world_pose=np.stack([r[1] for r in rows]).astype(np.float64),
        waypoints=np.stack([r[2] for r in rows]).astype(np.float32),
        relative_pose=np.stack([r[3] for r in rows]).astype(np.float32),
        episodes=instructions,
        scene_maps=scene_maps,
        collisions=collisions,
    )


# ---- the replayed poses, kept on disk ------------------------------------------------------------------------
# Bump when what a cache file holds changes.
REPLAY_CACHE_FORMAT = 1
# The code the replayed poses come from: the simulator, the lab sensors (habitat_extensions), this module and the
# stored sample arrays (cm2_habitat.data). A change to any of them replays anew.
_REPLAY_CODE = (Path(habitat_extensions.__file__).parent, Path(__file__).parent)


def _code_sha256() -> str:
    digest = hashlib.sha256()
    for folder in _REPLAY_CODE:
        for path in sorted(folder.rglob("*.py")):
            digest.update(str(path.relative_to(folder)).encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def _scene_fingerprint(scene_id: str) -> list[Any]:
    """Name, size and mtime of every file beside a scene (mesh, description, semantics, navmesh): hashing the
    bytes of Matterport3D's meshes would take minutes."""
    folder = Path(scene_id).parent
    if not folder.is_dir():
        return [str(scene_id)]
    return [
        [str(folder), p.name, p.stat().st_size, p.stat().st_mtime_ns]
        for p in sorted(folder.iterdir())
        if p.is_file()
    ]


def replay_cache_key(config: Any) -> str:
    """sha256 of everything :func:`replay_reference_poses` depends on."""
    dc = config.cm2.data
    cfg = split_config(config, dc.split)
    episodes = data_episodes(config)
    split_file = Path(cfg.habitat.dataset.data_path.format(split=dc.split))
    gt_file = gt_file_path(config, dc.split)
    data = OmegaConf.to_container(dc, resolve=True)
    sampling = (
        "split",
        "num_episodes",
        "spread_over_scenes",
        "path_source",
        "every_n_steps",
        "max_steps_per_episode",
        "replay_tolerance_m",
        "off_path_episodes",
    )
    settings = {
        "format": REPLAY_CACHE_FORMAT,
        "data": {k: data[k] for k in sampling},
        "max_episode_steps": int(cfg.habitat.environment.max_episode_steps),
        "simulator": OmegaConf.to_container(_cameraless_sim_config(cfg), resolve=True),
        "lab_sensors": OmegaConf.to_container(cfg.habitat.task.lab_sensors, resolve=True),
        "files": {str(p): file_sha256(p) if p.is_file() else None for p in (split_file, gt_file)},
        "episodes": sorted(str(e.episode_id) for e in episodes),
        "scenes": [_scene_fingerprint(s) for s in sorted({str(e.scene_id) for e in episodes})],
        "code": _code_sha256(),
    }
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()


def _packed(per_key: dict[str, dict[str, np.ndarray]], prefix: str) -> dict[str, np.ndarray]:
    """Variable-length arrays per key as one concatenated array and its offsets per name (npz holds no dicts):
    ``{prefix}__keys``, ``{prefix}__{name}``, ``{prefix}__{name}__offsets``."""
    keys = sorted(per_key)
    out: dict[str, np.ndarray] = {f"{prefix}__keys": np.asarray(keys, dtype=str)}
    for name in sorted(per_key[keys[0]]) if keys else []:
        parts = [np.asarray(per_key[k][name]) for k in keys]
        out[f"{prefix}__{name}"] = np.concatenate(parts)
        out[f"{prefix}__{name}__offsets"] = np.cumsum([0] + [len(p) for p in parts])
    return out


def _unpacked(data: Any, prefix: str) -> dict[str, dict[str, np.ndarray]]:
    keys = [str(k) for k in data[f"{prefix}__keys"]]
    out: dict[str, dict[str, np.ndarray]] = {k: {} for k in keys}
    for field in data.files:
        name = field.removeprefix(f"{prefix}__")
        if name == field or name == "keys" or name.endswith("__offsets"):
            continue
        values, offsets = data[field], data[f"{field}__offsets"]
        for i, k in enumerate(keys):
            out[k][name] = values[offsets[i] : offsets[i + 1]]
    return out


def write_replay_cache(path: Path, poses: ReplayedPoses) -> Path:
    """``poses`` as one uncompressed ``.npz`` (written atomically)."""
    arrays = {
        "keys": np.asarray(poses.keys, dtype=str),
        "steps": poses.steps,
        "map_index": poses.map_index,
        "world_pose": poses.world_pose,
        "waypoints": poses.waypoints,
        "relative_pose": poses.relative_pose,
        "collisions": np.asarray(poses.collisions),
        **_packed(poses.episodes, "episode"),
        # Each scene map's mpcat40 grid, flattened (the grids differ in shape).
        **_packed({str(i): {"mpcat40": m.mpcat40.ravel()} for i, m in enumerate(poses.scene_maps)}, "map"),
        "map_origin_xz": np.asarray([m.origin_xz for m in poses.scene_maps]).reshape(-1, 2),
        "map_cell_size": np.asarray([m.cell_size for m in poses.scene_maps], dtype=np.float64),
        "map_shape": np.asarray([m.mpcat40.shape for m in poses.scene_maps], dtype=np.int64).reshape(-1, 2),
    }
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    return path


def read_replay_cache(path: Path) -> ReplayedPoses:
    """A :func:`write_replay_cache` file; a damaged one raises (ValueError, KeyError, OSError, ...)."""
    with np.load(path, allow_pickle=False) as data:
        maps = _unpacked(data, "map")
        scene_maps = [
            SceneMap(maps[str(i)]["mpcat40"].reshape(shape), origin, float(cell))
            for i, (shape, origin, cell) in enumerate(
                zip(data["map_shape"], data["map_origin_xz"], data["map_cell_size"])
            )
        ]
        poses = ReplayedPoses(
            keys=[str(k) for k in data["keys"]],
            steps=data["steps"],
            map_index=data["map_index"],
            world_pose=data["world_pose"],
            waypoints=data["waypoints"],
            relative_pose=data["relative_pose"],
            episodes=_unpacked(data, "episode"),
            scene_maps=scene_maps,
            collisions=int(data["collisions"]),
        )
    n = len(poses.keys)
    if not all(len(a) == n for a in (poses.steps, poses.map_index, poses.world_pose, poses.waypoints)):
        raise ValueError(f"{path}: arrays of different lengths")
    if n and (int(poses.map_index.max()) >= len(scene_maps) or set(poses.keys) - set(poses.episodes)):
        raise ValueError(f"{path}: samples refer to scene maps or episodes it does not hold")
    return poses


def cached_reference_poses(config: Any) -> ReplayedPoses:
    """:func:`replay_reference_poses`, read from ``cm2.data.ground_truth_cache`` when a file there has the same
    :func:`replay_cache_key`, else replayed and written there. A damaged file is replayed over, with a warning."""
    folder = str(config.cm2.data.ground_truth_cache)
    if not folder:
        return replay_reference_poses(config)
    path = Path(folder) / f"replay-{replay_cache_key(config)[:24]}.npz"
    if path.is_file():
        try:
            poses = read_replay_cache(path)
        except Exception as err:  # a damaged cache costs one replay, not the run
            logger.warning(
                f"replaying anew: the cached replay {path} does not load ({type(err).__name__}: {err})"
            )
        else:
            logger.info(f"read {len(poses.keys)} replayed ground-truth samples from {path}")
            return poses
    poses = replay_reference_poses(config)
    os.makedirs(folder, exist_ok=True)
    write_replay_cache(path, poses)
    logger.info(f"kept the replayed poses in {path}")
    return poses


class GroundTruthSampleDataset(Dataset):
    """Map-style dataset of the cm2_gt samples of :func:`replay_reference_poses` (the store's order and
    tensors, :func:`~cm2_habitat.data.dataset.sample_to_tensors`); item i crops the scene maps at its pose."""

    def __init__(self, config: Any, geometry: MapGeometry, variant: str = "cm2_gt") -> None:
        if variant != "cm2_gt":
            raise ValueError(
                f"cm2.data.source=ground_truth makes cm2_gt samples only (variant {variant!r} needs camera "
                "inputs: use cm2.data.source=store)"
            )
        self.geometry, self.variant = geometry, variant
        self.poses = cached_reference_poses(config)
        if not self.poses.keys:
            raise RuntimeError(f"split {config.cm2.data.split!r} gave no ground-truth samples")
        self.index = list(zip(self.poses.keys, self.poses.steps.tolist()))

    def __len__(self) -> int:
        return len(self.index)

    def sample(self, i: int) -> dict[str, np.ndarray]:
        """Item ``i`` as the collector stores it (uint8 maps, float32 waypoints and pose)."""
        p = self.poses
        scene_map, pose = p.scene_maps[int(p.map_index[i])], p.world_pose[i]
        semantic, occupancy = scene_map.egocentric_crops(pose, self.geometry, ("semantic", "occupancy"))
        return gt_sample_arrays(semantic, occupancy, p.waypoints[i], p.relative_pose[i])

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        key = self.index[i][0]
        return sample_to_tensors(self.sample(i), self.poses.episodes[key], self.geometry, self.variant)


__all__ = [
    "OFF_PATH_POLICIES",
    "GroundTruthSampleDataset",
    "ReplayedPoses",
    "cached_reference_poses",
    "check_replayed_location",
    "gt_file_path",
    "last_step",
    "load_gt_actions",
    "load_gt_records",
    "off_path_distance",
    "read_replay_cache",
    "reference_action",
    "replay_cache_key",
    "replay_reference_poses",
    "write_replay_cache",
]
