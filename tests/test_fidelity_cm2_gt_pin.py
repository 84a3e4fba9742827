"""CM2-GT's training batch is pinned: the input map encoding and the targets of a tiny world's ground-truth samples
(what the large CM2-GT training reads, ``cm2.data.source=ground_truth``) have these exact numbers, and CM2-GT keeps
the plugin's projection rule under every config (its planner's o_t), so a run resumed from a carried state sees
the samples it was trained on."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from conftest import generate_world
from tiny_config import TINY_MODEL

from cm2_habitat.configs import check_sensor_geometry
from cm2_habitat.data.ground_truth import GroundTruthSampleDataset
from cm2_habitat.data.store_settings import store_settings
from cm2_habitat.observations import projection_rule
from cm2_habitat.registration import compose_config, register_all

register_all()

CAMERAS = [
    f"habitat.simulator.agents.main_agent.sim_sensors.{n}_sensor.{d}=64"
    for n in ("rgb", "depth", "semantic")
    for d in ("width", "height")
]

# sample index -> (class counts of semantic_map_gt, start heatmap (sum, argmax), occupancy target counts,
# waypoint rows / cols in heatmap cells (first and last), visible, traversed, heatmap sum, instruction head)
PINNED = {
    0: (
        [6, 0, 2, 0, 0, 0, 27, 0, 76, 110, 0, 281, 0, 0, 32, 173, 12, 3377, 0, 0, 0, 0, 0, 0, 0, 0, 0],
        (6.282781, 27),
        [6, 713, 3377],
        ([4.0, 4.0], [19.588024, -0.863551]),
        [1, 1, 1, 0, 0, 0, 0, 0, 0, 0],
        [1, 0, 0, 0, 0, 0, 0, 0, 0, 0],
        18.750481,
        [101, 2132, 2046, 1996, 2817, 1998],
    ),
    43: (
        [0, 2, 39, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 146, 44, 3853, 0, 0, 0, 0, 12, 0, 0, 0, 0],
        (0.111019, 56),
        [0, 243, 3853],
        ([9.801063, 0.214404], [-5.786961, 5.077956]),
        [0, 0, 1, 1, 1, 1, 0, 0, 0, 0],
        [1, 1, 1, 1, 0, 0, 0, 0, 0, 0],
        27.545452,
        [101, 3357, 2041, 1997, 1996, 5723],
    ),
    86: (
        [0, 171, 18, 62, 0, 0, 23, 14, 0, 0, 0, 0, 0, 0, 0, 157, 0, 3645, 0, 6, 0, 0, 0, 0, 0, 0, 0],
        (0.0, 63),
        [0, 451, 3645],
        ([18.455915, 12.035333], [3.994468, 4.451985]),
        [0, 0, 0, 0, 0, 0, 0, 1, 1, 1],
        [1, 1, 1, 1, 1, 1, 1, 1, 1, 0],
        19.694408,
        [101, 3328, 2046, 1996, 2817, 1010],
    ),
}


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("cm2_gt_pin")
    generate_world(work / "data", scenes=2, episodes_per_scene=2, timeout=600)
    return work


@pytest.mark.slow
def test_cm2_gt_training_samples_are_pinned(world: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(world)
    config = compose_config("cm2_gt", [*TINY_MODEL, *CAMERAS, "cm2.data.every_n_steps=2"])
    dataset = GroundTruthSampleDataset(config, check_sensor_geometry(config))
    assert len(dataset) == 87
    for i, (classes, start, occupancy, (first, last), visible, traversed, heat, words) in PINNED.items():
        sample = dataset[i]
        assert sorted(sample) == sorted(
            [
                "semantic_map_gt",
                "start_heatmap",
                "occupancy_target",
                "semantic_target",
                "waypoint_heatmaps",
                "waypoint_visible",
                "waypoint_traversed",
                "waypoint_rc",
                "instruction_ids",
                "instruction_mask",
            ]
        )
        # Class ids, compact (uint8, widened on the device); their one-hot maps are convolved in the encoder.
        assert sample["semantic_map_gt"].dtype == torch.uint8
        assert torch.bincount(sample["semantic_map_gt"].flatten().long(), minlength=27).tolist() == classes
        assert torch.equal(sample["semantic_target"], sample["semantic_map_gt"])
        assert float(sample["start_heatmap"].sum()) == pytest.approx(start[0], abs=1e-5)
        assert int(sample["start_heatmap"].argmax()) == start[1]
        assert torch.bincount(sample["occupancy_target"].flatten().long(), minlength=3).tolist() == occupancy
        rc = sample["waypoint_rc"]
        assert rc[0].tolist() == pytest.approx(first, abs=1e-5) and rc[-1].tolist() == pytest.approx(
            last, abs=1e-5
        )
        assert sample["waypoint_visible"].tolist() == visible
        assert sample["waypoint_traversed"].tolist() == traversed
        assert float(sample["waypoint_heatmaps"].sum()) == pytest.approx(heat, abs=1e-4)
        assert sample["instruction_ids"][:6].tolist() == words


@pytest.mark.parametrize(
    "name, overrides, rule",
    [
        ("cm2_gt", [], "plugin"),
        ("cm2_gt", ["cm2.model.preset=faithful"], "plugin"),
        ("mp3d/cm2_gt", [], "plugin"),
        ("cm2", [], "plugin"),  # the embedded CPU configs' cpu_small network
        ("mp3d/cm2", [], "authors"),
        ("mp3d/cm2_no_map_attn", [], "authors"),
    ],
)
def test_each_config_names_its_projection_rule(name: str, overrides: list[str], rule: str) -> None:
    config = compose_config(name, overrides)
    assert projection_rule(config.cm2) == rule
    assert store_settings(config)["projection"] == rule
