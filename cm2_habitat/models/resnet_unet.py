"""UNets on a torchvision ResNet18 encoder: the faithful preset's g^o, g^s and waypoint predictor f, and the authors'
RGB segmenter (all five levels).

The layout follows the description of the authors' public networks (docs/fidelity.md): the ResNet18 stem and
stages as the encoder (first convolution replaced for the input channels), a 1x1 conv on every skip, and a
decoder of single 3x3 conv blocks that ends at full resolution on a two-conv branch of the raw input.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
import torchvision
from torch import nn

from .unet import concat_at_bottleneck

# Channels and strides of the ResNet18 stages used as encoder levels: stem (conv1+bn+relu, /2), layer1
# (after the max-pool, /4), layer2 (/8), layer3 (/16), layer4 (/32).
RESNET18_LEVEL_CHANNELS: tuple[int, ...] = (64, 64, 128, 256, 512)
FULL_RESOLUTION_CHANNELS = 64


def resnet18_backbone(in_channels: int, imagenet_weights: str | None = None) -> torchvision.models.ResNet:
    """torchvision ``resnet18`` whose ``conv1`` takes ``in_channels`` channels; nothing is downloaded.

    ``imagenet_weights`` is a local torchvision resnet18 state dict (e.g. ``resnet18-f37072fd.pth``); its RGB
    ``conv1`` filters are averaged over colour and repeated for every input channel. None: random init.
    """
    resnet = torchvision.models.resnet18(weights=None)
    if imagenet_weights is None:
        resnet.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        return resnet
    weights_file = Path(imagenet_weights).expanduser()
    if not weights_file.is_file():
        raise FileNotFoundError(
            f"ImageNet ResNet18 weights {weights_file} not found: give a local torchvision resnet18 "
            "state dict (e.g. resnet18-f37072fd.pth) or set the weights path to None to train from scratch"
        )
    state = torch.load(weights_file, map_location="cpu", weights_only=True)
    rgb_filters = state["conv1.weight"]  # (64, 3, 7, 7)
    state["conv1.weight"] = rgb_filters.mean(dim=1, keepdim=True).repeat(1, in_channels, 1, 1)
    resnet.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
    resnet.load_state_dict(state)
    return resnet


class ConvBNReLU(nn.Sequential):
    """One conv (``kernel`` 1 or 3, resolution preserved), BatchNorm, ReLU."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int) -> None:
        super().__init__(
            nn.Conv2d(in_channels, out_channels, kernel, padding=kernel // 2, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )


class ResNetUNet(nn.Module):
    """A UNet whose encoder is the first ``depth`` levels of a ResNet18 (stem /2, layer1 /4, layer2 /8,
    layer3 /16, layer4 /32).

    Every encoder level passes through a 1x1 ConvBNReLU (the deepest one after ``bottleneck_features`` are
    concatenated to it: CM2 puts H^o there); each decoder block upsamples (bilinear) the previous output to the
    next skip's size, concatenates the skip and applies one 3x3 ConvBNReLU of ``decoder_widths[i]`` channels. The
    last skip is a full-resolution branch of two 3x3 ConvBNReLU (64) on the raw input; a 1x1 conv gives
    ``out_channels``.
    depth 4 with decoder (256, 256, 128, 64) is the map predictor's, depth 3 with (128, 128, 64) the waypoint
    predictor's, depth 5 with (512, 256, 256, 128, 64) the authors' RGB segmenter's.

    Shapes: x (B, in_channels, H, W), bottleneck_features (B, bottleneck_channels, h, w) (resized to H/2^depth
    when it differs) -> (B, out_channels, H, W); with ``return_features`` also the last decoder features
    (B, decoder_widths[-1], H, W).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        depth: int = 4,
        decoder_widths: tuple[int, ...] = (256, 256, 128, 64),
        bottleneck_channels: int = 0,
        imagenet_weights: str | None = None,
    ) -> None:
        super().__init__()
        if not 1 <= depth <= len(RESNET18_LEVEL_CHANNELS):
            raise ValueError(f"depth must be 1..{len(RESNET18_LEVEL_CHANNELS)}, got {depth}")
        if len(decoder_widths) != depth:
            raise ValueError(f"decoder_widths needs one width per level ({depth}), got {decoder_widths}")
        resnet = resnet18_backbone(in_channels, imagenet_weights)
        stages = [
            nn.Sequential(resnet.conv1, resnet.bn1, resnet.relu),
            nn.Sequential(resnet.maxpool, resnet.layer1),
            resnet.layer2,
            resnet.layer3,
            resnet.layer4,
        ]
        self.encoder = nn.ModuleList(stages[:depth])
        level_channels = RESNET18_LEVEL_CHANNELS[:depth]
        self.bottleneck_channels = bottleneck_channels
        deepest = level_channels[-1]
        self.laterals = nn.ModuleList(ConvBNReLU(c, c, 1) for c in level_channels[:-1])
        self.bottleneck = ConvBNReLU(deepest + bottleneck_channels, deepest, 1)
        self.full_resolution = nn.Sequential(
            ConvBNReLU(in_channels, FULL_RESOLUTION_CHANNELS, 3),
            ConvBNReLU(FULL_RESOLUTION_CHANNELS, FULL_RESOLUTION_CHANNELS, 3),
        )
        skip_channels = [*reversed(level_channels[:-1]), FULL_RESOLUTION_CHANNELS]
        self.decoder = nn.ModuleList()
        previous = deepest
        for skip, width in zip(skip_channels, decoder_widths):
            self.decoder.append(ConvBNReLU(previous + skip, width, 3))
            previous = width
        self.head = nn.Conv2d(previous, out_channels, kernel_size=1)
        self.in_channels = in_channels
        self.feature_channels = previous

    def forward(
        self,
        x: torch.Tensor,
        bottleneck_features: torch.Tensor | None = None,
        return_features: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        full_resolution = self.full_resolution(x)
        levels = []
        for stage in self.encoder:
            x = stage(x)
            levels.append(x)
        x = levels.pop()  # the deepest level is the bottleneck's input
        if self.bottleneck_channels:
            x = concat_at_bottleneck(x, bottleneck_features)
        x = self.bottleneck(x)
        skips = [lateral(level) for lateral, level in zip(self.laterals, levels)]
        for block, skip in zip(self.decoder, [*reversed(skips), full_resolution]):
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=True)
            x = block(torch.cat([x, skip], dim=1))
        out = self.head(x)
        return (out, x) if return_features else out


class TraversedHead(nn.Module):
    """xi_hat logits from the waypoint UNet's last features: three stride-2 3x3 ConvBNReLU (64 -> 32 -> 16 -> 8
    channels), flattened, a hidden layer of 32 and one logit per waypoint.

    Shapes: (B, in_channels, u, u) -> (B, num_waypoints); ``heatmap_size`` u fixes the flattened size.
    """

    def __init__(self, in_channels: int, heatmap_size: int, num_waypoints: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        size, previous = heatmap_size, in_channels
        for width in (32, 16, 8):
            layers += [
                nn.Conv2d(previous, width, 3, stride=2, padding=1, bias=False),
                nn.BatchNorm2d(width),
                nn.ReLU(inplace=True),
            ]
            size, previous = (size + 1) // 2, width
        self.convs = nn.Sequential(*layers)
        self.mlp = nn.Sequential(
            nn.Linear(previous * size * size, 32), nn.ReLU(inplace=True), nn.Linear(32, num_waypoints)
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.convs(features).flatten(1))
