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
from dataclasses import dataclass
from enum import IntEnum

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
        """Continuous (row, col) map coordinates -> agent-local (x, z) metres (inverse of local_to_cell)."""
        x = (np.asarray(col) - self.size / 2) * self.cell_size
        z = (np.asarray(row) - self.size / 2) * self.cell_size
        return x, z


DEFAULT_MAP = MapGeometry()
LARGE_MAP = MapGeometry(size=384)

# Waypoints (paper Sec. 3.2 and appendix).
NUM_WAYPOINTS = 10
HEATMAP_SIGMA_CELLS = 1.0
PCW_THRESHOLD_M = 1.92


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
