"""CM2 training losses (paper Sec. 3.3-3.4): L = lambda_wp L_wp + lambda_m L_m."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

MAP_REDUCTIONS: tuple[str, ...] = ("sum", "mean")


@dataclass
class CM2LossConfig:
    """Loss weights (all 1 in the paper) and cross-entropy options.

    lambda_traversed is the paper's lambda_xi (0 is the appendix's "no auxiliary loss" ablation).
    Class weights, if given, have one entry per class (3 occupancy, 27 semantic).
    ``map_reduction`` is how L_m enters the total loss: "sum" over the map's pixels (the paper's Eq. for L_m,
    as the authors' code trains it) or "mean" per pixel. With all lambdas 1 this sets the balance of the two
    terms: L_wp sums ~6K heatmap cells, so a per-pixel L_m is ~10x smaller than L_wp, the waypoint gradient
    through the predicted map then swamps the map predictor's own (its cross-entropy barely moves), while the
    pixel sum makes L_m dominate the map predictor as in the paper.
    """

    lambda_waypoint: float = 1.0
    lambda_map: float = 1.0
    lambda_traversed: float = 1.0
    occupancy_class_weights: tuple[float, ...] | None = None
    semantic_class_weights: tuple[float, ...] | None = None
    ignore_index: int = -100
    map_reduction: str = "sum"

    def __post_init__(self) -> None:
        if self.map_reduction not in MAP_REDUCTIONS:
            raise ValueError(
                f"cm2.loss.map_reduction must be one of {MAP_REDUCTIONS}, got {self.map_reduction!r}"
            )


class CM2Loss(nn.Module):
    """Computes the CM2 losses from model outputs and targets.

    targets: "occupancy_target" (B, H, W), "semantic_target" (B, H, W) (cm2 only) class ids (int64 or uint8),
    "waypoint_heatmaps" (B, k, u, v), "waypoint_visible" (B, k) float b_i,
    "waypoint_traversed" (B, k) float xi_i.
    Returns scalar tensors "loss", "loss_occupancy", "loss_semantic", "loss_waypoint", "loss_traversed";
    a term whose logits are absent from the outputs (occupancy / semantics for cm2_gt) is 0.

    - L_m: pixel-wise cross-entropy, occupancy + semantic, summed over the (non-ignored) pixels of each map
      and averaged over the batch (``map_reduction="sum"``, the paper's), or averaged over pixels too ("mean").
      The reported "loss_occupancy" / "loss_semantic" are per-pixel means either way (comparable across map
      sizes and settings); only their weight in "loss" differs.
    - loss_waypoint: sum over waypoints i and cells of b_i (P_hat_i - P_i)^2, averaged over the batch (the
      paper's sum; a per-cell mean would make it ~500x smaller than L_m with all lambdas 1).
    - loss_traversed: the paper writes the one-sided -xi_i log xi_hat_i, whose minimum is xi_hat = 1 for every
      waypoint; we use the full binary cross-entropy (adds -(1 - xi_i) log(1 - xi_hat_i)) so not-yet-traversed
      waypoints are also supervised. Summed over waypoints like L_wp, averaged over the batch.
    - loss = lambda_wp (loss_waypoint + lambda_xi loss_traversed) + lambda_m L_m.
    """

    def __init__(self, config: CM2LossConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or CM2LossConfig()
        for name, weights in (
            ("occupancy_class_weights", config.occupancy_class_weights),
            ("semantic_class_weights", config.semantic_class_weights),
        ):
            # Buffers so the weights follow the module's device.
            self.register_buffer(
                name,
                None if weights is None else torch.tensor(weights, dtype=torch.float32),
                persistent=False,
            )

    def _cross_entropy(
        self, logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(per-pixel mean, per-map sum averaged over the batch) of the (weighted) cross-entropy; ``target``
        class ids of any integer dtype (compact uint8 batches included)."""
        target = target.long()
        per_pixel = F.cross_entropy(
            logits, target, weight=weight, ignore_index=self.config.ignore_index, reduction="none"
        )
        valid = target != self.config.ignore_index
        # The weighted mean divides by the weights of the counted pixels (F.cross_entropy's "mean"); masked,
        # not indexed, so that no shape depends on the data (a host sync on a GPU).
        denominator = (
            weight[target.masked_fill(~valid, 0)].masked_fill(~valid, 0).sum()
            if weight is not None
            else valid.sum()
        )
        total = per_pixel.sum()
        return total / denominator.clamp(min=1e-12), total / target.shape[0]

    def forward(
        self, outputs: dict[str, torch.Tensor], targets: dict[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        config = self.config
        heatmaps = outputs["waypoint_heatmaps"]
        zero = heatmaps.new_zeros(())
        map_losses = {  # (per-pixel mean, per-map sum) for each map head present (none for cm2_gt)
            kind: self._cross_entropy(outputs[f"{kind}_logits"], targets[f"{kind}_target"], weight)
            for kind, weight in (
                ("occupancy", self.occupancy_class_weights),
                ("semantic", self.semantic_class_weights),
            )
            if f"{kind}_logits" in outputs
        }
        loss_occupancy, _ = map_losses.get("occupancy", (zero, zero))
        loss_semantic, _ = map_losses.get("semantic", (zero, zero))
        by_sum = config.map_reduction == "sum"
        map_term = sum((summed if by_sum else mean for mean, summed in map_losses.values()), zero)
        squared_error = (heatmaps - targets["waypoint_heatmaps"]).pow(2).sum(dim=(2, 3))  # (B, k)
        loss_waypoint = (targets["waypoint_visible"] * squared_error).sum(dim=1).mean()
        loss_traversed = (
            F.binary_cross_entropy_with_logits(
                outputs["traversed_logits"], targets["waypoint_traversed"], reduction="none"
            )
            .sum(dim=1)
            .mean()
        )
        loss = config.lambda_waypoint * (loss_waypoint + config.lambda_traversed * loss_traversed)
        loss = loss + config.lambda_map * map_term
        return {
            "loss": loss,
            "loss_occupancy": loss_occupancy,
            "loss_semantic": loss_semantic,
            "loss_waypoint": loss_waypoint,
            "loss_traversed": loss_traversed,
        }
