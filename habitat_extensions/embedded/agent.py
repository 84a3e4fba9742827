"""The embedded agent: habitat-sim's ``AgentState`` (with absolute sensor poses) and the ``get_agent(i)``
handle, plus the quaternion helpers the simulator moves it with."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import attr
import numpy as np
import quaternion
from habitat.core.simulator import AgentState

from habitat_extensions.conventions import quaternion_from_coeffs, sensor_rotation_matrix

# (agent position, agent rotation) -> {sensor uuid: (absolute position, absolute rotation)}; the simulator's.
SensorPoses = Callable[
    [np.ndarray, quaternion.quaternion], dict[str, tuple[np.ndarray, quaternion.quaternion]]
]


@attr.s(auto_attribs=True)
class SixDOFPose:
    position: np.ndarray
    rotation: quaternion.quaternion


@attr.s(auto_attribs=True)
class EmbeddedAgentState(AgentState):
    """habitat-sim's ``AgentState``: position (3,) float32, rotation quaternion, absolute sensor poses."""

    sensor_states: dict[str, SixDOFPose] = attr.Factory(dict)


def as_quaternion(rotation: Any) -> quaternion.quaternion:
    """quaternion.quaternion, or [x, y, z, w] coefficients (habitat's storage order) -> unit quaternion."""
    return quaternion_from_coeffs(rotation)


def yaw_quaternion(angle_rad: float) -> quaternion.quaternion:
    return quaternion.quaternion(math.cos(angle_rad / 2), 0.0, math.sin(angle_rad / 2), 0.0)


def euler_quaternion(xyz: Sequence[float]) -> quaternion.quaternion:
    """A sensor ``orientation`` (Euler radians about x, y, z) as habitat-sim applies it
    (:func:`habitat_extensions.conventions.sensor_rotation_matrix`: Rz * Ry * Rx)."""
    q = quaternion.from_rotation_matrix(sensor_rotation_matrix(xyz))
    return q / abs(q)


class EmbeddedAgent:
    """The agent handle of ``get_agent(i)``: ``state`` / ``get_state()`` / ``set_state()``; its sensors' poses
    come from ``sensor_poses`` (the simulator's, which knows the sensor configs)."""

    def __init__(self, sensor_poses: SensorPoses) -> None:
        self._sensor_poses = sensor_poses
        self.position = np.zeros(3, dtype=np.float32)
        self.rotation = quaternion.quaternion(1, 0, 0, 0)

    def get_state(self) -> EmbeddedAgentState:
        sensor_states = {}
        for uuid, (pos, rot) in self._sensor_poses(self.position, self.rotation).items():
            sensor_states[uuid] = SixDOFPose(pos.astype(np.float32), rot)
        return EmbeddedAgentState(self.position.copy(), quaternion.quaternion(self.rotation), sensor_states)

    @property
    def state(self) -> EmbeddedAgentState:
        return self.get_state()

    def set_state(
        self, state: AgentState, reset_sensors: bool = True, infer_sensor_states: bool = True
    ) -> None:
        self.position = np.asarray(state.position, dtype=np.float32).reshape(3).copy()
        self.rotation = as_quaternion(state.rotation)
