"""Evaluation metrics: map IoU / F1, PCW, and decoding waypoint heatmaps to positions (for the controller)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from habitat_extensions.conventions import DEFAULT_MAP, PCW_THRESHOLD_M, MapGeometry


class ConfusionMatrix:
    """Accumulates a (C, C) confusion matrix (rows = ground truth, cols = prediction) over batches.

    ``update(prediction, target)``: prediction (B, C, H, W) logits or (B, H, W) class ids, target (B, H, W).
    ``compute()``: per-class IoU = TP / (TP + FP + FN) and F1 = 2 TP / (2 TP + FP + FN), and their means over
    the classes present in the ground truth or the prediction (absent from both: NaN, excluded from the mean).
    """

    def __init__(self, num_classes: int, ignore_index: int | None = None) -> None:
        self.num_classes = num_classes
        self.ignore_index = ignore_index
        self.matrix = torch.zeros(num_classes, num_classes, dtype=torch.int64)

    def reset(self) -> None:
        self.matrix.zero_()

    @torch.no_grad()
    def update(self, prediction: torch.Tensor, target: torch.Tensor) -> None:
        """Counted on the tensors' device, without a host sync: pixels outside the classes (or ignored) go to
        one extra bin that is dropped."""
        if prediction.dim() == target.dim() + 1:
            prediction = prediction.argmax(dim=1)
        prediction, target = prediction.reshape(-1).long(), target.reshape(-1).long()
        keep = (target >= 0) & (target < self.num_classes)
        if self.ignore_index is not None:
            keep &= target != self.ignore_index
        bins = self.num_classes**2
        index = torch.where(keep, target * self.num_classes + prediction, bins)
        if self.matrix.device != index.device:
            self.matrix = self.matrix.to(index.device)
        if index.device.type == "cpu":
            counts = torch.bincount(index, minlength=bins + 1)
        else:  # bincount on a GPU reads the largest index on the host
            counts = torch.zeros(bins + 1, dtype=torch.int64, device=index.device)
            counts.index_add_(0, index, torch.ones_like(index))
        self.matrix += counts[:bins].reshape(self.num_classes, -1)

    def compute(self) -> dict[str, torch.Tensor]:
        matrix = self.matrix.cpu().double()
        true_positive = matrix.diag()
        false_positive = matrix.sum(dim=0) - true_positive
        false_negative = matrix.sum(dim=1) - true_positive
        present = (true_positive + false_positive + false_negative) > 0
        nan = torch.full_like(true_positive, float("nan"))
        iou = torch.where(present, true_positive / (true_positive + false_positive + false_negative), nan)
        f1 = torch.where(
            present, 2 * true_positive / (2 * true_positive + false_positive + false_negative), nan
        )
        return {"iou": iou, "f1": f1, "mean_iou": iou[present].mean(), "mean_f1": f1[present].mean()}


@dataclass
class DecodedWaypoints:
    """Waypoint positions decoded from heatmaps (B, k, u, v).

    heatmap_rc: (B, k, 2) continuous heatmap (row, col); map_rc: (B, k, 2) continuous egocentric-map
    (row, col) (e.g. 192 x 192); local_xz: (B, k, 2) agent-local metres (x right, z backward); confidence:
    (B, k) heatmap value at the mode (the raw heatmap; ~1 for a confident waypoint).
    """

    heatmap_rc: torch.Tensor
    map_rc: torch.Tensor
    local_xz: torch.Tensor
    confidence: torch.Tensor


def _parabola_offset(left: torch.Tensor, centre: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    # Vertex of the parabola through the log-values: exact for a Gaussian peak; clamped to the argmax cell.
    left, centre, right = (torch.log(v.clamp_min(1e-6)) for v in (left, centre, right))
    curvature = left - 2 * centre + right
    offset = torch.where(
        curvature < 0, (left - right) / (2 * curvature.clamp_max(-1e-12)), torch.zeros_like(left)
    )
    return offset.clamp(-0.5, 0.5)


@torch.no_grad()
def decode_waypoints(
    heatmaps: torch.Tensor, geometry: MapGeometry = DEFAULT_MAP, refine: bool = True
) -> DecodedWaypoints:
    """The mode (argmax, optionally refined to sub-cell precision) and confidence of each heatmap.

    Refinement fits a parabola to the log heatmap through the argmax and its two neighbours along each axis
    (skipped at the border). Shapes: heatmaps (B, k, u, v) -> :class:`DecodedWaypoints`.
    """
    batch, k, height, width = heatmaps.shape
    flat = heatmaps.reshape(batch, k, -1)
    confidence, index = flat.max(dim=-1)
    row, col = index // width, index % width
    position = torch.stack([row, col], dim=-1).to(heatmaps.dtype) + 0.5
    if refine:
        padded = torch.nn.functional.pad(heatmaps, (1, 1, 1, 1), value=0.0).reshape(batch, k, -1)

        def value(d_row: int, d_col: int) -> torch.Tensor:
            padded_index = (row + 1 + d_row) * (width + 2) + (col + 1 + d_col)
            return padded.gather(-1, padded_index[..., None])[..., 0]

        row_offset = _parabola_offset(value(-1, 0), confidence, value(1, 0))
        col_offset = _parabola_offset(value(0, -1), confidence, value(0, 1))
        interior_row = (row > 0) & (row < height - 1)
        interior_col = (col > 0) & (col < width - 1)
        position[..., 0] += torch.where(interior_row, row_offset, torch.zeros_like(row_offset))
        position[..., 1] += torch.where(interior_col, col_offset, torch.zeros_like(col_offset))
    map_rc = position * geometry.heatmap_downsample
    # In float64 on the heatmaps' device (no host sync), like the geometry's own numpy arithmetic.
    x, z = geometry.cell_to_local(map_rc[..., 0].double(), map_rc[..., 1].double())
    local_xz = torch.stack([x, z], dim=-1).to(heatmaps.dtype)
    return DecodedWaypoints(heatmap_rc=position, map_rc=map_rc, local_xz=local_xz, confidence=confidence)


def waypoints_correct(
    predicted_rc: torch.Tensor, target_rc: torch.Tensor, geometry: MapGeometry = DEFAULT_MAP
) -> torch.Tensor:
    """(B, k) bool: predicted heatmap (row, col) within PCW_THRESHOLD_M (1.92 m = 4.8 cells at 0.4 m) of the
    target. Shapes: (B, k, 2) heatmap coordinates each."""
    distance_m = (predicted_rc - target_rc).norm(dim=-1) * geometry.heatmap_cell_size
    return distance_m <= PCW_THRESHOLD_M


class PCWMeter:
    """Percentage of Correct Waypoints, accumulated over batches, overall and per waypoint index.

    ``update(predicted_rc, target_rc, mask)``: (B, k, 2) heatmap coordinates and an optional (B, k) mask of
    the waypoints to count (e.g. the visible ones). ``compute()``: {"pcw": scalar, "pcw_per_waypoint": (k,)}.
    """

    def __init__(self, num_waypoints: int, geometry: MapGeometry = DEFAULT_MAP) -> None:
        self.geometry = geometry
        self.correct = torch.zeros(num_waypoints, dtype=torch.float64)
        self.total = torch.zeros(num_waypoints, dtype=torch.float64)

    def update(
        self, predicted_rc: torch.Tensor, target_rc: torch.Tensor, mask: torch.Tensor | None = None
    ) -> None:
        """Accumulated on the inputs' device (no host sync until :meth:`compute`)."""
        correct = waypoints_correct(predicted_rc, target_rc.to(predicted_rc.device), self.geometry).double()
        weight = torch.ones_like(correct) if mask is None else mask.to(correct.device).double()
        if self.correct.device != correct.device:
            self.correct, self.total = self.correct.to(correct.device), self.total.to(correct.device)
        self.correct += (correct * weight).sum(dim=0)
        self.total += weight.sum(dim=0)

    def compute(self) -> dict[str, torch.Tensor]:
        correct, total = self.correct.cpu(), self.total.cpu()
        return {
            "pcw": correct.sum() / total.sum().clamp_min(1),
            "pcw_per_waypoint": correct / total.clamp_min(1),
        }


GOAL_NEAR_M = 1.0  # "near the goal": the last ~4 forward steps of a reference path


class GoalConfidenceMeter:
    """The predicted goal's confidence (the last heatmap's peak, which the controller compares with gamma)
    on samples whose ground-truth goal is visible and within ``radius_m`` of the agent: where a model that
    has learnt where the path ends should be confident enough to stop.

    ``update(confidence, target_rc, visible)``: (B, k) confidences, (B, k, 2) ground-truth heatmap
    coordinates, (B, k) visibility; only the last waypoint (the goal) is read. ``compute()``: {"count",
    "mean", "max", "above_gamma" (fraction of counted samples with confidence > gamma)}; NaN when none counted.
    """

    def __init__(
        self, gamma: float, radius_m: float = GOAL_NEAR_M, geometry: MapGeometry = DEFAULT_MAP
    ) -> None:
        self.gamma, self.radius_m, self.geometry = gamma, radius_m, geometry
        self.values: list[float] = []

    def update(self, confidence: torch.Tensor, target_rc: torch.Tensor, visible: torch.Tensor) -> None:
        goal_rc = target_rc[:, -1].detach().double().cpu().numpy() * self.geometry.heatmap_downsample
        x, z = self.geometry.cell_to_local(goal_rc[:, 0], goal_rc[:, 1])
        near = (visible[:, -1].detach().cpu().numpy() > 0) & (np.hypot(x, z) <= self.radius_m)
        self.values.extend(confidence[:, -1].detach().float().cpu().numpy()[near].tolist())

    def compute(self) -> dict[str, float]:
        if not self.values:
            return {"count": 0, "mean": float("nan"), "max": float("nan"), "above_gamma": float("nan")}
        v = np.asarray(self.values)
        return {
            "count": int(v.size),
            "mean": float(v.mean()),
            "max": float(v.max()),
            "above_gamma": float((v > self.gamma).mean()),
        }
