"""``CM2Embedded-v0``: a CPU simulator for habitat-lab that speaks habitat-sim's ``Simulator`` API.

It loads procedural houses written by :func:`habitat_extensions.embedded.worlds.scene_files.write_scene` (the .json beside
the .glb), renders RGB / depth / instance ids with :mod:`habitat_extensions.embedded.worlds.renderer`, moves the agent
with sliding collision like habitat-sim's navmesh ``try_step`` and answers geodesic queries with
:class:`~habitat_extensions.embedded.worlds.navigation.GridPathfinder`. Everything above it (habitat's Env, VLN-v0 task,
measures, VectorEnv) works unchanged on habitat-sim (``Sim-v0``) + MP3D.

Scene resolution (``config.scene``): the path as given (relative to the working directory), then relative to
the repository root; a bare name ``<scene>`` is looked up as
``data/scene_datasets/cm2_embedded/<scene>/<scene>.glb``. The .json next to the .glb is what is loaded.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Optional, Union

import attr
import numpy as np
import quaternion
from gym import spaces
from habitat.config.default import get_agent_config
from habitat.core.dataset import Episode
from habitat.core.registry import registry
from habitat.core.simulator import (
    AgentState,
    DepthSensor,
    Observations,
    RGBSensor,
    SemanticSensor,
    Sensor,
    SensorSuite,
    Simulator,
)
from omegaconf import DictConfig

from habitat_extensions.conventions import (
    FORWARD_STEP_M,
    MAX_CLIMB_M,
    TURN_ANGLE_DEG,
    Action,
    quaternion_from_coeffs,
    sensor_rotation_matrix,
)
from habitat_extensions.embedded.worlds.mesh import house_mesh
from habitat_extensions.embedded.worlds.model import House
from habitat_extensions.embedded.worlds.navigation import GridPathfinder, NavGrid, SemanticTopdown
from habitat_extensions.embedded.worlds.scene_files import load_house
from habitat_extensions.semantics import MPCAT40_NAMES

SIM_NAME = "CM2Embedded-v0"
EMBEDDED_SCENES_SUBDIR = "data/scene_datasets/cm2_embedded"
_REPO_ROOT = Path(__file__).resolve().parents[2]
# A forward step collided when the move filter shortened it by more than this many metres. habitat-sim's agent
# compares *squared* lengths, ``(filter_end - start).dot() + 1e-5 < (end - start).dot()`` (EPS in m^2, i.e. a
# shortfall of ~2e-5 m on a 0.25 m step); comparing lengths with 1e-5 m is the same test to within 1e-5 m.
_COLLISION_EPS = 1e-5


# --------------------------------------------------------------------------------------------- sensors


class _EmbeddedCameraMixin:
    config: DictConfig

    def _hw(self) -> tuple[int, int]:
        return int(self.config.height), int(self.config.width)


@registry.register_sensor(name="CM2EmbeddedRGBSensor")
class EmbeddedRGBSensor(RGBSensor, _EmbeddedCameraMixin):
    """RGB camera: uint8 (H, W, 3), as ``HabitatSimRGBSensor``."""

    def __init__(self, config: DictConfig) -> None:
        super().__init__(config=config)

    def _get_observation_space(self, *args: Any, **kwargs: Any) -> spaces.Box:
        return spaces.Box(low=0, high=255, shape=(*self._hw(), 3), dtype=np.uint8)

    def get_observation(self, sim_obs: dict[str, Any]) -> np.ndarray:
        return sim_obs[self.uuid][:, :, :3]


@registry.register_sensor(name="CM2EmbeddedDepthSensor")
class EmbeddedDepthSensor(DepthSensor, _EmbeddedCameraMixin):
    """z-depth float32 (H, W, 1), clipped to [min_depth, max_depth], normalised if configured."""

    def __init__(self, config: DictConfig) -> None:
        self.min_depth_value = float(config.min_depth)
        self.max_depth_value = float(config.max_depth)
        self.normalize_depth = bool(config.normalize_depth)
        super().__init__(config=config)

    def _get_observation_space(self, *args: Any, **kwargs: Any) -> spaces.Box:
        lo, hi = (0.0, 1.0) if self.normalize_depth else (self.min_depth_value, self.max_depth_value)
        return spaces.Box(low=lo, high=hi, shape=(*self._hw(), 1), dtype=np.float32)

    def get_observation(self, sim_obs: dict[str, Any]) -> np.ndarray:
        obs = np.clip(sim_obs[self.uuid], self.min_depth_value, self.max_depth_value)[:, :, None]
        if self.normalize_depth:
            obs = (obs - self.min_depth_value) / (self.max_depth_value - self.min_depth_value)
        return obs


@registry.register_sensor(name="CM2EmbeddedSemanticSensor")
class EmbeddedSemanticSensor(SemanticSensor, _EmbeddedCameraMixin):
    """Instance ids int32 (H, W, 1) (0 = nothing); map them with ``semantic_annotations()``."""

    def __init__(self, config: DictConfig) -> None:
        super().__init__(config=config)

    def _get_observation_space(self, *args: Any, **kwargs: Any) -> spaces.Box:
        return spaces.Box(
            low=np.iinfo(np.uint32).min, high=np.iinfo(np.uint32).max, shape=(*self._hw(), 1), dtype=np.int32
        )

    def get_observation(self, sim_obs: dict[str, Any]) -> np.ndarray:
        return sim_obs[self.uuid][:, :, None]


# The stock habitat-sim sensor types of habitat's configs -> ours.
SENSOR_TYPE_MAP: dict[str, type] = {
    "HabitatSimRGBSensor": EmbeddedRGBSensor,
    "HabitatSimDepthSensor": EmbeddedDepthSensor,
    "HabitatSimSemanticSensor": EmbeddedSemanticSensor,
    "CM2EmbeddedRGBSensor": EmbeddedRGBSensor,
    "CM2EmbeddedDepthSensor": EmbeddedDepthSensor,
    "CM2EmbeddedSemanticSensor": EmbeddedSemanticSensor,
}
_KIND = {EmbeddedRGBSensor: 0, EmbeddedDepthSensor: 1, EmbeddedSemanticSensor: 2}


# ---------------------------------------------------------------------------------------- agent state


@attr.s(auto_attribs=True)
class SixDOFPose:
    position: np.ndarray
    rotation: quaternion.quaternion


@attr.s(auto_attribs=True)
class EmbeddedAgentState(AgentState):
    """habitat-sim's ``AgentState``: position (3,) float32, rotation quaternion, absolute sensor poses."""

    sensor_states: dict[str, SixDOFPose] = attr.Factory(dict)


def _as_quaternion(rotation: Any) -> quaternion.quaternion:
    """quaternion.quaternion, or [x, y, z, w] coefficients (habitat's storage order) -> unit quaternion."""
    return quaternion_from_coeffs(rotation)


def _yaw_quaternion(angle_rad: float) -> quaternion.quaternion:
    return quaternion.quaternion(math.cos(angle_rad / 2), 0.0, math.sin(angle_rad / 2), 0.0)


def _euler_quaternion(xyz: Sequence[float]) -> quaternion.quaternion:
    """A sensor ``orientation`` (Euler radians about x, y, z) as habitat-sim applies it
    (:func:`habitat_extensions.conventions.sensor_rotation_matrix`: Rz * Ry * Rx)."""
    q = quaternion.from_rotation_matrix(sensor_rotation_matrix(xyz))
    return q / abs(q)


class EmbeddedAgent:
    """The agent handle of ``get_agent(i)``: ``state`` / ``get_state()`` / ``set_state()``."""

    def __init__(self, sim: EmbeddedSimulator) -> None:
        self._sim = sim
        self.position = np.zeros(3, dtype=np.float32)
        self.rotation = quaternion.quaternion(1, 0, 0, 0)

    def get_state(self) -> EmbeddedAgentState:
        sensor_states = {}
        for uuid, (pos, rot) in self._sim._sensor_poses(self.position, self.rotation).items():
            sensor_states[uuid] = SixDOFPose(pos.astype(np.float32), rot)
        return EmbeddedAgentState(self.position.copy(), quaternion.quaternion(self.rotation), sensor_states)

    @property
    def state(self) -> EmbeddedAgentState:
        return self.get_state()

    def set_state(
        self, state: AgentState, reset_sensors: bool = True, infer_sensor_states: bool = True
    ) -> None:
        self.position = np.asarray(state.position, dtype=np.float32).reshape(3).copy()
        self.rotation = _as_quaternion(state.rotation)


# ------------------------------------------------------------------------------ semantic annotations


class _Vec(np.ndarray):
    """A vector that can also be called: ``aabb.center`` (old habitat-sim) and ``aabb.center()`` (magnum)."""

    def __call__(self) -> np.ndarray:
        return np.asarray(self)


def _vec(v: Any) -> _Vec:
    return np.asarray(v, dtype=np.float32).view(_Vec)


class SemanticCategory:
    def __init__(self, index: int, name: str) -> None:
        self._index, self._name = index, name

    def index(self, mapping: str = "") -> int:
        return self._index

    def name(self, mapping: str = "") -> str:
        return self._name


class AABB:
    def __init__(self, lo: Sequence[float], hi: Sequence[float]) -> None:
        lo_a, hi_a = np.asarray(lo, dtype=np.float32), np.asarray(hi, dtype=np.float32)
        self.min, self.max = _vec(lo_a), _vec(hi_a)
        self.center = _vec((lo_a + hi_a) / 2)
        self.sizes = _vec(hi_a - lo_a)

    def size(self) -> np.ndarray:
        return np.asarray(self.sizes)


class SemanticRegion:
    def __init__(self, rid: str, name: str, lo: Sequence[float], hi: Sequence[float]) -> None:
        self.id = rid
        self.category = SemanticCategory(-1, name)
        self.aabb = AABB(lo, hi)
        self.objects: list[SemanticObject] = []
        self.level: Any = None


class SemanticObject:
    """habitat-sim ``SemanticObject``: ``id`` "level_region_instance", ``semantic_id`` (int), category, aabb."""

    def __init__(
        self, oid: str, semantic_id: int, category: SemanticCategory, aabb: AABB, region: Any
    ) -> None:
        self.id = oid
        self.semantic_id = semantic_id
        self.category = category
        self.aabb = aabb
        self.obb = aabb
        self.region = region


class SemanticScene:
    """``objects[i]`` is the instance with id i (index 0: void), as semantic observations index it."""

    def __init__(self, house: House) -> None:
        self.categories = [SemanticCategory(i, n) for i, n in enumerate(MPCAT40_NAMES)]
        lo, hi = house.bounds()
        self.aabb = AABB(lo, hi)
        self.regions = []
        region_of: dict[str, SemanticRegion] = {}
        for k, room in enumerate(house.rooms):
            reg = SemanticRegion(
                f"0_{k}",
                room.room_type,
                (room.min_xz[0], house.floor_y, room.min_xz[1]),
                (room.max_xz[0], house.floor_y + house.wall_height, room.max_xz[1]),
            )
            self.regions.append(reg)
            region_of[room.name] = reg
        n = max((o.object_id for o in house.objects), default=0)
        void = SemanticObject("0_0_0", 0, self.categories[0], AABB((0, 0, 0), (0, 0, 0)), None)
        self.objects: list[SemanticObject] = [void] * (n + 1)
        for o in house.objects:
            reg = region_of.get(o.room)
            rk = reg.id.split("_")[1] if reg is not None else "0"
            so = SemanticObject(
                f"0_{rk}_{o.object_id}",
                o.object_id,
                SemanticCategory(o.mpcat40_id, o.category),
                AABB(o.bbox_min, o.bbox_max),
                reg,
            )
            self.objects[o.object_id] = so
            if reg is not None:
                reg.objects.append(so)
        level = SimpleNamespace(id="0", aabb=self.aabb, regions=self.regions, objects=self.objects)
        for reg in self.regions:
            reg.level = level
        self.levels = [level]


# ------------------------------------------------------------------------------------------ scenes


class _Scene:
    """A loaded house with its pathfinder and mesh (CPU side; GL buffers live in the renderer)."""

    def __init__(
        self,
        path: Path,
        house: House,
        agent_radius: float,
        agent_height: float,
        max_climb: float = MAX_CLIMB_M,
    ) -> None:
        self.path = path
        self.house = house
        self.pathfinder = GridPathfinder(
            NavGrid.from_house(
                house, agent_radius=agent_radius, agent_height=agent_height, max_climb=max_climb
            )
        )
        self.mesh = house_mesh(house)
        self._semantic: Optional[SemanticScene] = None
        self._topdown: dict[tuple[float, float], SemanticTopdown] = {}

    @property
    def semantic_scene(self) -> SemanticScene:
        if self._semantic is None:
            self._semantic = SemanticScene(self.house)
        return self._semantic

    def topdown(self, cell_size: float, max_height: float) -> SemanticTopdown:
        key = (float(cell_size), float(max_height))
        if key not in self._topdown:
            self._topdown[key] = self.house.semantic_topdown(cell_size=cell_size, max_height=max_height)
        return self._topdown[key]


def find_embedded_scene_file(scene: str) -> Path:
    """The embedded scene file (with its .json beside it) for a ``config.scene`` string (see the module
    docstring); clear error if none exists. Not habitat's dataset rule (that is
    :func:`habitat_extensions.task.dataset_checks.dataset_scene_path`)."""
    s = str(scene)
    p = Path(s)
    cands = [p]
    if not p.is_absolute():
        cands.append(_REPO_ROOT / p)
    if p.suffix == "" and "/" not in s:
        rel = Path(EMBEDDED_SCENES_SUBDIR) / s / f"{s}.glb"
        cands += [rel, _REPO_ROOT / rel]
    for c in cands:
        if c.is_file() and (c.suffix.lower() == ".json" or c.with_suffix(".json").is_file()):
            return c
    tried = ", ".join(str(c) for c in dict.fromkeys(cands))
    raise FileNotFoundError(
        f"{SIM_NAME}: scene {s!r} not found: no scene file with its .json description at {tried}. "
        f"Generate embedded scenes with habitat_extensions.embedded.worlds.scene_files.write_scene()."
    )


# --------------------------------------------------------------------------------------- simulator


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
            uuid: (np.asarray(s.config.position, dtype=np.float64), _euler_quaternion(s.config.orientation))
            for uuid, s in self._sensor_suite.sensors.items()
        }
        self._groups = self._group_sensors()
        self._read_motion_config()
        self._action_space = spaces.Discrete(len(Action))
        self._scenes: OrderedDict[str, _Scene] = OrderedDict()
        self._scene: Optional[_Scene] = None
        self._renderer: Any = None
        self._renderer_scene: Optional[str] = None
        self._agent = EmbeddedAgent(self)
        self._initial_state: tuple[np.ndarray, quaternion.quaternion] = (
            np.zeros(3, np.float32),
            _yaw_quaternion(0),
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
            cached = _Scene(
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
        self._initial_state = (p, _yaw_quaternion(0.0))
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
        self._agent.rotation = _as_quaternion(rotation)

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
            groups.setdefault(key, []).append((uuid, _KIND[type(s)]))
        return list(groups.items())

    def _ensure_renderer(self) -> Any:
        if self._renderer is None:
            from habitat_extensions.embedded.worlds.renderer import Renderer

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
                rot_m if not any(sori) else quaternion.as_rotation_matrix(rot_a * _euler_quaternion(sori))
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
            q = self._agent.rotation * _yaw_quaternion(sign * math.radians(angle))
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
        from habitat_extensions.task.follower import GreedyFollower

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
