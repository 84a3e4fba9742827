"""Numeric precision for training (autocast) and frozen inference (bfloat16 weights), in one place.

``"auto"`` picks bfloat16 only where the hardware runs it natively and fast: a CUDA device of compute capability
8.0 or more (Ampere on; torch's ``is_bf16_supported()`` also counts the emulated bf16 of Volta / Turing), or a CPU
with AMX tiles or AVX512-BF16 dot products (oneDNN then runs bf16 convolutions and matmuls faster than fp32:
measured 1.45x for a CM2 training update on a 2-core AMD EPYC with AVX512-BF16, ~2x with AMX). Elsewhere bf16 is
emulated and slower, so ``"auto"`` stays in float32. ``"float16"`` is the choice for Volta / Turing tensor cores:
fp16 autocast, with a gradient scaler in training (:func:`grad_scaler`). ``"float32"`` reproduces exact fp32
numbers.
"""

from __future__ import annotations

import contextlib
from typing import Any

import torch
from torch import nn

PRECISIONS = ("auto", "float32", "bfloat16", "float16")
_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def bfloat16_is_fast(device: torch.device | str) -> bool:
    """Whether ``device`` runs bfloat16 natively (CUDA of compute capability >= 8.0, or a CPU with AMX tiles or
    AVX512-BF16)."""
    device = torch.device(device)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            return False
        major, _ = torch.cuda.get_device_capability(device)
        return major >= 8 and torch.cuda.is_bf16_supported(including_emulation=False)
    if device.type == "cpu":
        if not torch.backends.mkldnn.is_available():
            return False
        probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")  # private, so guarded
        return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in probes)
    return False


def resolve_precision(precision: str, device: torch.device | str, key: str = "precision") -> torch.dtype:
    """``"auto" | "float32" | "bfloat16" | "float16"`` -> the dtype to compute in on ``device``; ``key`` names the
    setting."""
    if precision not in PRECISIONS:
        raise ValueError(f"{key} must be one of {PRECISIONS}, got {precision!r}")
    if precision == "auto":
        return torch.bfloat16 if bfloat16_is_fast(device) else torch.float32
    return _DTYPES[precision]


def autocast(dtype: torch.dtype, device: torch.device | str) -> contextlib.AbstractContextManager:
    """Mixed-precision context for a training step: bf16 / fp16 autocast, or nothing for float32.

    Losses stay in float32 under autocast (cross-entropy and reductions autocast to fp32); bf16 has fp32's
    exponent range, so only fp16 needs a gradient scaler (:func:`grad_scaler`).
    """
    if dtype == torch.float32:
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=dtype)


def grad_scaler(dtype: torch.dtype, device: torch.device | str) -> torch.amp.GradScaler:
    """The gradient scaler of a training in ``dtype``: active for float16 only; for float32 / bfloat16 a disabled
    one, whose ``scale`` / ``unscale_`` / ``step`` / ``update`` leave the loss, gradients and step as they are."""
    return torch.amp.GradScaler(torch.device(device).type, enabled=dtype == torch.float16)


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
