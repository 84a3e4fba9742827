"""The conventions every part of cm2-habitat shares, defined once.

World frame: habitat's. y is up; an agent with identity rotation looks along -z; metres.
Dataset rotations (R2R-VLNCE) are stored as [x, y, z, w]; habitat's quaternion objects are (w, x, y, z).

Egocentric map: ``MapGeometry.size`` x ``MapGeometry.size`` cells of ``cell_size`` metres. The agent stands at
the centre cell (row size//2, col size//2) facing *up*: moving forward decreases the row index and the agent's
right is increasing column. In the agent's local frame (x right, y up, z backward, habitat's), a point at
local (x, z) falls in cell ``row = floor(size/2 + z / cell_size)``, ``col = floor(size/2 + x / cell_size)``.
Tensors are channels first: (B, C, H, W).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np


class Action(IntEnum):
    """The VLN-CE action set, with habitat's ids (``HabitatSimActions``)."""

    STOP = 0
    MOVE_FORWARD = 1
    TURN_LEFT = 2
    TURN_RIGHT = 3


FORWARD_STEP_M = 0.25
TURN_ANGLE_DEG = 15.0
SUCCESS_DISTANCE_M = 3.0
MAX_EPISODE_STEPS = 500
# The highest step the agent climbs: habitat's ``AgentConfig.max_climb`` default (habitat-lab
# default_structured_configs.py), which is habitat-sim's ``NavMeshSettings.agent_max_climb`` default too.
# Lower things neither block the embedded navigation grid nor count as obstacles in the projected maps.
MAX_CLIMB_M = 0.2


class Occupancy(IntEnum):
    """Occupancy classes of the 3-class maps (o_t and its targets)."""

    VOID = 0
    OCCUPIED = 1
    FREE = 2


NUM_OCCUPANCY_CLASSES = 3


@dataclass(frozen=True)
class MapGeometry:
    """Egocentric map geometry: a square grid centred on the agent, agent facing up.

    ``heatmap_downsample`` relates the map to the waypoint heatmaps (192 / 8 = 24).
    """

    size: int = 192
    cell_size: float = 0.05
    heatmap_downsample: int = 8

    @property
    def extent_m(self) -> float:
        return self.size * self.cell_size

    @property
    def center(self) -> int:
        """Row (and column) index of the agent's cell."""
        return self.size // 2

    @property
    def heatmap_size(self) -> int:
        return self.size // self.heatmap_downsample

    @property
    def heatmap_cell_size(self) -> float:
        return self.cell_size * self.heatmap_downsample

    def local_to_cell(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Agent-local (x right, z backward) metres -> continuous (row, col) map coordinates.

        ``floor`` of the result is the integer cell; cell centres sit at integer + 0.5.
        """
        row = self.size / 2 + np.asarray(z) / self.cell_size
        col = self.size / 2 + np.asarray(x) / self.cell_size
        return row, col

    def cell_to_local(self, row: np.ndarray, col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous (row, col) map coordinates -> agent-local (x, z) metres (inverse of local_to_cell); arrays
        and tensors (on their own device) alike."""
        row, col = (v if hasattr(v, "shape") else np.asarray(v) for v in (row, col))
        x = (col - self.size / 2) * self.cell_size
        z = (row - self.size / 2) * self.cell_size
        return x, z


DEFAULT_MAP = MapGeometry()
LARGE_MAP = MapGeometry(size=384)

# Waypoints (paper Sec. 3.2 and appendix).
NUM_WAYPOINTS = 10
HEATMAP_SIGMA_CELLS = 1.0
PCW_THRESHOLD_M = 1.92


def yaw_of_direction(dx: float, dz: float) -> float:
    """Yaw (radians about +y, counter-clockwise seen from above) of an agent whose forward (-z local) points
    along the world direction (dx, dz): forward(yaw) = (-sin yaw, -cos yaw)."""
    return math.atan2(-float(dx), -float(dz))


def quaternion_to_coeffs(rotation: Any) -> np.ndarray:
    """A rotation as [x, y, z, w] (float64): a numpy-quaternion (w, x, y, z), a magnum-like quaternion
    (``vector`` + ``scalar``) or anything array-like of 4 coefficients already in [x, y, z, w] order."""
    try:
        import quaternion as npq
    except ImportError:  # pragma: no cover - numpy-quaternion comes with habitat
        npq = None
    if npq is not None and isinstance(rotation, npq.quaternion):
        return np.array([rotation.x, rotation.y, rotation.z, rotation.w], dtype=np.float64)
    if not isinstance(rotation, np.ndarray) and hasattr(rotation, "vector") and hasattr(rotation, "scalar"):
        return np.array([*rotation.vector, rotation.scalar], dtype=np.float64)  # magnum.Quaternion
    coeffs = np.asarray(rotation, dtype=np.float64).reshape(-1)
    if coeffs.shape != (4,):
        raise ValueError(f"expected a quaternion or 4 coefficients [x, y, z, w], got {rotation!r}")
    return coeffs


def quaternion_from_coeffs(rotation: Any) -> Any:
    """A unit ``quaternion.quaternion`` (numpy-quaternion, habitat's type) from anything
    :func:`quaternion_to_coeffs` accepts; a zero quaternion is a ValueError."""
    import quaternion as npq

    x, y, z, w = quaternion_to_coeffs(rotation)
    q = npq.quaternion(w, x, y, z)
    n = abs(q)
    if not n > 1e-9:
        raise ValueError(f"rotation {rotation!r} is not a valid quaternion")
    return q / n


def sensor_rotation_matrix(orientation: Sequence[float]) -> np.ndarray:
    """(3, 3) rotation of a sensor ``orientation`` [x, y, z] (Euler radians: pitch, yaw, roll) in the agent
    frame, as habitat-sim applies it: rotate about x, then y, then z, i.e. ``Rz @ Ry @ Rx``."""
    pitch, yaw, roll = (float(v) for v in orientation)
    cx, sx, cy, sy = math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    cz, sz = math.cos(roll), math.sin(roll)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


def yaw_from_quaternion_coeffs(q_xyzw: np.ndarray) -> float:
    """Rotation about +y (radians, counter-clockwise seen from above) of a y-axis quaternion [x, y, z, w].

    Turning left (habitat's ``turn_left``) increases yaw.
    """
    x, y, z, w = (float(c) for c in q_xyzw)
    return math.atan2(2.0 * (w * y + x * z), 1.0 - 2.0 * (y * y + x * x))


def quaternion_coeffs_from_yaw(yaw: float) -> np.ndarray:
    """A rotation of ``yaw`` radians about +y as [x, y, z, w] (R2R-VLNCE's storage order)."""
    return np.array([0.0, math.sin(yaw / 2.0), 0.0, math.cos(yaw / 2.0)], dtype=np.float64)


def heading_from_yaw(yaw: float) -> float:
    """habitat's HeadingSensor value for an agent of the given yaw (used in the leaderboard file).

    HeadingSensor rotates [0, 0, -1] by the *inverse* rotation, giving (sin yaw, 0, -cos yaw), and returns
    ``cartesian_to_polar(-hv[2], hv[0])[1]`` = atan2(sin yaw, cos yaw): the yaw wrapped to (-pi, pi].
    """
    return math.atan2(math.sin(yaw), math.cos(yaw))


def world_to_local(points_xz: np.ndarray, agent_xz: np.ndarray, agent_yaw: float) -> np.ndarray:
    """World (x, z) points -> the agent's local (x right, z backward) frame. Shape (..., 2)."""
    d = np.asarray(points_xz, dtype=np.float64) - np.asarray(agent_xz, dtype=np.float64)
    c, s = math.cos(agent_yaw), math.sin(agent_yaw)
    # Local axes in world: right = (cos, -sin), back = (sin, cos) for a rotation of yaw about +y.
    lx = d[..., 0] * c - d[..., 1] * s
    lz = d[..., 0] * s + d[..., 1] * c
    return np.stack([lx, lz], axis=-1)


def local_to_world(points_local: np.ndarray, agent_xz: np.ndarray, agent_yaw: float) -> np.ndarray:
    """Inverse of :func:`world_to_local`. Shape (..., 2)."""
    p = np.asarray(points_local, dtype=np.float64)
    c, s = math.cos(agent_yaw), math.sin(agent_yaw)
    wx = p[..., 0] * c + p[..., 1] * s
    wz = -p[..., 0] * s + p[..., 1] * c
    return np.stack([wx, wz], axis=-1) + np.asarray(agent_xz, dtype=np.float64)
