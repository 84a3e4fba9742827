"""A greedy shortest-path follower that uses only habitat's Simulator API.

It stands in for habitat-sim's ``GreedyGeodesicFollower`` (which habitat's ``ShortestPathFollower`` needs):
it turns towards the first corner of ``get_straight_shortest_path_points`` and moves forward, stopping within
``goal_radius`` (geodesic) of the goal. Works on habitat-sim's ``Sim-v0`` as well as ``CM2Embedded-v0``.

Thrashing (``fix_thrashing``, as habitat-sim's follower): when the last ``thrashing_threshold`` actions towards
the same goal alternate left / right, the follower steps forward once instead of turning again (habitat-sim
re-plans a whole action sequence; one forward step is the simple version: it changes the position, hence the
geometry that made the turns oscillate). The history restarts when the goal changes.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import Any, Optional, Union

import numpy as np
import quaternion

from habitat_extensions.conventions import (
    FORWARD_STEP_M,
    TURN_ANGLE_DEG,
    Action,
    quaternion_from_coeffs,
    yaw_of_direction,
)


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
        fix_thrashing: bool = False,
        thrashing_threshold: int = 16,
    ) -> None:
        self.sim = sim
        self.goal_radius = float(goal_radius)
        self.fix_thrashing = bool(fix_thrashing)
        self.thrashing_threshold = int(thrashing_threshold)
        if self.fix_thrashing and self.thrashing_threshold < 2:
            raise ValueError(f"thrashing_threshold must be >= 2, got {thrashing_threshold}")
        self._history: deque[Action] = deque(maxlen=max(self.thrashing_threshold, 2))
        self._last_goal: Optional[np.ndarray] = None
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

    def reset(self) -> None:
        """Forget the action history (thrashing detection)."""
        self._history.clear()
        self._last_goal = None

    def _thrashing(self) -> bool:
        """The last ``thrashing_threshold`` actions alternate TURN_LEFT / TURN_RIGHT."""
        h = self._history
        if len(h) < self.thrashing_threshold:
            return False
        turns = (Action.TURN_LEFT, Action.TURN_RIGHT)
        return all(a in turns for a in h) and all(a != b for a, b in zip(h, list(h)[1:]))

    def get_next_action(self, goal_pos: Union[Sequence[float], np.ndarray]) -> Any:
        goal = np.asarray(goal_pos, dtype=np.float64)
        if self._last_goal is None or not np.array_equal(goal, self._last_goal):
            self._history.clear()
            self._last_goal = goal.copy()
        action = self._next_action(goal)
        if self.fix_thrashing and action in (Action.TURN_LEFT, Action.TURN_RIGHT):
            self._history.append(action)
            if self._thrashing():
                action = Action.MOVE_FORWARD
        if action != Action.TURN_LEFT and action != Action.TURN_RIGHT:
            self._history.clear()
        return self.keys[action]

    def _next_action(self, goal: np.ndarray) -> Action:
        state = self.sim.get_agent_state()
        pos = np.asarray(state.position, dtype=np.float64)
        dist = float(self.sim.geodesic_distance(pos, [goal]))
        if not math.isfinite(dist) or dist <= self.goal_radius:
            return Action.STOP
        step = self._cfg("forward_step_size", FORWARD_STEP_M)
        turn = math.radians(self._cfg("turn_angle", TURN_ANGLE_DEG))
        path = [
            np.asarray(p, dtype=np.float64) for p in self.sim.get_straight_shortest_path_points(pos, goal)
        ]
        target = next((p for p in path[1:] if math.hypot(p[0] - pos[0], p[2] - pos[2]) > 0.05), goal)
        forward = quaternion.rotate_vectors(
            quaternion_from_coeffs(state.rotation), np.array([0.0, 0.0, -1.0])
        )
        delta = target - pos
        diff = yaw_of_direction(delta[0], delta[2]) - yaw_of_direction(forward[0], forward[2])
        diff = math.atan2(math.sin(diff), math.cos(diff))
        if diff > turn / 2 + 1e-6:
            return Action.TURN_LEFT
        if diff < -turn / 2 - 1e-6:
            return Action.TURN_RIGHT
        # Facing the goal with less than a step to go: a forward step would overshoot and not get closer.
        if target is goal or np.allclose(target, path[-1]):
            remaining = math.hypot(delta[0], delta[2])
            if remaining < step and abs(remaining - step) >= remaining:
                return Action.STOP
        return Action.MOVE_FORWARD

    def next_action_along(self, goal_pos: Union[Sequence[float], np.ndarray]) -> Any:
        """habitat-sim ``GreedyGeodesicFollower`` name of :meth:`get_next_action`."""
        return self.get_next_action(goal_pos)
