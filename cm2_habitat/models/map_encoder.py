"""Egocentric map encoder: a ResNet18 truncated at stride 16 plus a 1x1 projection to the model width."""

from __future__ import annotations

from pathlib import Path

import torch
import torchvision
from torch import nn

MAP_ENCODER_STRIDE = 16  # conv1 (2) * maxpool (2) * layer2 (2) * layer3 (2)
_RESNET18_LAYER3_CHANNELS = 256


class MapEncoder(nn.Module):
    """Y = Enc(s): map tokens for the cross-modal attention (paper Sec. 3.2, "Egocentric Map Encoding").

    torchvision ResNet18 ``conv1 .. layer3`` with ``conv1`` taking ``in_channels`` channels, then a 1x1
    convolution to ``feature_dim``. Built with ``weights=None`` (never downloads); ``imagenet_weights_path``
    optionally loads a local torchvision ``resnet18`` state dict, whose RGB ``conv1`` filters are averaged
    over colour and repeated for every map channel.

    Shapes: (B, in_channels, H, W) -> tokens (B, H/16 * W/16, feature_dim) in row-major order, and the token
    grid (H/16, W/16): 192 x 192 -> 144 tokens (12 x 12), 384 x 384 -> 576 tokens (24 x 24).
    """

    def __init__(
        self, in_channels: int, feature_dim: int = 128, imagenet_weights_path: str | None = None
    ) -> None:
        super().__init__()
        resnet = torchvision.models.resnet18(weights=None)
        if imagenet_weights_path is not None:
            _load_imagenet_weights(resnet, imagenet_weights_path, in_channels)
        else:
            resnet.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.backbone = nn.Sequential(
            resnet.conv1, resnet.bn1, resnet.relu, resnet.maxpool, resnet.layer1, resnet.layer2, resnet.layer3
        )
        self.projection = nn.Conv2d(_RESNET18_LAYER3_CHANNELS, feature_dim, kernel_size=1)
        self.in_channels = in_channels
        self.feature_dim = feature_dim

    def forward(self, maps: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int]]:
        features = self.projection(self.backbone(maps))
        grid = (features.shape[-2], features.shape[-1])
        return features.flatten(2).transpose(1, 2), grid


def _load_imagenet_weights(resnet: nn.Module, path: str, in_channels: int) -> None:
    weights_file = Path(path).expanduser()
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
