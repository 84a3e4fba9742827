"""Inference-time speed-ups that leave a trained model's outputs unchanged (up to float / bf16 rounding)."""

from __future__ import annotations

import itertools

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval
from torchvision.models.resnet import BasicBlock

from cm2_habitat.models.precision import cast_for_inference, resolve_precision


def _fold_sequential(sequential: nn.Sequential) -> int:
    folded = 0
    names = list(sequential._modules)
    for first, second in itertools.pairwise(names):
        conv, norm = sequential._modules[first], sequential._modules[second]
        if isinstance(conv, nn.Conv2d) and isinstance(norm, nn.BatchNorm2d):
            sequential._modules[first] = fuse_conv_bn_eval(conv, norm)
            sequential._modules[second] = nn.Identity()
            folded += 1
    return folded


def _fold_basic_block(block: BasicBlock) -> int:
    block.conv1 = fuse_conv_bn_eval(block.conv1, block.bn1)
    block.conv2 = fuse_conv_bn_eval(block.conv2, block.bn2)
    block.bn1, block.bn2 = nn.Identity(), nn.Identity()
    return 2


def fold_batch_norms(model: nn.Module) -> int:
    """Fold every eval-mode BatchNorm2d that directly follows a Conv2d into it. Returns the number folded.

    Covers ``nn.Sequential`` pairs (UNet blocks, the ResNet stem, downsample branches) and torchvision's
    ``BasicBlock`` (conv1/bn1, conv2/bn2).
    """
    if model.training:
        raise ValueError("fold_batch_norms needs a model in eval mode (running statistics are folded)")
    folded = 0
    for module in list(model.modules()):
        if isinstance(module, BasicBlock):
            folded += _fold_basic_block(module)
        elif isinstance(module, nn.Sequential):
            folded += _fold_sequential(module)
    return folded


def prepare_for_inference(model: nn.Module, precision: str = "float32", key: str = "precision") -> nn.Module:
    """eval() + BatchNorm folding + channels_last memory format (about 20-30% faster convolutions on CPU), and
    bfloat16 weights when ``precision`` resolves to bf16 (see :mod:`cm2_habitat.models.precision`; about 2x
    faster again on an AMX CPU; outputs stay float32). ``key`` names the setting in errors.

    The model is modified in place and must not be trained afterwards.
    """
    model.eval()
    fold_batch_norms(model)
    model.to(memory_format=torch.channels_last)
    parameter = next(model.parameters(), None)
    device = parameter.device if parameter is not None else torch.device("cpu")
    return cast_for_inference(model, resolve_precision(precision, device, key))
