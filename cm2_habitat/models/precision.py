"""Numeric precision for training (autocast) and frozen inference (bfloat16 weights), in one place.

``"auto"`` picks bfloat16 only where the hardware runs it natively and fast: a CUDA device with bf16 support,
or a CPU with AMX tiles or AVX512-BF16 dot products (oneDNN then runs bf16 convolutions and matmuls faster than
fp32: measured 1.45x for a CM2 training update on a 2-core AMD EPYC with AVX512-BF16, ~2x with AMX). Elsewhere
bf16 is emulated and slower, so ``"auto"`` stays in float32. ``"float32"`` reproduces exact fp32 numbers.
"""

from __future__ import annotations

import contextlib
from typing import Any

import torch
from torch import nn

PRECISIONS = ("auto", "float32", "bfloat16")


def bfloat16_is_fast(device: torch.device | str) -> bool:
    """Whether ``device`` runs bfloat16 natively (CUDA with bf16, or a CPU with AMX tiles or AVX512-BF16)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        if not torch.backends.mkldnn.is_available():
            return False
        probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")  # private, so guarded
        return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in probes)
    return False


def resolve_precision(precision: str, device: torch.device | str, key: str = "precision") -> torch.dtype:
    """``"auto" | "float32" | "bfloat16"`` -> the dtype to compute in on ``device``; ``key`` names the setting."""
    if precision not in PRECISIONS:
        raise ValueError(f"{key} must be one of {PRECISIONS}, got {precision!r}")
    if precision == "auto":
        return torch.bfloat16 if bfloat16_is_fast(device) else torch.float32
    return torch.bfloat16 if precision == "bfloat16" else torch.float32


def autocast(dtype: torch.dtype, device: torch.device | str) -> contextlib.AbstractContextManager:
    """Mixed-precision context for a training step: bf16 autocast, or nothing for float32.

    Losses stay in float32 under autocast (cross-entropy and reductions autocast to fp32), and bf16 has fp32's
    exponent range, so no gradient scaler is needed.
    """
    if dtype == torch.float32:
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=dtype)


def _cast_floats(value: Any, dtype: torch.dtype) -> Any:
    if isinstance(value, torch.Tensor):
        return value.to(dtype) if value.is_floating_point() and value.dtype != dtype else value
    if isinstance(value, dict):
        return {k: _cast_floats(v, dtype) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_cast_floats(v, dtype) for v in value)
    return value


def cast_for_inference(model: nn.Module, dtype: torch.dtype) -> nn.Module:
    """Store ``model``'s weights in ``dtype`` and make its ``forward`` take and return float32 tensors.

    Floating inputs (also inside dicts / tuples) are cast to ``dtype`` on the way in and floating outputs back
    to float32 on the way out, so callers (mapping, waypoint decoding, the controller) never see bf16.
    """
    if dtype == torch.float32:
        return model.float()
    model.to(dtype)
    model.register_forward_pre_hook(lambda _module, args: _cast_floats(args, dtype))
    model.register_forward_hook(lambda _module, _args, output: _cast_floats(output, torch.float32))
    return model
