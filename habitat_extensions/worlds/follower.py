"""A greedy shortest-path follower that uses only habitat's Simulator API.

It stands in for habitat-sim's ``GreedyGeodesicFollower`` (which habitat's ``ShortestPathFollower`` needs):
it turns towards the first corner of ``get_straight_shortest_path_points`` and moves forward, stopping within
``goal_radius`` (geodesic) of the goal. Works on habitat-sim's ``Sim-v0`` as well as ``CM2Embedded-v0``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Union

import numpy as np
import quaternion

from habitat_extensions.conventions import FORWARD_STEP_M, TURN_ANGLE_DEG, Action


def _yaw_of_direction(v: np.ndarray) -> float:
    """Yaw (about +y, counter-clockwise) of an agent whose forward (-z local) points along ``v``."""
    return math.atan2(-float(v[0]), -float(v[2]))


class GreedyFollower:
    """``get_next_action(goal_pos) -> action id`` along the shortest path (STOP within ``goal_radius``)."""

    def __init__(
        self,
        sim: Any,
        goal_radius: float,
        stop_key: Any = Action.STOP,
        forward_key: Any = Action.MOVE_FORWARD,
        left_key: Any = Action.TURN_LEFT,
        right_key: Any = Action.TURN_RIGHT,
    ) -> None:
        self.sim = sim
        self.goal_radius = float(goal_radius)
        self.keys = {
            Action.STOP: stop_key,
            Action.MOVE_FORWARD: forward_key,
            Action.TURN_LEFT: left_key,
            Action.TURN_RIGHT: right_key,
        }

    def _cfg(self, name: str, default: float) -> float:
        cfg = getattr(self.sim, "habitat_config", None)
        try:
            return float(cfg[name]) if cfg is not None and name in cfg else default
        except TypeError:
            return default

    def get_next_action(self, goal_pos: Union[Sequence[float], np.ndarray]) -> Any:
        goal = np.asarray(goal_pos, dtype=np.float64)
        state = self.sim.get_agent_state()
        pos = np.asarray(state.position, dtype=np.float64)
        dist = float(self.sim.geodesic_distance(pos, [goal]))
        if not math.isfinite(dist) or dist <= self.goal_radius:
            return self.keys[Action.STOP]
        step = self._cfg("forward_step_size", FORWARD_STEP_M)
        turn = math.radians(self._cfg("turn_angle", TURN_ANGLE_DEG))
        path = [
            np.asarray(p, dtype=np.float64) for p in self.sim.get_straight_shortest_path_points(pos, goal)
        ]
        target = next((p for p in path[1:] if math.hypot(p[0] - pos[0], p[2] - pos[2]) > 0.05), goal)
        rot = state.rotation
        if not isinstance(rot, quaternion.quaternion):
            x, y, z, w = np.asarray(rot, dtype=np.float64)
            rot = quaternion.quaternion(w, x, y, z)
        forward = quaternion.rotate_vectors(rot, np.array([0.0, 0.0, -1.0]))
        delta = target - pos
        diff = _yaw_of_direction(delta) - _yaw_of_direction(forward)
        diff = math.atan2(math.sin(diff), math.cos(diff))
        if diff > turn / 2 + 1e-6:
            return self.keys[Action.TURN_LEFT]
        if diff < -turn / 2 - 1e-6:
            return self.keys[Action.TURN_RIGHT]
        # Facing the goal with less than a step to go: a forward step would overshoot and not get closer.
        if target is goal or np.allclose(target, path[-1]):
            remaining = math.hypot(delta[0], delta[2])
            if remaining < step and abs(remaining - step) >= remaining:
                return self.keys[Action.STOP]
        return self.keys[Action.MOVE_FORWARD]

    def next_action_along(self, goal_pos: Union[Sequence[float], np.ndarray]) -> Any:
        """habitat-sim ``GreedyGeodesicFollower`` name of :meth:`get_next_action`."""
        return self.get_next_action(goal_pos)
