"""CM2 losses, training targets, metrics and path waypoint sampling against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cm2_habitat.models import CM2Loss, CM2LossConfig, ConfusionMatrix, PCWMeter, decode_waypoints
from cm2_habitat.models.targets import (
    gaussian_heatmaps,
    start_heatmap,
    waypoint_targets,
    waypoint_traversed,
    waypoint_visibility,
)
from habitat_extensions.conventions import DEFAULT_MAP
from habitat_extensions.task.waypoints import sample_path_waypoints, waypoint_arc_lengths

L_PATH = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [3.0, 0.0, -3.0]])  # 3 m along +x, then 3 m along -z


def _tiny_outputs_and_targets() -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    outputs = {
        "occupancy_logits": torch.tensor([[[[0.0, 1.0]], [[1.0, 0.0]], [[0.0, 0.0]]]]),  # (1, 3, 1, 2)
        "semantic_logits": torch.tensor([[[[2.0]], [[0.0]]]]),  # (1, 2, 1, 1)
        "waypoint_heatmaps": torch.tensor(
            [[[[0.5, 0.0], [0.0, 0.0]], [[1.0, 1.0], [1.0, 1.0]]]]
        ),  # (1, 2, 2, 2)
        "traversed_logits": torch.tensor([[0.0, 2.0]]),
    }
    targets = {
        "occupancy_target": torch.tensor([[[1, 2]]]),
        "semantic_target": torch.tensor([[[1]]]),
        "waypoint_heatmaps": torch.tensor([[[[1.0, 0.0], [0.0, 0.5]], [[0.0, 0.0], [0.0, 0.0]]]]),
        "waypoint_visible": torch.tensor([[1.0, 0.0]]),  # the second waypoint's large error is masked
        "waypoint_traversed": torch.tensor([[1.0, 0.0]]),
    }
    return outputs, targets


def test_losses_equal_hand_computed_values() -> None:
    outputs, targets = _tiny_outputs_and_targets()
    log_sum = math.log(2 + math.e)  # log(e^0 + e^1 + e^0)
    occupancy = ((log_sum - 1.0) + log_sum) / 2  # pixel 0: true logit 1; pixel 1: true logit 0
    semantic = math.log(math.exp(2.0) + 1.0) - 0.0
    waypoint = 0.5**2 + 0.5**2  # visible waypoint only
    traversed = math.log(2.0) + math.log(1.0 + math.exp(2.0))  # BCE(0 | 1) + BCE(2 | 0)
    losses = CM2Loss()(outputs, targets)
    expected = {
        "loss_occupancy": occupancy,
        "loss_semantic": semantic,
        "loss_waypoint": waypoint,
        "loss_traversed": traversed,
        # L_m sums over the map's pixels (paper): 2 occupancy pixels, 1 semantic pixel.
        "loss": 2 * occupancy + semantic + waypoint + traversed,
    }
    assert {k: round(v.item(), 5) for k, v in losses.items()} == {k: round(v, 5) for k, v in expected.items()}

    weighted = CM2Loss(CM2LossConfig(lambda_waypoint=2.0, lambda_map=0.5, lambda_traversed=0.0))(
        outputs, targets
    )
    assert weighted["loss"].item() == pytest.approx(
        2.0 * waypoint + 0.5 * (2 * occupancy + semantic), rel=1e-6
    )

    per_pixel = CM2Loss(CM2LossConfig(map_reduction="mean"))(outputs, targets)
    assert per_pixel["loss"].item() == pytest.approx(occupancy + semantic + waypoint + traversed, rel=1e-6)
    assert per_pixel["loss_occupancy"].item() == pytest.approx(occupancy, rel=1e-6)


def test_map_loss_sum_is_per_map_and_averaged_over_the_batch() -> None:
    outputs, targets = _tiny_outputs_and_targets()
    doubled_outputs = {k: torch.cat([v, v]) for k, v in outputs.items()}
    doubled_targets = {k: torch.cat([v, v]) for k, v in targets.items()}
    one, two = CM2Loss()(outputs, targets), CM2Loss()(doubled_outputs, doubled_targets)
    assert two["loss"].item() == pytest.approx(one["loss"].item(), rel=1e-6)


def test_unknown_map_reduction_is_an_error_naming_the_key() -> None:
    with pytest.raises(ValueError, match=r"cm2\.loss\.map_reduction"):
        CM2LossConfig(map_reduction="median")


def test_loss_options_class_weights_and_ignore_index() -> None:
    outputs, targets = _tiny_outputs_and_targets()
    log_sum = math.log(2 + math.e)
    weighted = CM2Loss(CM2LossConfig(occupancy_class_weights=(1.0, 3.0, 1.0)))(outputs, targets)
    # Weighted mean: (3 * (log_sum - 1) + 1 * log_sum) / (3 + 1).
    assert weighted["loss_occupancy"].item() == pytest.approx((3 * (log_sum - 1) + log_sum) / 4, rel=1e-6)
    # The pixel sum weighs each pixel by its class weight: 3 (log_sum - 1) + log_sum, plus the semantic pixel.
    semantic = math.log(math.exp(2.0) + 1.0)
    map_only = CM2LossConfig(occupancy_class_weights=(1.0, 3.0, 1.0), lambda_waypoint=0.0)
    assert CM2Loss(map_only)(outputs, targets)["loss"].item() == pytest.approx(
        3 * (log_sum - 1) + log_sum + semantic, rel=1e-6
    )
    targets["occupancy_target"] = torch.tensor([[[1, 255]]])
    ignored = CM2Loss(CM2LossConfig(ignore_index=255, lambda_waypoint=0.0))(outputs, targets)
    assert ignored["loss_occupancy"].item() == pytest.approx(log_sum - 1, rel=1e-6)
    assert ignored["loss"].item() == pytest.approx(log_sum - 1 + semantic, rel=1e-6)
    both = CM2LossConfig(occupancy_class_weights=(1.0, 3.0, 1.0), ignore_index=255, lambda_waypoint=0.0)
    weighted_ignored = CM2Loss(both)(outputs, targets)
    assert weighted_ignored["loss_occupancy"].item() == pytest.approx(log_sum - 1, rel=1e-6)
    assert weighted_ignored["loss"].item() == pytest.approx(3 * (log_sum - 1) + semantic, rel=1e-6)


def test_cm2_gt_outputs_have_zero_map_loss() -> None:
    outputs, targets = _tiny_outputs_and_targets()
    del outputs["occupancy_logits"], outputs["semantic_logits"]
    losses = CM2Loss()(outputs, targets)
    assert losses["loss_occupancy"].item() == 0.0 and losses["loss_semantic"].item() == 0.0
    assert losses["loss"].item() == pytest.approx(
        losses["loss_waypoint"].item() + losses["loss_traversed"].item()
    )


def test_gaussian_heatmap_peak_and_neighbours() -> None:
    heatmap = gaussian_heatmaps(torch.tensor([[2.5, 3.5]]), size=6)
    assert heatmap.shape == (1, 6, 6)
    assert heatmap[0, 2, 3].item() == 1.0
    assert heatmap[0, 2, 4].item() == pytest.approx(math.exp(-0.5))
    assert heatmap[0, 3, 4].item() == pytest.approx(math.exp(-1.0))


def test_waypoint_targets_visibility_and_start_heatmap() -> None:
    # Agent-local (x, z): the agent itself, 1 m ahead (z = -1), 5 m to the right (outside the 9.6 m map).
    targets = waypoint_targets(np.array([[0.0, 0.0], [0.0, -1.0], [5.0, 0.0]]), DEFAULT_MAP)
    assert targets["waypoint_heatmaps"].shape == (3, 24, 24)
    assert targets["waypoint_visible"].tolist() == [1.0, 1.0, 0.0]
    # 1 m ahead = 20 map cells up = 2.5 heatmap cells up from the centre (12, 12): peak at (9.5, 12).
    assert targets["waypoint_heatmaps"][1, 9, 11].item() == pytest.approx(math.exp(-(0.0**2 + 0.5**2) / 2))
    assert waypoint_visibility(torch.tensor([[0.0, 23.9], [-0.1, 5.0], [5.0, 24.0]]), 24).tolist() == [
        1,
        0,
        0,
    ]
    p0 = start_heatmap(np.array([0.0, 0.0]))
    assert p0.shape == (1, 24, 24) and p0.argmax().item() == 11 * 24 + 11


def test_waypoint_traversed_by_progress() -> None:
    assert waypoint_traversed(L_PATH, 4, progress_m=2.5).tolist() == [1.0, 1.0, 0.0, 0.0]
    assert waypoint_traversed(L_PATH, 4, progress_m=6.0).tolist() == [1.0, 1.0, 1.0, 1.0]


def test_sample_path_waypoints_on_an_l_shaped_path() -> None:
    waypoints = sample_path_waypoints(L_PATH, 4)
    expected = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, -1.0], [3.0, 0.0, -3.0]]
    np.testing.assert_allclose(waypoints, expected, atol=1e-12)
    np.testing.assert_allclose(waypoint_arc_lengths(L_PATH, 4), [0.0, 2.0, 4.0, 6.0])
    with_duplicate = np.insert(L_PATH, 1, L_PATH[1], axis=0)
    np.testing.assert_allclose(sample_path_waypoints(with_duplicate, 4), expected, atol=1e-12)
    ten = sample_path_waypoints(L_PATH, 10)
    assert ten.shape == (10, 3)
    np.testing.assert_allclose(ten[[0, -1]], L_PATH[[0, -1]])
    np.testing.assert_allclose(
        np.linalg.norm(np.diff(ten[:4], axis=0), axis=1), 6.0 / 9.0
    )  # first leg: straight
    np.testing.assert_allclose(sample_path_waypoints(L_PATH[:1], 3), np.repeat(L_PATH[:1], 3, axis=0))
    with pytest.raises(ValueError, match="k must be"):
        sample_path_waypoints(L_PATH, 1)


def test_confusion_matrix_iou_f1_hand_computed() -> None:
    prediction = torch.tensor([[[0, 0, 1], [1, 2, 2]]])
    target = torch.tensor([[[0, 1, 1], [1, 2, 0]]])
    metric = ConfusionMatrix(num_classes=4)
    metric.update(prediction[:, :1], target[:, :1])  # accumulates over two "batches"
    metric.update(prediction[:, 1:], target[:, 1:])
    result = metric.compute()
    np.testing.assert_allclose(result["iou"][:3].numpy(), [1 / 3, 2 / 3, 1 / 2])
    np.testing.assert_allclose(result["f1"][:3].numpy(), [1 / 2, 4 / 5, 2 / 3])
    assert math.isnan(result["iou"][3].item())  # class 3 is absent from both: excluded from the mean
    assert result["mean_iou"].item() == pytest.approx(0.5)
    assert result["mean_f1"].item() == pytest.approx((1 / 2 + 4 / 5 + 2 / 3) / 3)
    logits = torch.nn.functional.one_hot(prediction, 4).permute(0, 3, 1, 2).float()
    from_logits = ConfusionMatrix(num_classes=4, ignore_index=2)
    from_logits.update(logits, target)
    assert from_logits.matrix.sum().item() == 5 and from_logits.matrix[2].sum().item() == 0


def test_decode_waypoints_sub_cell_mode_and_local_metres() -> None:
    centres = torch.tensor([[[5.3, 10.8], [12.0, 12.0]]])  # heatmap (row, col)
    heatmaps = gaussian_heatmaps(centres, 24) * torch.tensor([1.0, 0.7])[None, :, None, None]
    decoded = decode_waypoints(heatmaps, DEFAULT_MAP)
    torch.testing.assert_close(decoded.heatmap_rc, centres, atol=1e-4, rtol=0)
    torch.testing.assert_close(decoded.map_rc, centres * 8, atol=1e-3, rtol=0)
    # map (row, col) -> local x = (col - 96) * 0.05, z = (row - 96) * 0.05.
    expected_local = torch.tensor([[[(86.4 - 96) * 0.05, (42.4 - 96) * 0.05], [0.0, 0.0]]])
    torch.testing.assert_close(decoded.local_xz, expected_local, atol=1e-4, rtol=0)
    assert decoded.confidence[0, 1].item() == pytest.approx(0.7 * math.exp(-0.25))  # cell centre 0.5 away
    coarse = decode_waypoints(heatmaps, DEFAULT_MAP, refine=False)
    assert coarse.heatmap_rc[0, 0].tolist() == [5.5, 10.5]
    border = torch.zeros(1, 1, 24, 24)
    border[0, 0, 0, 3] = 1.0
    assert decode_waypoints(border).heatmap_rc[0, 0].tolist() == [0.5, 3.5]


def test_pcw_threshold_is_4_8_heatmap_cells() -> None:
    target = torch.zeros(1, 3, 2)
    predicted = torch.tensor([[[4.7, 0.0], [0.0, 4.9], [3.0, 3.0]]])  # 3*sqrt(2) = 4.24 cells
    meter = PCWMeter(num_waypoints=3)
    meter.update(predicted, target)
    meter.update(predicted, target, mask=torch.tensor([[1.0, 1.0, 0.0]]))
    result = meter.compute()
    assert result["pcw_per_waypoint"].tolist() == [1.0, 0.0, 1.0]
    assert result["pcw"].item() == pytest.approx(3 / 5)


def test_goal_confidence_counts_visible_goals_within_the_radius() -> None:
    from cm2_habitat.models import GoalConfidenceMeter

    meter = GoalConfidenceMeter(gamma=0.6, radius_m=1.0, geometry=DEFAULT_MAP)
    # Heatmap cells are 0.4 m and the agent sits at (12, 12): goals 0.4 m, 0.8 m, 2.0 m away, and a near
    # goal that is not visible. Only the last waypoint (the goal) is read.
    target_rc = torch.tensor(
        [[[0.0, 0.0], [12.0, 13.0]], [[0.0, 0.0], [14.0, 12.0]], [[0.0, 0.0], [12.0, 17.0]]]
    )
    target_rc = torch.cat([target_rc, torch.tensor([[[0.0, 0.0], [12.0, 12.0]]])])
    confidence = torch.tensor([[0.0, 0.7], [0.0, 0.3], [0.0, 0.9], [0.0, 0.95]])
    visible = torch.tensor([[1.0, 1.0], [1.0, 1.0], [1.0, 1.0], [1.0, 0.0]])
    meter.update(confidence, target_rc, visible)
    stats = meter.compute()
    assert stats["count"] == 2
    assert stats["mean"] == pytest.approx(0.5) and stats["max"] == pytest.approx(0.7)
    assert stats["above_gamma"] == pytest.approx(0.5)
    assert math.isnan(GoalConfidenceMeter(gamma=0.6).compute()["mean"])
