"""Egocentric map encoder: a ResNet18 truncated to stride 16, ending in the model width."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .resnet_unet import resnet18_backbone

MAP_ENCODER_STRIDE = 16  # conv1 (2) * maxpool (2) * layer2 (2) * layer3 or the strided projection (2)
# "layer3": conv1 .. layer3 (stride 16, 256 channels) + 1x1 conv to d (the cpu_small preset, the original here);
# "layer2": conv1 .. layer2 (stride 8, 128 channels) + 3x3 stride-2 conv to d (the authors' public code).
MAP_ENCODER_TRUNCATIONS = ("layer3", "layer2")


def one_hot_maps(ids: torch.Tensor, num_classes: int) -> torch.Tensor:
    """Class ids (..., H, W) -> one-hot float (..., num_classes, H, W) (a scatter: 5x cheaper than F.one_hot +
    movedim)."""
    out = torch.zeros(*ids.shape[:-2], num_classes, *ids.shape[-2:], device=ids.device)
    return out.scatter_(-3, ids.long().unsqueeze(-3), 1.0)


class _SummedRows(torch.autograd.Function):
    """``embedding_bag(idx, table, mode="sum")`` with a faster weight gradient: one ``index_add_`` per column
    of ``idx`` (torch's embedding_bag backward took ~340 ms for a batch of 8 on one Zen 3 thread, 1.6x the
    convolution's forward; this one ~220 ms)."""

    @staticmethod
    def forward(ctx, idx: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(idx)
        ctx.rows = table.shape[0]
        return F.embedding_bag(idx, table, mode="sum")

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[None, torch.Tensor]:
        (idx,) = ctx.saved_tensors
        grad = grad.contiguous()
        grad_table = grad.new_zeros(ctx.rows, grad.shape[1])
        for column in idx.unbind(1):
            grad_table.index_add_(0, column, grad)
        return None, grad_table


def one_hot_conv2d(ids: torch.Tensor, conv: nn.Conv2d) -> torch.Tensor:
    """``conv(one_hot(ids))`` without the one-hot: every output pixel is the sum, over the kernel's taps, of the
    kernel column of the class under the tap (zero-padded taps add nothing), gathered with ``embedding_bag``.
    The same function as the convolution up to float rounding, for ~1/6 of its forward time and ~1/2 of its
    forward + backward on the 27-class 192 x 192 maps (the ResNet's 7x7 conv1 is a third of the map encoder's
    FLOPs, all of them multiplications by 0 or 1).

    ids (B, H, W) integer class ids in [0, conv.in_channels) -> (B, conv.out_channels, H', W') (channels-last
    strides)."""
    if conv.groups != 1 or conv.dilation != (1, 1) or isinstance(conv.padding, str):
        raise ValueError(f"one_hot_conv2d takes a plain convolution (groups 1, dilation 1), got {conv}")
    weight = conv.weight  # (O, C, kh, kw)
    out_channels, classes, kh, kw = weight.shape
    low, high = (int(v) for v in torch.aminmax(ids))
    if low < 0 or high >= classes:
        raise ValueError(f"class ids must lie in [0, {classes}) for this encoder, got [{low}, {high}]")
    (sh, sw), (ph, pw) = conv.stride, conv.padding
    padded = F.pad(ids.long(), (pw, pw, ph, ph), value=-1)
    patches = padded.unfold(1, kh, sh).unfold(2, kw, sw)  # (B, H', W', kh, kw)
    batch, height, width = patches.shape[:3]
    taps = (torch.arange(kh * kw, device=ids.device) * classes).view(kh, kw)
    padding_row = kh * kw * classes  # the zero row of the table
    idx = torch.where(patches >= 0, patches + taps, padding_row).reshape(-1, kh * kw)
    # Row tap * C + class: the kernel column the class contributes at that tap.
    table = torch.cat(
        [weight.permute(2, 3, 1, 0).reshape(padding_row, out_channels), weight.new_zeros(1, out_channels)]
    )
    out = _SummedRows.apply(idx, table).view(batch, height, width, out_channels).permute(0, 3, 1, 2)
    return out if conv.bias is None else out + conv.bias.view(1, -1, 1, 1)


class MapEncoder(nn.Module):
    """Y = Enc(s): map tokens for the cross-modal attention (paper Sec. 3.2, "Egocentric Map Encoding").

    torchvision ResNet18 truncated as ``truncation`` says, with ``conv1`` taking ``in_channels`` channels,
    then a projection to ``feature_dim`` at stride 16. Built with ``weights=None`` (never downloads);
    ``imagenet_weights_path`` optionally loads a local torchvision ``resnet18`` state dict (see
    :func:`resnet18_backbone`).

    Shapes: (B, in_channels, H, W) float maps, or (B, H, W) integer class ids (the one-hot maps they stand for,
    through :func:`one_hot_conv2d`) -> tokens (B, H/16 * W/16, feature_dim) in row-major order, and the token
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
        if not maps.is_floating_point() and maps.device.type != "cpu":
            # On a GPU the convolution of the one-hot maps is cheap (and index_add_ would not be deterministic).
            maps = one_hot_maps(maps, self.in_channels)
        if maps.is_floating_point():
            features = self.projection(self.backbone(maps))
        else:  # class ids on the CPU: conv1 of their one-hot maps, then the rest of the backbone
            conv1, rest = self.backbone[0], self.backbone[1:]
            features = self.projection(rest(one_hot_conv2d(maps, conv1)))
        grid = (features.shape[-2], features.shape[-1])
        return features.flatten(2).transpose(1, 2), grid
