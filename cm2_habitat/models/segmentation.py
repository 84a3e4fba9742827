"""RGB(-D) semantic segmentation UNet producing chi_hat before ground projection (paper Sec. 3.4)."""

from __future__ import annotations

import torch
from torch import nn

from habitat_extensions.semantics import NUM_CM2_CLASSES

from .unet import UNet


class RGBSegmentationUNet(nn.Module):
    """Per-pixel 27-class logits from an RGB (or RGB-D) frame; pre-trained separately from CM2.

    RGB is expected in [0, 1]; depth, if used, as metres (it is a fourth input channel).
    Shapes: (B, 3 | 4, H, W), e.g. 256 x 256 -> (B, 27, H, W) logits.
    """

    def __init__(
        self,
        use_depth: bool = False,
        num_classes: int = NUM_CM2_CLASSES,
        widths: tuple[int, ...] = (32, 64, 128, 256),
    ) -> None:
        super().__init__()
        self.use_depth = use_depth
        self.in_channels = 4 if use_depth else 3
        self.unet = UNet(self.in_channels, num_classes, widths)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.shape[1] != self.in_channels:
            raise ValueError(f"expected {self.in_channels} input channels, got {image.shape[1]}")
        return self.unet(image)
