"""The lab sensors and measures in habitat's PointNav task on habitat-sim (Sim-v0 on an exported house): the same
check tests/test_sensors.py makes on the embedded simulator, plus one forward step."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("habitat_sim", reason="habitat_sim is not installed: Sim-v0 cannot run")

from conftest import pointnav_dataset
from test_dataset_world import tiny_dataset_root

from habitat_extensions.conventions import Action, Occupancy
from habitat_extensions.embedded.datasets import generate as gen
from habitat_extensions.embedded.habitat_sim_export import HABITAT_SIM_SCENES_ROOT
from habitat_extensions.io import read_json_gz

SIZE = 64


def test_pointnav_task_with_lab_sensors_on_habitat_sim(tmp_path_factory, tmp_path: Path) -> None:
    import habitat
    from habitat.config import read_write

    import habitat_extensions.task.configs  # noqa: F401  (registers the lab sensor / measure configs)

    layout = gen.Layout(tiny_dataset_root(tmp_path_factory))
    vln = read_json_gz(Path(layout.data_path_pattern().format(split="val_seen")))["episodes"][0]
    scene = layout.out / HABITAT_SIM_SCENES_ROOT / vln["scene_id"].removeprefix("data/scene_datasets/")
    assert scene.with_suffix(".navmesh").is_file()
    keys = ("projected_occupancy", "relative_pose", "gt_occupancy_map", "reference_waypoints")
    overrides = [f"+habitat/task/lab_sensors@habitat.task.lab_sensors.{k}={k}" for k in keys]
    overrides += [
        "+habitat/task/measurements@habitat.task.measurements.path_length=path_length",
        "habitat.simulator.habitat_sim_v0.gpu_device_id=-1",
        "habitat.simulator.default_agent_navmesh=False",
    ]
    cfg = habitat.get_config("benchmark/nav/pointnav/pointnav_habitat_test.yaml", overrides=overrides)
    with read_write(cfg):
        cfg.habitat.simulator.type = "Sim-v0"
        cfg.habitat.simulator.scene = str(scene)
        cfg.habitat.task.lab_sensors.gt_occupancy_map.cache_dir = str(tmp_path)
        for sensor in cfg.habitat.simulator.agents.main_agent.sim_sensors.values():
            sensor.width = sensor.height = SIZE
    dataset = pointnav_dataset(vln, cfg.habitat.simulator.scene)
    env = habitat.Env(cfg, dataset=dataset)
    try:
        assert type(env.sim).__name__ == "HabitatSim" and env.task.__class__.__name__ == "NavigationTask"
        obs = env.reset()
        assert obs["projected_occupancy"].shape == (192, 192)
        assert obs["gt_occupancy_map"][96, 96] == Occupancy.FREE
        assert list(tmp_path.glob("*.npz"))  # the scene map was built from habitat-sim's annotations, cached
        assert np.all(obs["reference_waypoints"][:, :2] == -1) and np.all(
            obs["reference_waypoints"][:, 2:] == 0
        )
        for _ in range(6):
            obs = env.step(int(Action.TURN_LEFT))
        turned = math.radians(6 * cfg.habitat.simulator.turn_angle)
        assert obs["relative_pose"][2] == pytest.approx(
            math.atan2(math.sin(turned), math.cos(turned)), abs=1e-5
        )
        np.testing.assert_allclose(obs["relative_pose"][:2], 0.0, atol=1e-5)
        assert (obs["projected_occupancy"] != Occupancy.VOID).sum() > 0
        assert env.get_metrics()["path_length"] == pytest.approx(0.0, abs=1e-6)
        before = np.asarray(env.sim.get_agent_state().position, dtype=np.float64)
        env.step(int(Action.MOVE_FORWARD))
        moved = float(np.linalg.norm(np.asarray(env.sim.get_agent_state().position) - before))
        assert env.get_metrics()["path_length"] == pytest.approx(moved, abs=1e-5) and moved > 0
    finally:
        env.close()
