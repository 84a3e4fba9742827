"""Agent poses on the ground plane (the one place that defines the pose convention used by the maps, the
``relative_pose`` sensor and the policy).

- **pose** ``(x, z, yaw)``: an agent's position on the ground plane and its rotation about +y (radians,
  counter-clockwise seen from above, :func:`habitat_extensions.conventions.yaw_from_quaternion_coeffs`).
  World poses come from the simulator; *episode poses* are relative to the episode start pose: ``(x, z)`` =
  the agent's position in the start pose's local frame (x right of the start heading, z behind it) and
  ``yaw`` = world yaw - start yaw, wrapped to (-pi, pi]. :func:`relative_pose` converts one to the other,
  :func:`compose_pose` back.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from habitat_extensions.conventions import (
    local_to_world,
    quaternion_to_coeffs,
    world_to_local,
    yaw_from_quaternion_coeffs,
)


def wrap_angle(angle: float) -> float:
    """An angle wrapped to (-pi, pi]."""
    return math.atan2(math.sin(angle), math.cos(angle))


def pose_from_position_rotation(position: Sequence[float], rotation: Any) -> np.ndarray:
    """World pose (3,) ``[x, z, yaw]`` of an agent at ``position`` (x, y, z) with ``rotation`` (see above)."""
    return np.array(
        [float(position[0]), float(position[2]), yaw_from_quaternion_coeffs(quaternion_to_coeffs(rotation))],
        dtype=np.float64,
    )


def relative_pose(pose: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """World pose(s) (..., 3) -> pose(s) in the frame of the world pose ``origin`` (3,) (episode poses)."""
    pose = np.asarray(pose, dtype=np.float64)
    xz = world_to_local(pose[..., :2], origin[:2], float(origin[2]))
    yaw = np.arctan2(np.sin(pose[..., 2] - origin[2]), np.cos(pose[..., 2] - origin[2]))
    return np.concatenate([xz, yaw[..., None]], axis=-1)


def compose_pose(origin: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Inverse of :func:`relative_pose`: episode pose(s) (..., 3) -> world pose(s), given the world ``origin``."""
    pose = np.asarray(pose, dtype=np.float64)
    xz = local_to_world(pose[..., :2], origin[:2], float(origin[2]))
    yaw = np.arctan2(np.sin(pose[..., 2] + origin[2]), np.cos(pose[..., 2] + origin[2]))
    return np.concatenate([xz, yaw[..., None]], axis=-1)


__all__ = ["compose_pose", "pose_from_position_rotation", "relative_pose", "wrap_angle"]
