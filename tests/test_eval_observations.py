"""Evaluation's workers render, compute and ship only what the policy reads; CM2-GT builds no chi_hat; the
one-hot of the model inputs is F.one_hot's, bit for bit."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from tiny_config import TINY_MODEL

from cm2_habitat.evaluation import eval_config
from cm2_habitat.observations import CAMERA_UUIDS, model_inputs
from cm2_habitat.policy import CM2Policy
from cm2_habitat.registration import compose_config, register_all
from habitat_extensions.conventions import DEFAULT_MAP
from habitat_extensions.semantics import NUM_CM2_CLASSES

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
        ("cm2", [], {"relative_pose", "instruction_tokens"}, {"depth", "rgb"}),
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
    assert _cameras(eval_config(config, "val_unseen", policy_only=False)) == {"rgb", "depth", "semantic"}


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
    ids = torch.randint(0, NUM_CM2_CLASSES, shape, dtype=torch.uint8)
    pose = torch.zeros(*shape[:-2], 3)
    out = model_inputs({"gt_semantic": ids}, pose, DEFAULT_MAP, "cm2_gt")
    expected = F.one_hot(ids.long(), NUM_CM2_CLASSES).movedim(-1, -3).float()
    assert out["semantic_map_gt"].dtype == torch.float32
    assert torch.equal(out["semantic_map_gt"], expected)
