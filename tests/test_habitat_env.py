"""The generated dataset through habitat-lab's own machinery, unpatched: habitat.Env + VLN-v0 + R2RVLN-v1 +
CM2Embedded-v0, composed from ``config/vln_r2r_embedded.yaml`` with ``habitat.get_config(<absolute path>)``
(habitat's own config plugin puts ``pkg://habitat/config`` on hydra's search path, so the ``/benchmark/nav``
default resolves)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from test_dataset_world import tiny_dataset_root

from habitat_extensions.conventions import FORWARD_STEP_M, SUCCESS_DISTANCE_M, Action
from habitat_extensions.embedded.datasets import generate as gen
from habitat_extensions.io import read_json_gz

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / "config" / "vln_r2r_embedded.yaml"


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_dataset_root(tmp_path_factory)


def make_env(root: Path, split: str, size: int = 48):
    import habitat
    from habitat.config import read_write

    import habitat_extensions.embedded.simulator  # noqa: F401  (registers CM2Embedded-v0)

    layout = gen.Layout(root)
    cfg = habitat.get_config(str(CONFIG))
    with read_write(cfg):
        cfg.habitat.dataset.split = split
        cfg.habitat.dataset.data_path = layout.data_path_pattern()
        cfg.habitat.dataset.scenes_dir = str(layout.scenes_root)
        for sensor in cfg.habitat.simulator.agents.main_agent.sim_sensors.values():
            sensor.width = sensor.height = size  # small frames: the tests are about poses and metrics
    return habitat.Env(cfg)


def test_config_composes_stock_task_and_dataset():
    import habitat

    cfg = habitat.get_config(str(CONFIG))
    assert cfg.habitat.simulator.type == "CM2Embedded-v0"
    assert cfg.habitat.task.type == "VLN-v0" and cfg.habitat.dataset.type == "R2RVLN-v1"
    assert cfg.habitat.task.measurements.success.success_distance == SUCCESS_DISTANCE_M
    assert cfg.habitat.dataset.data_path == "data/datasets/R2R_VLNCE_v1-3_embedded/{split}/{split}.json.gz"
    assert cfg.habitat.dataset.scenes_dir == "data/scene_datasets"
    assert cfg.habitat.environment.max_episode_steps == 500


def test_measures_take_their_success_distance_from_the_success_measure():
    import habitat

    import habitat_extensions.task.configs  # noqa: F401  (registers the measure configs)

    cfg = habitat.get_config(str(CONFIG), overrides=["+extensions=vlnce_measures"])
    m = cfg.habitat.task.measurements
    assert m.success.success_distance == SUCCESS_DISTANCE_M
    assert m.oracle_success.success_distance == m.ndtw.success_distance == SUCCESS_DISTANCE_M
    assert "navigation_error_fallback" in m
    cfg = habitat.get_config(
        str(CONFIG),
        overrides=["+extensions=vlnce_measures", "habitat.task.measurements.success.success_distance=2.5"],
    )
    m = cfg.habitat.task.measurements
    assert m.oracle_success.success_distance == m.ndtw.success_distance == 2.5


def test_env_loads_episodes_and_instruction_sensor(tiny_root):
    env = make_env(tiny_root, "val_unseen")
    try:
        assert len(env.episodes) == 9
        obs = env.reset()
        ep = env.current_episode
        assert obs["instruction"]["text"] == ep.instruction.instruction_text
        assert len(obs["instruction"]["tokens"]) == 200 and obs["instruction"]["tokens"][0] > 1
        assert obs["instruction"]["trajectory_id"] == ep.trajectory_id
        assert obs["rgb"].shape == (48, 48, 3) and obs["depth"].shape == (48, 48, 1)
        state = env.sim.get_agent_state()
        np.testing.assert_allclose(state.position, ep.start_position, atol=1e-6)
        assert env.sim.is_navigable(state.position)
    finally:
        env.close()


def _replay(env, gt: dict) -> list[dict]:
    """Replay every episode's gt actions; returns per-episode metrics and the max location error."""
    out = []
    for _ in range(len(env.episodes)):
        env.reset()
        ep = env.current_episode
        g = gt[str(ep.episode_id)]
        err = float(np.abs(env.sim.get_agent_state().position - np.asarray(g["locations"][0])).max())
        for k, action in enumerate(g["actions"]):
            assert not env.episode_over
            env.step(int(action))
            if action != Action.STOP:
                pos = env.sim.get_agent_state().position
                err = max(err, float(np.abs(pos - np.asarray(g["locations"][k + 1])).max()))
        assert env.episode_over
        out.append({**env.get_metrics(), "err": err, "episode_id": ep.episode_id})
    return out


@pytest.mark.parametrize("split", ["val_seen", "val_unseen"])
def test_gt_actions_replay_locations_and_succeed(tiny_root, split):
    gt = read_json_gz(gen.Layout(tiny_root).dataset_dir / split / f"{split}_gt.json.gz")
    env = make_env(tiny_root, split)
    try:
        metrics = _replay(env, gt)
    finally:
        env.close()
    assert len(metrics) == len(gt)
    assert max(m["err"] for m in metrics) < 1e-5  # the same simulator dynamics, step for step
    assert all(m["success"] == 1.0 for m in metrics)
    assert all(m["distance_to_goal"] < 0.5 for m in metrics)
    spl = np.array([m["spl"] for m in metrics])
    assert spl.mean() >= 0.9 and spl.min() > 0.75, spl


def test_greedy_follower_in_env_reaches_every_goal(tiny_root):
    from habitat_extensions.task.follower import GreedyFollower

    results = []
    for split in ("val_seen", "val_unseen"):
        env = make_env(tiny_root, split)
        try:
            for _ in range(len(env.episodes)):
                env.reset()
                goal = env.current_episode.goals[0].position
                follower = GreedyFollower(env.sim, goal_radius=FORWARD_STEP_M)
                while not env.episode_over:
                    env.step(int(follower.get_next_action(goal)))
                results.append(env.get_metrics())
        finally:
            env.close()
    assert len(results) == 3 + 9
    assert all(r["success"] == 1.0 for r in results)
    spl = np.array([r["spl"] for r in results])
    assert spl.mean() >= 0.9, spl


def test_collisions_stop_the_agent_at_walls(tiny_root):
    env = make_env(tiny_root, "val_seen")
    try:
        env.reset()
        positions = [env.sim.get_agent_state().position.copy()]
        collided = []
        for _ in range(100):  # 25 m straight ahead: longer than any house, so a wall must stop it
            env.step(int(Action.MOVE_FORWARD))
            positions.append(env.sim.get_agent_state().position.copy())
            collided.append(env.sim.previous_step_collided)
            if env.episode_over:
                break
        steps = np.linalg.norm(np.diff(np.asarray(positions), axis=0), axis=1)
        assert steps.max() <= FORWARD_STEP_M + 1e-5
        assert any(collided)
        first = collided.index(True)
        assert steps[first] < FORWARD_STEP_M - 1e-4  # the colliding step was cut short
        assert steps[-5:].max() < 1e-4  # pinned at the wall (a corner): no more progress
        assert all(env.sim.is_navigable(p) for p in positions)
        path = float(steps.sum())
        assert path < 25.0 and math.isfinite(path)
    finally:
        env.close()
