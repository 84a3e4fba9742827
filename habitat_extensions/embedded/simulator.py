"""``CM2Embedded-v0``: a CPU simulator for habitat-lab that speaks habitat-sim's ``Simulator`` API.

It loads procedural houses written by :func:`habitat_extensions.embedded.worlds.scene_files.write_scene` (the .json beside
the .glb), renders RGB / depth / instance ids with :mod:`habitat_extensions.embedded.worlds.renderer`, moves the agent
with sliding collision like habitat-sim's navmesh ``try_step`` and answers geodesic queries with
:class:`~habitat_extensions.embedded.worlds.navigation.GridPathfinder`. Everything above it (habitat's Env, VLN-v0 task,
measures, VectorEnv) works unchanged on habitat-sim (``Sim-v0``) + MP3D.

The simulator's parts: :mod:`.cameras` (sensors), :mod:`.agent` (agent state), :mod:`.semantic_scene`
(habitat-sim's semantic scene API), :mod:`.scenes` (scene look-up and the loaded scene).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence
from types import SimpleNamespace
from typing import Any, Optional, Union

import numpy as np
import quaternion
from gym import spaces
from habitat.config.default import get_agent_config
from habitat.core.dataset import Episode
from habitat.core.registry import registry
from habitat.core.simulator import Observations, Sensor, SensorSuite, Simulator
from omegaconf import DictConfig

from habitat_extensions.conventions import FORWARD_STEP_M, MAX_CLIMB_M, TURN_ANGLE_DEG, Action
from habitat_extensions.embedded import SIM_NAME
from habitat_extensions.embedded.agent import (
    EmbeddedAgent,
    EmbeddedAgentState,
    as_quaternion,
    euler_quaternion,
    yaw_quaternion,
)
from habitat_extensions.embedded.cameras import SENSOR_KIND, SENSOR_TYPE_MAP
from habitat_extensions.embedded.scenes import LoadedScene, find_embedded_scene_file
from habitat_extensions.embedded.semantic_scene import SemanticScene
from habitat_extensions.embedded.worlds.model import House
from habitat_extensions.embedded.worlds.navigation import GridPathfinder, SemanticTopdown
from habitat_extensions.embedded.worlds.renderer import Renderer
from habitat_extensions.embedded.worlds.scene_files import load_house
from habitat_extensions.task.follower import GreedyFollower

# A forward step collided when the move filter shortened it by more than this many metres. habitat-sim's agent
# compares *squared* lengths, ``(filter_end - start).dot() + 1e-5 < (end - start).dot()`` (EPS in m^2, i.e. a
# shortfall of ~2e-5 m on a 0.25 m step); comparing lengths with 1e-5 m is the same test to within 1e-5 m.
_COLLISION_EPS = 1e-5


@registry.register_simulator(name=SIM_NAME)
class EmbeddedSimulator(Simulator):
    """habitat Simulator over the embedded world (see the module docstring)."""

    _SCENE_CACHE_SIZE = 3

    def __init__(self, config: DictConfig) -> None:
        super().__init__()
        self.habitat_config = config
        agent_cfg = get_agent_config(config)
        sensors: list[Sensor] = []
        for sensor_cfg in agent_cfg.sim_sensors.values():
            cls = SENSOR_TYPE_MAP.get(sensor_cfg.type)
            if cls is None:
                raise ValueError(
                    f"{SIM_NAME} does not support sensor type {sensor_cfg.type!r}; supported: "
                    f"{sorted(SENSOR_TYPE_MAP)}"
                )
            sensors.append(cls(sensor_cfg))
        self._sensor_suite = SensorSuite(sensors)
        # Sensor offsets read once: DictConfig attribute access is slow on the step path.
        self._sensor_offsets = {
            uuid: (np.asarray(s.config.position, dtype=np.float64), euler_quaternion(s.config.orientation))
            for uuid, s in self._sensor_suite.sensors.items()
        }
        self._groups = self._group_sensors()
        self._read_motion_config()
        self._action_space = spaces.Discrete(len(Action))
        self._scenes: OrderedDict[str, LoadedScene] = OrderedDict()
        self._scene: Optional[LoadedScene] = None
        self._renderer: Any = None
        self._renderer_scene: Optional[str] = None
        self._agent = EmbeddedAgent(self._sensor_poses)
        self._initial_state: tuple[np.ndarray, quaternion.quaternion] = (
            np.zeros(3, np.float32),
            yaw_quaternion(0),
        )
        self._prev_collided = False
        self._rng = np.random.default_rng(int(config.seed) if "seed" in config else None)
        self._current_scene = str(config.scene)
        self._load_scene(self._current_scene)
        # sim_cfg mimics habitat-sim's configuration fields that habitat-lab reads.
        self.config = SimpleNamespace(
            sim_cfg=SimpleNamespace(allow_sliding=True, scene_id=self._current_scene),
            enable_batch_renderer=False,
        )

    # ------------------------------------------------------------------ properties
    @property
    def sensor_suite(self) -> SensorSuite:
        return self._sensor_suite

    @property
    def action_space(self) -> spaces.Space:
        return self._action_space

    @property
    def pathfinder(self) -> GridPathfinder:
        assert self._scene is not None
        return self._scene.pathfinder

    @property
    def house(self) -> House:
        """The current scene's :class:`House`."""
        assert self._scene is not None
        return self._scene.house

    @property
    def semantic_scene(self) -> SemanticScene:
        assert self._scene is not None
        return self._scene.semantic_scene

    @property
    def up_vector(self) -> np.ndarray:
        return np.array([0.0, 1.0, 0.0])

    @property
    def forward_vector(self) -> np.ndarray:
        return -np.array([0.0, 0.0, 1.0])

    @property
    def previous_step_collided(self) -> bool:  # type: ignore[override]
        return self._prev_collided

    # ------------------------------------------------------------------ scenes
    def _read_motion_config(self) -> None:
        cfg = self.habitat_config
        self._forward_step = float(cfg.forward_step_size) if "forward_step_size" in cfg else FORWARD_STEP_M
        self._turn_angle = float(cfg.turn_angle) if "turn_angle" in cfg else TURN_ANGLE_DEG

    def _agent_cfg(self) -> Any:
        return get_agent_config(self.habitat_config)

    def _load_scene(self, scene: str) -> None:
        path = find_embedded_scene_file(scene)
        key = str(path.resolve())
        cached = self._scenes.get(key)
        if cached is None:
            agent_cfg = self._agent_cfg()
            max_climb = float(agent_cfg.max_climb) if "max_climb" in agent_cfg else MAX_CLIMB_M
            cached = LoadedScene(
                path, load_house(path), float(agent_cfg.radius), float(agent_cfg.height), max_climb
            )
            self._scenes[key] = cached
            if len(self._scenes) > self._SCENE_CACHE_SIZE:
                self._scenes.popitem(last=False)
        else:
            self._scenes.move_to_end(key)
        self._scene = cached
        cached.pathfinder.seed(int(self._rng.integers(2**31)))
        # habitat-sim puts the agent on a random navigable point when a scene loads.
        p = cached.pathfinder.get_random_navigable_point()
        self._initial_state = (p, yaw_quaternion(0.0))
        self._set_pose(*self._initial_state)

    def reconfigure(
        self, config: DictConfig, episode: Optional[Episode] = None, should_close_on_new_scene: bool = True
    ) -> None:
        """Apply a new simulator config: switch scene if ``config.scene`` changed, then the start state."""
        self.habitat_config = config
        self._read_motion_config()
        if str(config.scene) != self._current_scene:
            self._current_scene = str(config.scene)
            self._load_scene(self._current_scene)
            self.config.sim_cfg.scene_id = self._current_scene
        self._update_agents_state()

    def _update_agents_state(self) -> bool:
        agent_cfg = self._agent_cfg()
        if agent_cfg.is_set_start_state:
            self.set_agent_state(
                [float(k) for k in agent_cfg.start_position], [float(k) for k in agent_cfg.start_rotation]
            )
            return True
        return False

    # ------------------------------------------------------------------ agent
    def get_agent(self, agent_id: int = 0) -> EmbeddedAgent:
        if agent_id != 0:
            raise IndexError(f"{SIM_NAME} has a single agent (id 0), got {agent_id}")
        return self._agent

    def get_agent_state(self, agent_id: int = 0) -> EmbeddedAgentState:
        return self.get_agent(agent_id).get_state()

    def _set_pose(self, position: Any, rotation: Any) -> None:
        self._agent.position = np.asarray(position, dtype=np.float32).reshape(3).copy()
        self._agent.rotation = as_quaternion(rotation)

    def set_agent_state(
        self, position: Any, rotation: Any, agent_id: int = 0, reset_sensors: bool = True
    ) -> bool:
        """Place the agent (rotation: quaternion or [x, y, z, w]); habitat-sim does not snap, nor do we."""
        self.get_agent(agent_id)
        self._set_pose(position, rotation)
        return True

    def _sensor_poses(
        self, position: np.ndarray, rotation: quaternion.quaternion
    ) -> dict[str, tuple[np.ndarray, quaternion.quaternion]]:
        rot_m = quaternion.as_rotation_matrix(rotation)
        base = np.asarray(position, dtype=np.float64)
        return {uuid: (base + rot_m @ off, rotation * q) for uuid, (off, q) in self._sensor_offsets.items()}

    # ------------------------------------------------------------------ rendering
    def _group_sensors(self) -> list[tuple[tuple, list[tuple[str, int]]]]:
        """Sensors sharing pose and intrinsics render in one pass."""
        groups: OrderedDict[tuple, list[tuple[str, int]]] = OrderedDict()
        for uuid, s in self._sensor_suite.sensors.items():
            c = s.config
            key = (
                int(c.width),
                int(c.height),
                float(c.hfov),
                tuple(float(v) for v in c.position),
                tuple(float(v) for v in c.orientation),
            )
            groups.setdefault(key, []).append((uuid, SENSOR_KIND[type(s)]))
        return list(groups.items())

    def _ensure_renderer(self) -> Any:
        if self._renderer is None:
            self._renderer = Renderer()
        assert self._scene is not None
        key = str(self._scene.path)
        if self._renderer_scene != key:
            # One scene's GL buffers at a time: the old ones are released.
            self._renderer.set_mesh(self._scene.mesh)
            self._renderer_scene = key
        return self._renderer

    def get_sensor_observations(self) -> dict[str, Any]:
        """Raw observations keyed by sensor uuid (rgb (H, W, 3) uint8, depth (H, W) float32, ids (H, W))."""
        if not self._groups:
            return {}
        renderer = self._ensure_renderer()
        rot_a = self._agent.rotation
        rot_m = quaternion.as_rotation_matrix(rot_a)
        out: dict[str, Any] = {}
        for (w, h, hfov, spos, sori), members in self._groups:
            pos = self._agent.position.astype(np.float64) + rot_m @ np.asarray(spos)
            cam_rot = (
                rot_m if not any(sori) else quaternion.as_rotation_matrix(rot_a * euler_quaternion(sori))
            )
            kinds = {k for _, k in members}
            frames = renderer.render(pos, cam_rot, w, h, hfov, (0 in kinds, 1 in kinds, 2 in kinds))
            for uuid, k in members:
                out[uuid] = frames[k]
        return out

    def _observations(self) -> Observations:
        return self._sensor_suite.get_observations(self.get_sensor_observations())

    def render(self, mode: str = "rgb") -> Any:
        obs = self._observations()
        out = obs.get(mode)
        assert out is not None, f"mode {mode} sensor is not active"
        return out

    # ------------------------------------------------------------------ episode / stepping
    def reset(self) -> Observations:
        self._set_pose(*self._initial_state)
        self._update_agents_state()
        self._prev_collided = False
        return self._observations()

    def step(self, action: Optional[Union[int, str, np.ndarray]], *args: Any, **kwargs: Any) -> Observations:
        """1: move forward (sliding, sets ``previous_step_collided``), 2/3: turn left/right, 0/None: stay."""
        if action is not None:
            self._act(action)
        return self._observations()

    def _act(self, action: Union[int, str, np.ndarray]) -> None:
        if isinstance(action, str):
            names = {a.name.lower(): a for a in Action}
            if action.lower() not in names:
                raise ValueError(f"unknown action {action!r}; expected one of {sorted(names)}")
            a = names[action.lower()]
        else:
            try:
                a = Action(int(np.asarray(action).item()))
            except ValueError as e:
                raise ValueError(
                    f"unknown action {action!r}; expected one of {[int(x) for x in Action]}"
                ) from e
        if a == Action.MOVE_FORWARD:
            step = self._forward_step
            start = self._agent.position.astype(np.float64)
            target = start + quaternion.rotate_vectors(self._agent.rotation, np.array([0.0, 0.0, -step]))
            end = self.pathfinder.try_step(start, target).astype(np.float64)
            moved_before = float(np.linalg.norm(target - start))
            moved_after = float(np.linalg.norm(end - start))
            self._prev_collided = (moved_before - moved_after) > _COLLISION_EPS
            self._agent.position = end.astype(np.float32)
        elif a in (Action.TURN_LEFT, Action.TURN_RIGHT):
            angle = self._turn_angle
            sign = 1.0 if a == Action.TURN_LEFT else -1.0
            q = self._agent.rotation * yaw_quaternion(sign * math.radians(angle))
            self._agent.rotation = q / abs(q)
            self._prev_collided = False
        else:
            self._prev_collided = False

    def step_physics(self, dt: float = 1.0 / 60.0, *args: Any, **kwargs: Any) -> None:
        """No physics in the embedded world (habitat's task calls this after every action)."""

    def seed(self, seed: int) -> None:
        self._rng = np.random.default_rng(int(seed))
        if self._scene is not None:
            self._scene.pathfinder.seed(int(seed))

    def close(self, destroy: bool = True) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
            self._renderer_scene = None
        if destroy:
            self._scenes.clear()

    def get_observations_at(
        self,
        position: Optional[Any] = None,
        rotation: Optional[Any] = None,
        keep_agent_at_new_pose: bool = False,
    ) -> Optional[Observations]:
        saved = (self._agent.position.copy(), quaternion.quaternion(self._agent.rotation))
        if position is not None and rotation is not None:
            self._set_pose(position, rotation)
        obs = self._observations()
        if not keep_agent_at_new_pose:
            self._set_pose(*saved)
        return obs

    # ------------------------------------------------------------------ navigation queries
    def geodesic_distance(
        self,
        position_a: Union[Sequence[float], np.ndarray],
        position_b: Union[Sequence[float], Sequence[Sequence[float]], np.ndarray],
        episode: Optional[Episode] = None,
    ) -> float:
        return self.pathfinder.geodesic_distance(position_a, position_b)

    def get_straight_shortest_path_points(self, position_a: Any, position_b: Any) -> list[np.ndarray]:
        return self.pathfinder.find_path(position_a, position_b)

    def sample_navigable_point(self) -> list[float]:
        return list(self.pathfinder.get_random_navigable_point())

    def is_navigable(self, point: Any) -> bool:
        return self.pathfinder.is_navigable(point)

    def distance_to_closest_obstacle(self, position: np.ndarray, max_search_radius: float = 2.0) -> float:
        return self.pathfinder.distance_to_closest_obstacle(position, max_search_radius)

    def semantic_annotations(self) -> SemanticScene:
        return self.semantic_scene

    def get_topdown_semantics(self, cell_size: float = 0.05, max_height: float = 2.0) -> SemanticTopdown:
        """The exact ground-truth top-down mpcat40 map of the current scene (cached per cell size)."""
        assert self._scene is not None
        return self._scene.topdown(cell_size, max_height)

    def make_greedy_follower(
        self,
        agent_id: int = 0,
        goal_radius: Optional[float] = None,
        *,
        stop_key: Any = Action.STOP,
        forward_key: Any = Action.MOVE_FORWARD,
        left_key: Any = Action.TURN_LEFT,
        right_key: Any = Action.TURN_RIGHT,
        fix_thrashing: bool = True,
        thrashing_threshold: int = 16,
    ) -> Any:
        """habitat-sim's ``make_greedy_follower`` (``next_action_along(goal)``) on :class:`GreedyFollower`.

        As habitat-sim's ``GreedyGeodesicFollower``: ``goal_radius`` defaults to 0.75 forward steps, and with
        ``fix_thrashing`` a left/right oscillation of ``thrashing_threshold`` actions is broken (see
        :class:`GreedyFollower`).
        """
        self.get_agent(agent_id)
        return GreedyFollower(
            self,
            goal_radius if goal_radius is not None else 0.75 * self._forward_step,
            stop_key=stop_key,
            forward_key=forward_key,
            left_key=left_key,
            right_key=right_key,
            fix_thrashing=fix_thrashing,
            thrashing_threshold=thrashing_threshold,
        )
