"""Controller rules and the FMM local planner on synthetic egocentric maps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cm2_habitat.controller import DDPPOLocalPolicy, WaypointController, select_short_term_goal, should_stop
from cm2_habitat.planner import FMMPlanner, PlannerConfig, distance_field
from habitat_extensions.conventions import DEFAULT_MAP, FORWARD_STEP_M, TURN_ANGLE_DEG, Action


def test_short_term_goal_is_the_waypoint_after_the_closest() -> None:
    # Waypoints along -z (ahead); the agent (origin) is closest to waypoint 2 (0-based) at z = -0.1.
    wps = np.stack([np.zeros(6), np.array([2.0, 1.0, -0.1, -1.0, -2.0, -3.0])], axis=1)
    assert select_short_term_goal(wps) == 3
    # Closest is the last one: stays on the last.
    assert select_short_term_goal(wps[:3]) == 2
    # Closest is the first (start): goes to the second.
    assert select_short_term_goal(np.array([[0.0, 0.0], [0.0, -1.0], [0.0, -2.0]])) == 1


def test_stop_rule_needs_distance_and_confidence() -> None:
    wps = np.array([[0.0, 2.0], [0.0, -1.0], [0.3, -0.3]])  # goal 0.42 m away
    assert should_stop(wps, np.array([1.0, 1.0, 0.61]), tau=0.5, gamma=0.6)
    assert not should_stop(wps, np.array([1.0, 1.0, 0.59]), tau=0.5, gamma=0.6)  # not confident
    assert not should_stop(wps, np.array([1.0, 1.0, 0.9]), tau=0.4, gamma=0.6)  # too far
    controller = WaypointController(tau=0.5, gamma=0.6)
    free = np.zeros((DEFAULT_MAP.size,) * 2, dtype=bool)
    out = controller.act(wps, np.array([1.0, 1.0, 0.9]), free)
    assert out.stop and out.action == Action.STOP
    out = controller.act(wps, np.array([1.0, 1.0, 0.2]), free)
    assert not out.stop and out.action != Action.STOP


def test_distance_field_goes_around_a_wall() -> None:
    free = np.ones((40, 40), dtype=bool)
    free[20, 0:35] = False  # wall with a gap on the right
    field = distance_field(free, (10.5, 10.5))
    assert field[10, 10] == 0.0
    # Straight-line distance through the wall is 20 cells; around the gap it is much longer.
    assert field[30, 10] > 40
    assert field[20, 5] >= 1e9  # inside the wall: unreachable


def test_distance_field_of_a_walled_in_goal_cell() -> None:
    """skfmm has no zero level set when the goal cell has no traversable neighbour; only the goal is reachable."""
    free = np.ones((20, 20), dtype=bool)
    free[4:7, 4:7] = False
    free[5, 5] = True  # the goal cell, closed in on all sides
    field = distance_field(free, (5.5, 5.5))
    assert field[5, 5] == 0.0
    assert (np.delete(field.flatten(), 5 * 20 + 5) >= 1e9).all()
    # The planner then heads straight for it (goal up and to the left of the agent at the map centre).
    occupied = np.zeros((DEFAULT_MAP.size, DEFAULT_MAP.size), dtype=bool)
    c = DEFAULT_MAP.center
    occupied[c - 40 : c - 37, c - 41 : c - 38] = True
    occupied[c - 39, c - 40] = False
    action = FMMPlanner(PlannerConfig(obstacle_inflation_m=0.0), DEFAULT_MAP).act(
        occupied, (c - 38.5, c - 39.5)
    )
    assert action == int(Action.TURN_LEFT)


def _simulate(occupied: np.ndarray, goal_world_rc: np.ndarray, max_steps: int = 300) -> tuple[bool, int]:
    """Drive an agent on a fixed world grid (same resolution as the egocentric map) with the planner."""
    geometry = DEFAULT_MAP
    planner = FMMPlanner(PlannerConfig(obstacle_inflation_m=0.1, goal_radius_m=0.3), geometry)
    pos = np.array([occupied.shape[0] / 2.0, occupied.shape[1] / 2.0])  # (row, col) in the world grid
    yaw = 0.0  # counter-clockwise; 0 faces up (decreasing row)
    step = FORWARD_STEP_M / geometry.cell_size
    previous = None
    for t in range(max_steps):
        # Egocentric crop: rotate the world grid into the agent frame (nearest neighbour).
        rr, cc = np.meshgrid(np.arange(geometry.size) + 0.5, np.arange(geometry.size) + 0.5, indexing="ij")
        dr, dc = rr - geometry.size / 2, cc - geometry.size / 2
        # local (dr, dc) -> world: forward (-1, 0) -> (-cos, -sin), right (0, 1) -> (-sin, cos).
        wr = pos[0] + dr * math.cos(yaw) - dc * math.sin(yaw)
        wc = pos[1] + dr * math.sin(yaw) + dc * math.cos(yaw)
        wri, wci = np.floor(wr).astype(int), np.floor(wc).astype(int)
        inside = (wri >= 0) & (wri < occupied.shape[0]) & (wci >= 0) & (wci < occupied.shape[1])
        ego = np.zeros((geometry.size,) * 2, dtype=bool)
        ego[inside] = occupied[wri[inside], wci[inside]]
        d = goal_world_rc - pos
        goal_local = np.array(
            [d[0] * math.cos(yaw) + d[1] * math.sin(yaw), -d[0] * math.sin(yaw) + d[1] * math.cos(yaw)]
        )
        action = planner.act(ego, tuple(goal_local + geometry.size / 2), previous)
        previous = action
        if action is None:
            return True, t
        if action == Action.MOVE_FORWARD:
            new = pos + step * np.array([-math.cos(yaw), -math.sin(yaw)])
            if occupied[int(new[0]), int(new[1])]:
                return False, t  # collision
            pos = new
        elif action == Action.TURN_LEFT:
            yaw += math.radians(TURN_ANGLE_DEG)
        else:
            yaw -= math.radians(TURN_ANGLE_DEG)
    return False, max_steps


def test_planner_reaches_goal_around_obstacle() -> None:
    size = DEFAULT_MAP.size
    occupied = np.zeros((size, size), dtype=bool)
    # A wall 1 m in front of the agent, 3 m wide, goal 2.5 m straight ahead behind it.
    c = size // 2
    occupied[c - 22 : c - 18, c - 30 : c + 30] = True
    goal = np.array([c - 50.0, c + 0.5])
    reached, steps = _simulate(occupied, goal)
    assert reached, "planner did not reach the goal behind the wall"
    # A straight line would be 50 cells = 2.5 m = 10 forward steps; the detour costs more but stays bounded.
    assert 12 <= steps <= 120


def test_planner_turns_towards_a_goal_behind() -> None:
    planner = FMMPlanner(PlannerConfig(), DEFAULT_MAP)
    free = np.zeros((DEFAULT_MAP.size,) * 2, dtype=bool)
    c = DEFAULT_MAP.size / 2
    assert planner.act(free, (c, c - 40)) == Action.TURN_LEFT  # goal on the left
    assert planner.act(free, (c, c + 40)) == Action.TURN_RIGHT
    assert planner.act(free, (c - 40, c)) == Action.MOVE_FORWARD
    assert planner.act(free, (c - 2, c)) is None  # within the goal radius


def test_ddppo_local_policy_missing_checkpoint_is_a_clear_error(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match=r"ddppo_checkpoint"):
        DDPPOLocalPolicy("", num_envs=1)
    with pytest.raises(FileNotFoundError, match=r"does-not-exist.pth"):
        DDPPOLocalPolicy(str(tmp_path / "does-not-exist.pth"), num_envs=1)
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"bad.pth"):
        DDPPOLocalPolicy(str(bad), num_envs=1)


def test_planner_never_undoes_its_last_turn() -> None:
    planner = FMMPlanner(PlannerConfig(obstacle_inflation_m=0.0), DEFAULT_MAP)
    free = np.zeros((DEFAULT_MAP.size, DEFAULT_MAP.size), dtype=bool)
    c = DEFAULT_MAP.center
    goal = (c - 40.0, c + 20.0)  # 2 m ahead, 1 m to the right: a right turn
    assert planner.act(free, goal) == int(Action.TURN_RIGHT)
    # Right after a left turn, turning right would undo it: step forward where that is free ...
    assert planner.act(free, goal, previous_action=int(Action.TURN_LEFT)) == int(Action.MOVE_FORWARD)
    # ... and keep turning left where a wall blocks the step.
    walled = free.copy()
    walled[c - 6 : c - 3, c - 3 : c + 3] = True
    assert planner.act(walled, goal, previous_action=int(Action.TURN_LEFT)) == int(Action.TURN_LEFT)
    # A turn in the same direction as the last one is left alone.
    assert planner.act(free, goal, previous_action=int(Action.TURN_RIGHT)) == int(Action.TURN_RIGHT)


def test_an_unreachable_goal_is_replaced_by_the_nearest_reachable_cell() -> None:
    planner = FMMPlanner(PlannerConfig(obstacle_inflation_m=0.0), DEFAULT_MAP)
    c = DEFAULT_MAP.center
    traversable = np.ones((DEFAULT_MAP.size, DEFAULT_MAP.size), dtype=bool)
    traversable[c - 50 : c - 29, c - 10 : c + 11] = False  # a 1 m box 1.5-2.5 m ahead
    goal = planner.reachable_goal(traversable, np.array([c - 36.5, c + 0.5]))  # inside, in its near half
    np.testing.assert_allclose(goal, [c - 28.5, c + 0.5])  # the free cell just in front of it
    free_goal = np.array([c - 60.5, c + 0.5])
    assert planner.reachable_goal(traversable, free_goal) is free_goal


def test_controller_moves_on_to_the_next_waypoint_once_the_short_term_goal_is_reached() -> None:
    controller = WaypointController(planner=FMMPlanner(PlannerConfig(obstacle_inflation_m=0.0), DEFAULT_MAP))
    occupied = np.zeros((DEFAULT_MAP.size, DEFAULT_MAP.size), dtype=bool)
    # The closest waypoint is 0 (behind); the short-term goal 1 is 0.1 m ahead (reached), 2 is 2 m ahead.
    waypoints = np.array([[0.0, 0.3], [0.0, -0.1], [0.0, -2.0], [0.0, -4.0]])
    out = controller.act(waypoints, np.zeros(4), occupied)
    assert (out.action, out.goal_index, out.stop) == (int(Action.MOVE_FORWARD), 2, False)


def test_an_unconfident_goal_is_no_short_term_goal_when_asked() -> None:
    """The authors' public code: below gamma the goal is dropped from the candidates (off by default)."""
    planner = FMMPlanner(PlannerConfig(obstacle_inflation_m=0.0), DEFAULT_MAP)
    occupied = np.zeros((DEFAULT_MAP.size, DEFAULT_MAP.size), dtype=bool)
    # Closest is the second-to-last waypoint (1.1 m to the left); the goal is 2 m to the right.
    waypoints = np.array([[0.0, 3.0], [0.0, 2.0], [-1.0, 0.5], [2.0, 0.0]])
    unconfident, confident = np.array([1.0, 1.0, 1.0, 0.3]), np.array([1.0, 1.0, 1.0, 0.9])
    out = WaypointController(planner=planner).act(waypoints, unconfident, occupied)
    assert (out.goal_index, out.action) == (3, int(Action.TURN_RIGHT))  # the paper's rule: on to the goal
    skipping = WaypointController(planner=planner, skip_unconfident_goal=True)
    out = skipping.act(waypoints, unconfident, occupied)
    assert (out.goal_index, out.action) == (2, int(Action.TURN_LEFT))  # back to the last confident waypoint
    out = skipping.act(waypoints, confident, occupied)
    assert (out.goal_index, out.action) == (
        3,
        int(Action.TURN_RIGHT),
    )  # a confident goal is a candidate again
