"""Evaluation's workers render, compute and ship only what the policy reads, with the segmenter's chi_hat from
the workers (``segmented_semantics``) or from the main process (``cm2.segmenter.runs_in``); CM2-GT builds no
chi_hat; the mapper's maps never alias the reused observation buffers; the one-hot of the model inputs is
F.one_hot's, bit for bit."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from habitat.config import read_write
from tiny_config import TINY_MODEL

from cm2_habitat.evaluation import eval_config
from cm2_habitat.observations import (
    CAMERA_UUIDS,
    PROJECTED_SEMANTICS,
    SEGMENTED_SEMANTICS,
    ObservationMapper,
    chi_hat_observation,
    main_process_segmenter,
    model_inputs,
)
from cm2_habitat.policy import CM2Policy
from cm2_habitat.registration import compose_config, register_all
from habitat_extensions.conventions import DEFAULT_MAP, MapGeometry
from habitat_extensions.semantics import NUM_CM2_CLASSES
from habitat_extensions.task.mapping import CameraIntrinsics

register_all()


def _cameras(cfg) -> set[str]:
    sensors = cfg.habitat.simulator.agents.main_agent.sim_sensors.values()
    return {CAMERA_UUIDS[s.type] for s in sensors}


@pytest.mark.parametrize(
    ("name", "overrides", "lab", "cameras"),
    [
        ("cm2_gt", [], {"relative_pose", "instruction_tokens", "gt_semantic_map"}, {"depth"}),
        # CM2-GT never reads chi_hat: GT semantics add nothing (experiments used to force them on).
        (
            "cm2_gt",
            ["cm2.segmenter.use_gt_semantics=True"],
            {"relative_pose", "instruction_tokens", "gt_semantic_map"},
            {"depth"},
        ),
        # The env workers segment (auto's choice without CUDA): segmented_semantics from RGB.
        (
            "cm2",
            ["cm2.segmenter.runs_in=env_workers"],
            {"relative_pose", "instruction_tokens", "segmented_semantics"},
            {"depth", "rgb"},
        ),
        ("cm2", ["cm2.segmenter.runs_in=main"], {"relative_pose", "instruction_tokens"}, {"depth", "rgb"}),
        (
            "cm2",
            ["cm2.segmenter.use_gt_semantics=True"],
            {"relative_pose", "instruction_tokens", "projected_semantics"},
            {"depth", "semantic"},
        ),
    ],
)
def test_eval_workers_produce_only_what_the_policy_reads(name, overrides, lab, cameras) -> None:
    config = compose_config(name, overrides)
    assert _cameras(config) == {"rgb", "depth", "semantic"}  # training configs keep every camera
    cfg = eval_config(config, "val_unseen", policy_only=True)
    assert set(cfg.habitat.task.lab_sensors) == lab
    assert _cameras(cfg) == cameras
    # Frames (RGB pictures) need everything: nothing is dropped then.
    everything = eval_config(config, "val_unseen", policy_only=False)
    assert _cameras(everything) == {"rgb", "depth", "semantic"}
    assert lab <= set(everything.habitat.task.lab_sensors)


def test_the_workers_segmenter_has_cm2s_settings(tmp_path) -> None:
    segmenter = tmp_path / "seg.pth"
    config = compose_config(
        "cm2",
        [
            *TINY_MODEL,
            f"cm2.segmenter.checkpoint={segmenter}",
            "cm2.segmenter.input_downsample=2",
            "cm2.eval.precision=float32",
            "cm2.segmenter.runs_in=env_workers",
        ],
    )
    sensor = eval_config(config, "val_unseen", policy_only=True).habitat.task.lab_sensors.segmented_semantics
    assert sensor.type == "SegmentedSemanticsSensor" and sensor.checkpoint == str(segmenter)
    assert (sensor.input_downsample, sensor.precision) == (2, "float32")
    assert (sensor.map_size, sensor.cell_size) == (config.cm2.model.map_size, config.cm2.model.cell_size)
    # The main process loads the checkpoint itself first: one clear error, not workers dying at start-up.
    with pytest.raises(FileNotFoundError, match=r"seg\.pth.*cm2\.segmenter\.checkpoint"):
        main_process_segmenter(config.cm2, torch.device("cpu"))


def test_auto_segments_in_the_workers_only_without_cuda(monkeypatch) -> None:
    config = compose_config("cm2", [])
    assert config.cm2.segmenter.runs_in == "auto"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert chi_hat_observation(config.cm2) == SEGMENTED_SEMANTICS
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert chi_hat_observation(config.cm2) is None  # batched on the GPU in the main process
    with read_write(config):
        config.cm2.segmenter.runs_in = "env_worker"
    with pytest.raises(ValueError, match=r"cm2\.segmenter\.runs_in must be one of .*'env_worker'"):
        chi_hat_observation(config.cm2)


def test_mapper_maps_are_not_views_of_the_observations() -> None:
    """batch_obs refills the same buffers every step; a collector keeps the maps until its episode ends."""
    geometry = MapGeometry(size=16, cell_size=0.1)
    camera = CameraIntrinsics(width=8, height=8, hfov_deg=90.0, position=(0.0, 1.25, 0.0), max_depth=10.0)
    mapper = ObservationMapper(1, camera, geometry, None, PROJECTED_SEMANTICS, torch.device("cpu"))
    observations = {
        "depth": torch.full((1, 8, 8, 1), 0.2),
        "relative_pose": torch.zeros(1, 3),
        PROJECTED_SEMANTICS: torch.full((1, 16, 16), 5, dtype=torch.uint8),
    }
    maps = mapper.step(observations, torch.tensor([True]))
    kept = {k: v.clone() for k, v in maps.items()}
    for value in observations.values():
        value.fill_(3)  # the next step's observations, in the same buffers
    assert all(torch.equal(maps[k], kept[k]) for k in maps)
    assert (maps["semantic_projection"] == 5).all()


def test_cm2_gt_policy_acts_without_any_chi_hat_source() -> None:
    cfg = compose_config(
        "cm2_gt",
        [
            *TINY_MODEL,
            "habitat.simulator.agents.main_agent.sim_sensors.depth_sensor.width=32",
            "habitat.simulator.agents.main_agent.sim_sensors.depth_sensor.height=32",
        ],
    )
    torch.manual_seed(0)
    policy = CM2Policy.from_config(cfg, num_envs=2)
    size = policy.geometry.size
    tokens = torch.zeros(2, 2, 16, dtype=torch.long)
    tokens[:, 0, :3], tokens[:, 1, :3] = torch.tensor([101, 2000, 102]), 1
    observations = {  # no rgb, no projected_semantics
        "depth": torch.full((2, 32, 32, 1), 0.1),
        "relative_pose": torch.zeros(2, 3),
        "instruction_tokens": tokens,
        "gt_semantic_map": torch.randint(0, NUM_CM2_CLASSES, (2, size, size), dtype=torch.uint8),
    }
    out = policy.act(observations, masks=torch.zeros(2, 1, dtype=torch.bool))
    assert out.actions.shape == (2,)
    assert set(out.extras["maps"]) == {"occupancy_input"}
    assert (out.extras["maps"]["occupancy_input"][:, 0] < 255).any()  # the depth was mapped


@pytest.mark.parametrize("shape", [(5, 7), (3, 5, 7), (2, 3, 5, 7)])
def test_model_inputs_one_hot_is_f_one_hot(shape) -> None:
    """cm2's chi_hat becomes its one-hot maps; cm2_gt's ground truth stays class ids (int64), which the map
    encoder convolves as their one-hot maps (tests/test_models.py)."""
    ids = torch.randint(0, NUM_CM2_CLASSES, shape, dtype=torch.uint8)
    pose = torch.zeros(*shape[:-2], 3)
    occupancy = torch.zeros(*shape[:-2], 3, *shape[-2:], dtype=torch.uint8)
    cm2 = model_inputs({"semantic_projection": ids, "occupancy_input": occupancy}, pose, DEFAULT_MAP, "cm2")
    expected = F.one_hot(ids.long(), NUM_CM2_CLASSES).movedim(-1, -3).float()
    assert cm2["semantic_projection"].dtype == torch.float32
    assert torch.equal(cm2["semantic_projection"], expected)
    gt = model_inputs({"gt_semantic": ids}, pose, DEFAULT_MAP, "cm2_gt")
    assert gt["semantic_map_gt"].dtype == torch.int64 and torch.equal(gt["semantic_map_gt"], ids.long())
