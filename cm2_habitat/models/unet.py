"""A UNet with four encoder and four decoder conv blocks and skip connections (paper appendix), shared by
the map predictor, the RGB segmentation network and the waypoint predictor."""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

NormLayer = Callable[[int], nn.Module]


def group_norm(channels: int) -> nn.Module:
    """GroupNorm with up to 8 groups: batch-size independent, for UNets with a tiny (2 x 2) bottleneck."""
    return nn.GroupNorm(min(8, channels), channels)


def concat_at_bottleneck(x: torch.Tensor, features: torch.Tensor | None) -> torch.Tensor:
    """x (B, C, h, w) with ``features`` (B, F, h', w') bilinearly resized to (h, w) and concatenated: (B, C + F,
    h, w). A UNet built with ``bottleneck_channels`` > 0 needs the features."""
    if features is None:
        raise ValueError("this UNet concatenates features at its bottleneck: pass bottleneck_features")
    if features.shape[-2:] != x.shape[-2:]:
        features = F.interpolate(features, size=x.shape[-2:], mode="bilinear", align_corners=False)
    return torch.cat([x, features], dim=1)


class ConvBlock(nn.Sequential):
    """Two (3x3 conv, norm, ReLU); resolution preserved."""

    def __init__(self, in_channels: int, out_channels: int, norm_layer: NormLayer = nn.BatchNorm2d) -> None:
        super().__init__(
            nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False),
            norm_layer(out_channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False),
            norm_layer(out_channels),
            nn.ReLU(inplace=True),
        )


class UNet(nn.Module):
    """Encoder blocks at H, H/2, H/4, H/8 (2x2 max-pool after each, rounding up), a bottleneck block at H/16,
    and decoder
    blocks back at H/8 .. H, each fed the upsampled previous output concatenated with the encoder skip.

    ``bottleneck_channels`` > 0 adds an input concatenated at the bottleneck (CM2 puts the attended map
    features H there); it is bilinearly resized to the bottleneck resolution when it differs. Any H, W work
    (pooling rounds up, upsampling goes back to each skip's exact size).

    Shapes: x (B, in_channels, H, W), bottleneck_features (B, bottleneck_channels, h, w)
    -> (B, out_channels, H, W); with ``return_bottleneck`` also the bottleneck (B, widths[-1], H/16, W/16).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        widths: tuple[int, ...] = (16, 32, 64, 128),
        bottleneck_channels: int = 0,
        norm_layer: NormLayer = nn.BatchNorm2d,
    ) -> None:
        super().__init__()
        self.bottleneck_channels = bottleneck_channels
        self.encoder = nn.ModuleList()
        previous = in_channels
        for width in widths:
            self.encoder.append(ConvBlock(previous, width, norm_layer))
            previous = width
        self.bottleneck = ConvBlock(previous + bottleneck_channels, widths[-1], norm_layer)
        self.decoder = nn.ModuleList()
        previous = widths[-1]
        for width in reversed(widths):
            self.decoder.append(ConvBlock(previous + width, width, norm_layer))
            previous = width
        self.head = nn.Conv2d(previous, out_channels, kernel_size=1)
        self.in_channels = in_channels

    def forward(
        self,
        x: torch.Tensor,
        bottleneck_features: torch.Tensor | None = None,
        return_bottleneck: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        skips = []
        for block in self.encoder:
            x = block(x)
            skips.append(x)
            x = F.max_pool2d(x, 2, ceil_mode=True)  # ceil: odd sizes (3 x 3) never shrink to 0
        if self.bottleneck_channels:
            x = concat_at_bottleneck(x, bottleneck_features)
        bottleneck = x = self.bottleneck(x)
        for block, skip in zip(self.decoder, reversed(skips)):
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([x, skip], dim=1))
        out = self.head(x)
        return (out, bottleneck) if return_bottleneck else out
