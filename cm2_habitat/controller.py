"""CM2's controller (paper Sec. 3.5): pick the short-term goal among the predicted waypoints, decide STOP, and
reach the goal with a local policy (the weight-free FMM planner, or a user-supplied DD-PPO PointNav checkpoint).

All positions here are egocentric: agent-local metres (x right, z backward; the agent is at (0, 0)) or continuous
map (row, col) with the agent at the map centre facing up.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import torch

from habitat_extensions.conventions import DEFAULT_MAP, Action, MapGeometry

from .planner import FMMPlanner, PlannerConfig, undoes_last_turn


def select_short_term_goal(waypoints_local_xz: np.ndarray) -> int:
    """zeta = 1 + argmin_i ||p_i - agent||: the waypoint after the closest one (clamped to the last).

    Indices are 0-based here: the result is in [1, k-1] for k >= 2. Shape: (k, 2) agent-local metres.
    """
    distances = np.linalg.norm(np.asarray(waypoints_local_xz, dtype=np.float64), axis=-1)
    return int(min(int(np.argmin(distances)) + 1, len(distances) - 1))


def should_stop(waypoints_local_xz: np.ndarray, confidence: np.ndarray, tau: float, gamma: float) -> bool:
    """STOP when the agent is within ``tau`` metres of the last waypoint and its confidence exceeds ``gamma``."""
    goal = np.asarray(waypoints_local_xz, dtype=np.float64)[-1]
    return bool(np.linalg.norm(goal) <= tau and float(np.asarray(confidence)[-1]) > gamma)


@dataclass
class ControllerOutput:
    action: int
    goal_index: int  # zeta (0-based)
    stop: bool


class WaypointController:
    """Decision rule over decoded waypoints + local planning on the occupancy map (one environment)."""

    def __init__(
        self,
        tau: float = 0.5,
        gamma: float = 0.6,
        planner: FMMPlanner | None = None,
        geometry: MapGeometry = DEFAULT_MAP,
        local_policy: DDPPOLocalPolicy | None = None,
        skip_unconfident_goal: bool = False,
    ) -> None:
        self.tau, self.gamma = tau, gamma
        # The authors' public code (not the paper's text): a goal whose confidence is below gamma is not a
        # short-term goal candidate, so the agent waits near the second-to-last waypoint instead of walking on.
        self.skip_unconfident_goal = skip_unconfident_goal
        self.geometry = geometry
        self.planner = planner or FMMPlanner(PlannerConfig(), geometry)
        self.local_policy = local_policy

    def act(
        self,
        waypoints_local_xz: np.ndarray,
        confidence: np.ndarray,
        occupied: np.ndarray,
        depth: np.ndarray | None = None,
        env_index: int = 0,
        previous_action: int | None = None,
    ) -> ControllerOutput:
        """occupied: (H, W) bool obstacles of the egocentric map (observed and/or predicted); previous_action:
        this environment's last action (None at an episode's start), which keeps the agent from dithering."""
        if should_stop(waypoints_local_xz, confidence, self.tau, self.gamma):
            return ControllerOutput(int(Action.STOP), len(waypoints_local_xz) - 1, True)
        waypoints = np.asarray(waypoints_local_xz, dtype=np.float64)
        if self.skip_unconfident_goal and float(np.asarray(confidence)[-1]) <= self.gamma:
            waypoints = waypoints[:-1]
        zeta = select_short_term_goal(waypoints)
        goal_xz = waypoints[zeta]
        if self.local_policy is not None and depth is not None:
            action = self.local_policy.act(env_index, depth, goal_xz)
            if action == int(
                Action.STOP
            ):  # PointNav's STOP means "short-term goal reached", not the episode's
                action = int(Action.TURN_LEFT)
            return ControllerOutput(action, zeta, False)
        # The short-term goal; once it is reached (or is as close as the map lets the agent get), the waypoints
        # after it, so the agent keeps following the path instead of waiting for the next prediction.
        rows, cols = self.geometry.local_to_cell(waypoints[zeta:, 0], waypoints[zeta:, 1])
        action, offset = self.planner.act_on_path(
            occupied, [(float(r), float(c)) for r, c in zip(rows, cols)], previous_action
        )
        if action is not None:
            zeta += offset
        else:
            # Short-term goal reached but not the final one: face the next waypoint instead of waiting.
            nxt = waypoints[min(zeta + 1, len(waypoints) - 1)]
            theta = math.atan2(-nxt[0], -nxt[1])  # counter-clockwise from forward (-z)
            action = int(
                Action.MOVE_FORWARD
                if abs(theta) < math.radians(7.5)
                else (Action.TURN_LEFT if theta > 0 else Action.TURN_RIGHT)
            )
            if undoes_last_turn(action, previous_action):
                action = int(previous_action)  # never undo the last turn (see FMMPlanner.act)
        return ControllerOutput(action, zeta, False)


class DDPPOLocalPolicy:
    """habitat-baselines' DD-PPO PointNav policy (``PointNavResNetPolicy``) as the local policy, as in the paper.

    The checkpoint is a habitat-baselines PPO checkpoint (``{"state_dict", "config"}``) trained with a depth
    sensor and ``pointgoal_with_gps_compass``; the goal is given in polar coordinates relative to the agent.
    """

    def __init__(self, checkpoint_path: str, num_envs: int, device: torch.device | str = "cpu") -> None:
        if not checkpoint_path:
            raise FileNotFoundError(
                "cm2.controller.local_policy=ddppo needs cm2.controller.ddppo_checkpoint: the path to a "
                "habitat-baselines DD-PPO PointNav checkpoint (e.g. gibson-2plus-resnet50.pth)"
            )
        if not os.path.isfile(checkpoint_path):
            raise FileNotFoundError(
                f"DD-PPO checkpoint {checkpoint_path!r} (cm2.controller.ddppo_checkpoint) does not exist"
            )
        from gym import spaces
        from habitat_baselines.rl.ddppo.policy import PointNavResNetPolicy

        try:
            checkpoint = torch.load(checkpoint_path, map_location="cpu", weights_only=False)
            state_dict = checkpoint["state_dict"]
            config = checkpoint["config"]
        except Exception as err:
            raise ValueError(
                f"DD-PPO checkpoint {checkpoint_path!r} is not a habitat-baselines checkpoint "
                f"with 'state_dict' and 'config': {err}"
            ) from err
        self.device = torch.device(device)
        depth_cfg = config.habitat.simulator.agents.main_agent.sim_sensors.depth_sensor
        self.max_depth = float(depth_cfg.max_depth)
        self.min_depth = float(depth_cfg.min_depth)
        self.size = (int(depth_cfg.height), int(depth_cfg.width))
        observation_space = spaces.Dict(
            {
                "depth": spaces.Box(0.0, 1.0, (*self.size, 1), dtype=np.float32),
                "pointgoal_with_gps_compass": spaces.Box(-np.inf, np.inf, (2,), dtype=np.float32),
            }
        )
        self.policy = PointNavResNetPolicy.from_config(config, observation_space, spaces.Discrete(4))
        self.policy.load_state_dict({k.removeprefix("actor_critic."): v for k, v in state_dict.items()})
        self.policy.to(self.device).eval()
        self.hidden = torch.zeros(
            num_envs, self.policy.num_recurrent_layers, self.policy.recurrent_hidden_size, device=self.device
        )
        self.prev_actions = torch.zeros(num_envs, 1, dtype=torch.long, device=self.device)
        self.not_done = torch.zeros(num_envs, 1, dtype=torch.bool, device=self.device)

    def reset(self, env_index: int) -> None:
        self.hidden[env_index] = 0
        self.prev_actions[env_index] = 0
        self.not_done[env_index] = False

    @torch.no_grad()
    def act(self, env_index: int, depth_m: np.ndarray, goal_local_xz: np.ndarray) -> int:
        depth = (np.clip(depth_m, self.min_depth, self.max_depth) - self.min_depth) / (
            self.max_depth - self.min_depth
        )
        depth_t = torch.as_tensor(depth, dtype=torch.float32, device=self.device).reshape(1, *self.size, 1)
        # pointgoal_with_gps_compass: (rho, phi) with phi counter-clockwise from forward.
        x, z = float(goal_local_xz[0]), float(goal_local_xz[1])
        goal = torch.tensor([[math.hypot(x, z), math.atan2(-x, -z)]], dtype=torch.float32, device=self.device)
        i = slice(env_index, env_index + 1)
        result = self.policy.act(
            {"depth": depth_t, "pointgoal_with_gps_compass": goal},
            self.hidden[i],
            self.prev_actions[i],
            self.not_done[i],
            deterministic=True,
        )
        self.hidden[i] = result.rnn_hidden_states
        self.prev_actions[i] = result.actions
        self.not_done[i] = True
        return int(result.actions.item())
