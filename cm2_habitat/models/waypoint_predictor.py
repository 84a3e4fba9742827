"""Waypoint predictor f(H^s, P^0) (paper Sec. 3.3)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from habitat_extensions.conventions import NUM_WAYPOINTS

from .resnet_unet import ResNetUNet, TraversedHead
from .unet import UNet, group_norm

DEFAULT_WAYPOINT_UNET_WIDTHS: tuple[int, ...] = (64, 64, 128, 128)  # plain UNet (cpu_small); cheap at 24 x 24
# The ResNet18 UNet (the authors' public code): stem, layer1, layer2; decoder 128 / 128 / 64 channels.
RESNET_WAYPOINT_DEPTH = 3
RESNET_WAYPOINT_DECODER_WIDTHS: tuple[int, ...] = (128, 128, 64)
UNET_KINDS = ("plain", "resnet18")


class WaypointPredictor(nn.Module):
    """(P_hat, xi_hat) = f(H^s, P^0): k waypoint heatmaps and k "already traversed" logits.

    H^s (B, N, d) on its h x w token grid is reshaped to (B, d, h, w), bilinearly upsampled to the heatmap
    resolution and concatenated with the start heatmap P^0 (unless ``use_start_heatmap=False``, the appendix's
    "no P^0" ablation, which removes that input channel). A UNet (GroupNorm: its bottleneck is only 2 x 2 for
    24 x 24 heatmaps, too few values for BatchNorm statistics at small batch sizes) regresses the heatmaps;
    xi_hat comes from the globally pooled bottleneck. ``unet="resnet18"`` uses a :class:`ResNetUNet` of depth 3
    instead (BatchNorm as in the ResNet) and a :class:`TraversedHead` on its last decoder features.

    The heatmaps are raw (linear) outputs, not passed through a sigmoid: the loss is L2 to Gaussian targets
    of peak 1, and a linear output avoids the sigmoid's vanishing gradient on the ~99 % of cells whose target
    is ~0. Their value at the mode approximates the target peak (1 for a confident waypoint), which the
    controller thresholds as the goal confidence. ``traversed_logits`` are logits: sigmoid gives xi_hat.

    Shapes: attended (B, N, d), grid (h, w), start_heatmap (B, 1, u, v) -> waypoint_heatmaps (B, k, u, v),
    traversed_logits (B, k).
    """

    def __init__(
        self,
        feature_dim: int = 128,
        heatmap_size: int = 24,
        num_waypoints: int = NUM_WAYPOINTS,
        unet_widths: tuple[int, ...] = DEFAULT_WAYPOINT_UNET_WIDTHS,
        use_start_heatmap: bool = True,
        unet: str = "plain",
        imagenet_weights: str | None = None,
    ) -> None:
        super().__init__()
        if unet not in UNET_KINDS:
            raise ValueError(f"waypoint predictor unet must be one of {UNET_KINDS}, got {unet!r}")
        self.heatmap_size = heatmap_size
        self.use_start_heatmap = use_start_heatmap
        self.unet_kind = unet
        in_channels = feature_dim + (1 if use_start_heatmap else 0)
        self.unet: nn.Module
        self.traversed_head: nn.Module
        if unet == "plain":
            self.unet = UNet(in_channels, num_waypoints, unet_widths, norm_layer=group_norm)
            self.traversed_head = nn.Linear(unet_widths[-1], num_waypoints)
        else:
            self.unet = ResNetUNet(
                in_channels,
                num_waypoints,
                depth=RESNET_WAYPOINT_DEPTH,
                decoder_widths=RESNET_WAYPOINT_DECODER_WIDTHS,
                imagenet_weights=imagenet_weights,
            )
            self.traversed_head = TraversedHead(self.unet.feature_channels, heatmap_size, num_waypoints)

    def forward(
        self, attended: torch.Tensor, grid: tuple[int, int], start_heatmap: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        features = attended.transpose(1, 2).reshape(attended.shape[0], -1, *grid)
        size = (self.heatmap_size, self.heatmap_size)
        features = F.interpolate(features, size=size, mode="bilinear", align_corners=False)
        if self.use_start_heatmap:
            if start_heatmap is None:
                raise ValueError("this waypoint predictor is conditioned on the start heatmap P^0: pass it")
            features = torch.cat([features, start_heatmap], dim=1)
        if self.unet_kind == "plain":
            heatmaps, bottleneck = self.unet(features, return_bottleneck=True)
            return heatmaps, self.traversed_head(bottleneck.mean(dim=(2, 3)))
        heatmaps, decoded = self.unet(features, return_features=True)
        return heatmaps, self.traversed_head(decoded)
