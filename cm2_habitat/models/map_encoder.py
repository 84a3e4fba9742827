"""Egocentric map encoder: a ResNet18 truncated to stride 16, ending in the model width."""

from __future__ import annotations

import torch
from torch import nn

from .resnet_unet import resnet18_backbone

MAP_ENCODER_STRIDE = 16  # conv1 (2) * maxpool (2) * layer2 (2) * layer3 or the strided projection (2)
# "layer3": conv1 .. layer3 (stride 16, 256 channels) + 1x1 conv to d (the cpu_small preset, the original here);
# "layer2": conv1 .. layer2 (stride 8, 128 channels) + 3x3 stride-2 conv to d (the authors' public code).
MAP_ENCODER_TRUNCATIONS = ("layer3", "layer2")


class MapEncoder(nn.Module):
    """Y = Enc(s): map tokens for the cross-modal attention (paper Sec. 3.2, "Egocentric Map Encoding").

    torchvision ResNet18 truncated as ``truncation`` says, with ``conv1`` taking ``in_channels`` channels,
    then a projection to ``feature_dim`` at stride 16. Built with ``weights=None`` (never downloads);
    ``imagenet_weights_path`` optionally loads a local torchvision ``resnet18`` state dict (see
    :func:`resnet18_backbone`).

    Shapes: (B, in_channels, H, W) -> tokens (B, H/16 * W/16, feature_dim) in row-major order, and the token
    grid (H/16, W/16): 192 x 192 -> 144 tokens (12 x 12), 384 x 384 -> 576 tokens (24 x 24).
    """

    def __init__(
        self,
        in_channels: int,
        feature_dim: int = 128,
        imagenet_weights_path: str | None = None,
        truncation: str = "layer3",
    ) -> None:
        super().__init__()
        if truncation not in MAP_ENCODER_TRUNCATIONS:
            raise ValueError(
                f"map encoder truncation must be one of {MAP_ENCODER_TRUNCATIONS}, got {truncation!r}"
            )
        resnet = resnet18_backbone(in_channels, imagenet_weights_path)
        stages = [resnet.conv1, resnet.bn1, resnet.relu, resnet.maxpool, resnet.layer1, resnet.layer2]
        if truncation == "layer3":
            self.backbone = nn.Sequential(*stages, resnet.layer3)
            self.projection = nn.Conv2d(256, feature_dim, kernel_size=1)
        else:
            self.backbone = nn.Sequential(*stages)
            self.projection = nn.Conv2d(128, feature_dim, 3, stride=2, padding=1, bias=False)
        self.in_channels = in_channels
        self.feature_dim = feature_dim
        self.truncation = truncation

    def forward(self, maps: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int]]:
        features = self.projection(self.backbone(maps))
        grid = (features.shape[-2], features.shape[-1])
        return features.flatten(2).transpose(1, 2), grid
