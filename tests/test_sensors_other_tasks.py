"""The lab sensors in tasks they were not written for degrade as a user expects: all of
``+extensions=cm2_lab_sensors`` on a PointNav task (no instruction: empty tokens), and a semantic camera that
cannot pair with the depth camera refused when the task is built, naming the sensor to resize. CM2's own
``segmented_semantics`` added from the config store gives the main process's chi_hat, and refuses an unpaired
RGB camera or a missing segmenter by name."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import pointnav_dataset
from test_dataset_world import tiny_dataset_root

from habitat_extensions.embedded.datasets import generate as gen
from habitat_extensions.io import read_json_gz

SIZE = 64


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_dataset_root(tmp_path_factory)


def _pointnav_env(
    tiny_root: Path,
    semantic_size: tuple[int, int] | None = None,
    overrides: tuple[str, ...] = (),
    rgb_size: tuple[int, int] | None = None,
):
    import habitat
    from habitat.config import read_write

    import habitat_extensions.embedded.simulator  # (registers CM2Embedded-v0)
    import habitat_extensions.task.configs  # noqa: F401  (registers the lab sensor configs)

    layout = gen.Layout(tiny_root)
    vln = read_json_gz(Path(layout.data_path_pattern().format(split="val_seen")))["episodes"][0]
    cfg = habitat.get_config(
        "benchmark/nav/pointnav/pointnav_habitat_test.yaml",
        overrides=["+extensions=cm2_lab_sensors", *overrides],
    )
    with read_write(cfg):
        cfg.habitat.simulator.type = "CM2Embedded-v0"
        cfg.habitat.simulator.scene = str(
            layout.scenes_root / vln["scene_id"].removeprefix("data/scene_datasets/")
        )
        for name in ("gt_semantic_map", "gt_occupancy_map"):
            cfg.habitat.task.lab_sensors[name].cache_dir = None
        sensors = cfg.habitat.simulator.agents.main_agent.sim_sensors
        for sensor in sensors.values():
            sensor.width = sensor.height = SIZE
        if semantic_size is not None:
            sensors.semantic_sensor.width, sensors.semantic_sensor.height = semantic_size
        if rgb_size is not None:
            sensors.rgb_sensor.width, sensors.rgb_sensor.height = rgb_size
    dataset = pointnav_dataset(vln, cfg.habitat.simulator.scene)
    return habitat.Env(cfg, dataset=dataset)


def test_all_lab_sensors_on_pointnav_give_empty_instruction_tokens(tiny_root: Path) -> None:
    env = _pointnav_env(tiny_root)
    try:
        obs = env.reset()
        tokens = obs["instruction_tokens"]
        assert tokens.shape == (2, 128) and tokens.dtype == np.int64 and not tokens.any()
        assert obs["projected_semantics"].shape == (192, 192) and obs["projected_semantics"].any()
        obs = env.step(1)  # MOVE_FORWARD
        assert not obs["instruction_tokens"].any()
    finally:
        env.close()


def test_unpaired_semantic_camera_is_refused_when_the_task_is_built(tiny_root: Path) -> None:
    with pytest.raises(ValueError) as err:
        env = _pointnav_env(tiny_root, semantic_size=(640, 480))
        env.close()
    message = str(err.value)
    assert "differ in width, height" in message
    assert f"semantic_sensor.width={SIZE}" in message and f"height={SIZE}" in message


def _segmenter_file(path: Path) -> Path:
    import torch

    from cm2_habitat.checkpoints import atomic_torch_save
    from cm2_habitat.models import RGBSegmentationUNet

    torch.manual_seed(0)
    net = RGBSegmentationUNet(use_depth=False, widths=(4, 8, 8, 16))
    atomic_torch_save({"state_dict": net.state_dict(), "use_depth": False, "widths": [4, 8, 8, 16]}, path)
    return path


def _segmented(checkpoint: Path) -> tuple[str, ...]:
    import cm2_habitat.sensors  # noqa: F401  (registers segmented_semantics and its config)

    key = "habitat.task.lab_sensors.segmented_semantics"
    return (f"+habitat/task/lab_sensors@{key}=segmented_semantics", f"{key}.checkpoint={checkpoint}",
            f"{key}.input_downsample=2")  # fmt: skip


def test_segmented_semantics_is_the_main_process_chi_hat(tiny_root: Path, tmp_path: Path) -> None:
    import torch

    from cm2_habitat.observations import ObservationMapper, load_segmenter
    from habitat_extensions.conventions import DEFAULT_MAP
    from habitat_extensions.task.mapping import CameraIntrinsics

    checkpoint = _segmenter_file(tmp_path / "seg.pth")
    env = _pointnav_env(tiny_root, overrides=_segmented(checkpoint))
    try:
        depth_config = env.sim.habitat_config.agents.main_agent.sim_sensors.depth_sensor
        mapper = ObservationMapper(
            1,
            CameraIntrinsics.from_sensor_config(depth_config),
            DEFAULT_MAP,
            load_segmenter(str(checkpoint), "auto", torch.device("cpu")),
            None,
            torch.device("cpu"),
            segmenter_downsample=2,
        )
        seen = []
        for t in range(4):
            obs = env.reset() if t == 0 else env.step(2)  # TURN_LEFT
            batch = {k: torch.as_tensor(np.asarray(obs[k]))[None] for k in ("rgb", "depth")}
            batch["relative_pose"] = torch.zeros(1, 3)
            expected = mapper.step(batch, torch.tensor([t == 0]))["semantic_projection"][0].numpy()
            chi = obs["segmented_semantics"]
            assert chi.shape == (192, 192) and chi.dtype == np.uint8
            assert np.array_equal(chi, expected), t
            seen.append(int((chi > 0).sum()))
        print("segmented_semantics: projected cells per frame", seen)
        assert min(seen) > 0 and sum(seen) > 100  # real frames, not empty ones that match trivially
    finally:
        env.close()


def test_segmented_semantics_refuses_an_unpaired_rgb_camera_and_a_missing_segmenter(
    tiny_root: Path, tmp_path: Path
) -> None:
    checkpoint = _segmenter_file(tmp_path / "seg.pth")
    with pytest.raises(ValueError) as err:
        _pointnav_env(tiny_root, overrides=_segmented(checkpoint), rgb_size=(32, 48)).close()
    assert "segmented_semantics pairs the pixels of the 'rgb' and 'depth' cameras" in str(err.value)
    assert f"rgb_sensor.width={SIZE}" in str(err.value)
    with pytest.raises(
        FileNotFoundError, match=r"missing\.pth.*lab_sensors\.segmented_semantics\.checkpoint"
    ):
        _pointnav_env(tiny_root, overrides=_segmented(tmp_path / "missing.pth")).close()
