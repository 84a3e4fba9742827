"""The one place where the dataset generator touches the embedded world (house, pathfinder, simulator)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

import numpy as np
from habitat.config import read_write
from habitat.config.default import get_config

from habitat_extensions.embedded.habitat_sim_export import (
    export_house,
    habitat_sim_available,
    habitat_sim_scenes_dir,
)
from habitat_extensions.embedded.simulator import EmbeddedSimulator
from habitat_extensions.embedded.worlds.house import generate_house
from habitat_extensions.embedded.worlds.scene_files import write_scene
from habitat_extensions.io import DatasetError
from habitat_extensions.task.follower import GreedyFollower


def house_seed(seed: int, index: int) -> int:
    """The House seed of scene ``index``: independent of worker order, so parallel == serial output."""
    return int(np.random.SeedSequence([seed, index, 0]).generate_state(1)[0])


def make_house(params: Any, index: int, scene: str) -> Any:
    return generate_house(
        house_seed(params.seed, index), scene_id=scene, min_rooms=params.min_rooms, max_rooms=params.max_rooms
    )


def write_scene_files(house: Any, scenes_dir: Path) -> Path:
    """Write the house's scene files; refuse (DatasetError naming the file) to replace a scene of the same
    name whose description differs: another dataset under the same ``--out`` may use it."""
    existing = Path(scenes_dir) / house.scene_id / f"{house.scene_id}.json"
    if existing.is_file():
        wanted = json.loads(json.dumps(house.to_json()))
        try:
            found = json.loads(existing.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise DatasetError(
                f"unreadable scene description ({err}); not overwriting it: move it away to regenerate",
                file=existing,
            ) from err
        if found != wanted:
            raise DatasetError(
                "a scene of this name exists with a different house (another dataset generated into the same "
                "--out with other house parameters?); not overwriting it: choose another --out, or move the "
                "scene away",
                file=existing,
            )
    glb = write_scene(house, scenes_dir)
    write_habitat_sim_files(house, scenes_dir)
    return glb


def write_habitat_sim_files(house: Any, scenes_dir: Path) -> Any:
    """The house in habitat-sim's MP3D files under ``scene_datasets_habitat_sim/`` (embedded.habitat_sim_export);
    the navmesh only where habitat_sim is importable."""
    return export_house(house, habitat_sim_scenes_dir(scenes_dir))


def habitat_sim_files_missing(scene: str, scenes_dir: Path) -> bool:
    """True when the habitat-sim copy of ``scene`` is missing, or lacks the navmesh habitat_sim could add."""
    folder = habitat_sim_scenes_dir(scenes_dir) / scene
    if not (folder / f"{scene}_semantic.ply").is_file():
        return True
    return habitat_sim_available() and not (folder / f"{scene}.navmesh").is_file()


_SIM_CONFIG: Optional[Any] = None  # the composed habitat.simulator config, once per process
_SIM: Optional[Any] = None  # one simulator per process, reconfigured from scene to scene


def simulator_config(scene: str) -> Any:
    """habitat.simulator of ``config/vln_r2r_embedded.yaml`` (the config habitat.Env replays the gt with),
    with no sensors (the follower needs none, and nothing gets rendered) and ``scene`` set."""
    global _SIM_CONFIG
    if _SIM_CONFIG is None:
        yaml = Path(__file__).resolve().parents[3] / "config" / "vln_r2r_embedded.yaml"
        _SIM_CONFIG = get_config(str(yaml)).habitat.simulator
    cfg = _SIM_CONFIG.copy()
    with read_write(cfg):
        for agent in cfg.agents.values():
            agent.sim_sensors = {}
        cfg.scene = str(scene)
    return cfg


class FollowerAgent:
    """GreedyFollower in the embedded simulator: the dynamics habitat.Env uses when it replays the gt actions."""

    def __init__(self, scene_path: Path) -> None:
        global _SIM
        cfg = simulator_config(str(scene_path))
        if _SIM is None:
            _SIM = EmbeddedSimulator(cfg)
        else:
            _SIM.reconfigure(cfg)
        self.sim = _SIM
        self._followers: dict[float, Any] = {}

    @property
    def pathfinder(self) -> Any:
        return self.sim.pathfinder

    def reset(self, position: np.ndarray, rotation_xyzw: np.ndarray) -> list[float]:
        self.sim.set_agent_state([float(v) for v in position], [float(v) for v in rotation_xyzw])
        return [float(v) for v in self.sim.get_agent_state().position]

    def next_action(self, goal: np.ndarray, radius: float) -> Optional[int]:
        follower = self._followers.get(radius)
        if follower is None:
            follower = self._followers[radius] = GreedyFollower(self.sim, goal_radius=radius)
        return int(follower.get_next_action(goal))

    def step(self, action: int) -> list[float]:
        self.sim.step(action)
        return [float(v) for v in self.sim.get_agent_state().position]


def make_agent(scene_path: Path) -> FollowerAgent:
    return FollowerAgent(scene_path)
