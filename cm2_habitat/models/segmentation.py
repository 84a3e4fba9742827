"""RGB(-D) semantic segmentation UNet producing chi_hat before ground projection (paper Sec. 3.4)."""

from __future__ import annotations

import torch
from torch import nn

from habitat_extensions.semantics import NUM_CM2_CLASSES

from .resnet_unet import ResNetUNet
from .unet import UNet

# ``plain``: this plugin's UNet of ``widths``; ``resnet18``: the authors' segmenter (ggeorgak11/CM2
# ``models/networks/resnetUnet.py``): all five ResNet18 levels as encoder, decoder 512 / 256 / 256 / 128 / 64.
SEGMENTER_ARCHITECTURES = ("plain", "resnet18")
AUTHORS_SEGMENTER_DECODER = (512, 256, 256, 128, 64)


class RGBSegmentationUNet(nn.Module):
    """Per-pixel 27-class logits from an RGB (or RGB-D) frame; pre-trained separately from CM2.

    RGB is expected in [0, 1]; depth, if used, as metres (it is a fourth input channel).
    Shapes: (B, 3 | 4, H, W), e.g. 256 x 256 -> (B, 27, H, W) logits.
    ``architecture`` (:data:`SEGMENTER_ARCHITECTURES`): ``plain`` uses ``widths``; ``resnet18`` ignores them and
    initialises its ResNet18 from ``pretrained``, a local torchvision resnet18 state dict (None: random init).
    """

    def __init__(
        self,
        use_depth: bool = False,
        num_classes: int = NUM_CM2_CLASSES,
        widths: tuple[int, ...] = (32, 64, 128, 256),
        architecture: str = "plain",
        pretrained: str | None = None,
    ) -> None:
        super().__init__()
        if architecture not in SEGMENTER_ARCHITECTURES:
            raise ValueError(
                f"segmenter architecture must be one of {SEGMENTER_ARCHITECTURES}, got {architecture!r}"
            )
        if pretrained is not None and architecture != "resnet18":
            raise ValueError(
                f"pretrained weights initialise the resnet18 segmenter, not the {architecture!r} one"
            )
        self.use_depth, self.architecture = use_depth, architecture
        self.in_channels = 4 if use_depth else 3
        if architecture == "resnet18":
            self.unet = ResNetUNet(
                self.in_channels,
                num_classes,
                depth=len(AUTHORS_SEGMENTER_DECODER),
                decoder_widths=AUTHORS_SEGMENTER_DECODER,
                imagenet_weights=pretrained,
            )
        else:
            self.unet = UNet(self.in_channels, num_classes, widths)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.shape[1] != self.in_channels:
            raise ValueError(f"expected {self.in_channels} input channels, got {image.shape[1]}")
        return self.unet(image)
