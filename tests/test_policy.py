"""CM2Policy on synthetic observations: per-env state reset by the not-done masks, waypoints in the episode
frame and in world coordinates, and the leaderboard entry format."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tiny_config import TINY_MODEL

from cm2_habitat.episode_metrics import aggregate
from cm2_habitat.inference import leaderboard_path
from cm2_habitat.policy import CM2Policy, episode_to_world_xyz
from cm2_habitat.registration import compose_config, register_all
from habitat_extensions.conventions import Action, quaternion_coeffs_from_yaw

register_all()


@pytest.fixture(scope="module")
def policy() -> CM2Policy:
    cfg = compose_config(
        "cm2",
        [
            *TINY_MODEL,
            "cm2.segmenter.use_gt_semantics=True",
            "habitat.simulator.agents.main_agent.sim_sensors.depth_sensor.width=32",
            "habitat.simulator.agents.main_agent.sim_sensors.depth_sensor.height=32",
        ],
    )
    torch.manual_seed(0)
    return CM2Policy.from_config(cfg, num_envs=2)


def _observations(pose: list[list[float]]) -> dict[str, torch.Tensor]:
    depth = torch.full((2, 32, 32, 1), 0.1)  # normalised: 1 m everywhere (inside the 3.2 m map)
    tokens = torch.zeros(2, 2, 16, dtype=torch.long)
    tokens[:, 0, :5] = torch.tensor([101, 2000, 2001, 2002, 102])
    tokens[:, 1, :5] = 1
    return {
        "depth": depth,
        "rgb": torch.zeros(2, 32, 32, 3, dtype=torch.uint8),
        "relative_pose": torch.tensor(pose, dtype=torch.float32),
        "instruction_tokens": tokens,
        "projected_semantics": torch.zeros(2, 64, 64, dtype=torch.uint8),
    }


def test_policy_step_and_reset(policy: CM2Policy) -> None:
    obs = _observations([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    out = policy.act(obs, masks=torch.zeros(2, 1, dtype=torch.bool))
    assert out.actions.shape == (2,) and set(out.actions.tolist()) <= {int(a) for a in Action}
    assert out.waypoints_local_xz.shape == (2, 10, 2) and out.confidence.shape == (2, 10)
    # At the episode start the agent frame is the episode frame.
    assert np.allclose(out.waypoints_episode_xz, out.waypoints_local_xz)
    observed = policy.mapper.global_map.occupancy[:, 0].sum(dim=(1, 2))
    assert (observed > 0).all()
    # Env 1 moves on; env 0 starts a new episode: only env 0's map is cleared before its update.
    obs2 = _observations([[0.0, 0.0, 0.0], [0.0, -1.0, 0.5]])
    policy.act(obs2, masks=torch.tensor([[False], [True]]))
    observed2 = policy.mapper.global_map.occupancy[:, 0].sum(dim=(1, 2))
    assert observed2[0] == observed[0]  # same frame at the same pose after a reset
    assert observed2[1] > observed[1]  # accumulated over two poses
    # Waypoints move with the agent: local -> episode frame uses the agent pose.
    out3 = policy.act(obs2, masks=torch.ones(2, 1, dtype=torch.bool))
    x, z, yaw = 0.0, -1.0, 0.5
    lx, lz = out3.waypoints_local_xz[1, 0]
    expected = np.array(
        [x + lx * math.cos(yaw) + lz * math.sin(yaw), z - lx * math.sin(yaw) + lz * math.cos(yaw)]
    )
    assert np.allclose(out3.waypoints_episode_xz[1, 0], expected, atol=1e-6)
    with pytest.raises(ValueError, match="not-done masks"):
        policy.act(obs2)


def test_episode_frame_to_world() -> None:
    start = [1.0, 0.5, 2.0]
    rotation = quaternion_coeffs_from_yaw(math.pi / 2)  # facing -x
    world = episode_to_world_xyz(np.array([[0.0, -1.0], [1.0, 0.0]]), start, rotation)
    # 1 m ahead of a start facing -x is x - 1; 1 m to its right is z - 1.
    assert np.allclose(world, [[0.0, 0.5, 2.0], [1.0, 0.5, 1.0]], atol=1e-9)


def test_leaderboard_entries_and_aggregate() -> None:
    states = [
        {"position": [0.0, 0.0, 0.0], "rotation": list(quaternion_coeffs_from_yaw(0.3))},
        {"position": [0.0, 0.0, -0.25], "rotation": list(quaternion_coeffs_from_yaw(0.3))},
        {"position": [0.0, 0.0, -0.25], "rotation": list(quaternion_coeffs_from_yaw(3.5))},
    ]
    path = leaderboard_path(states, stopped=True)
    assert [e["stop"] for e in path] == [False, False, True]
    assert path[0]["heading"] == pytest.approx(0.3)
    assert path[2]["heading"] == pytest.approx(3.5 - 2 * math.pi)  # wrapped to (-pi, pi]
    assert not any(e["stop"] for e in leaderboard_path(states, stopped=False))
    stats = aggregate(
        [{"success": 1.0, "spl": float("nan"), "pcw": 0.5}, {"success": 0.0, "spl": 0.5, "pcw": 0.7}]
    )
    assert stats["SR"] == 0.5 and stats["SPL"] == 0.5 and stats["SPL_nonfinite_episodes"] == 1
    assert stats["PCW"] == pytest.approx(0.6) and "NE" not in stats
