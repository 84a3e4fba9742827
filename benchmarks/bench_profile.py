"""Profile of one CM2 training update, part by part, against the machine's own matmul peak.

    python benchmarks/bench_profile.py [--variant cm2 cm2_gt] [--batch-size 8] [--threads 2] [--repeats 5]

For every network part (text encoder, map encoders, map UNets, attention, waypoint head) the part runs forward
and backward on its own, on the inputs it received in a real forward pass, under the trainer's autocast; its
FLOPs per sample come from ``torch.utils.flop_counter`` (matmuls and convolutions, forward + backward). The loss,
the optimizer step and data loading (the trainer's dataset + collate on a synthetic store of the real layout)
are timed the same way, and the whole update is timed as the trainer runs it. The peak (bf16 and fp32) is the
faster of a large GEMM and a large 3x3 convolution, measured in the same run with the same threads; the JSON
names the CPU and whether it has AMX / AVX512-BF16. Prints a table, writes JSON atomically.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from cm2_habitat.data.dataset import CM2SampleDataset, collate
from cm2_habitat.data.synthetic import write_synthetic_store
from cm2_habitat.models import CM2, CM2Loss, CM2ModelConfig
from cm2_habitat.models.cm2 import PARTS  # profiled on their own, on captured inputs (absent ones skipped)
from cm2_habitat.models.precision import autocast, bfloat16_is_fast, resolve_precision
from habitat_extensions.conventions import MapGeometry
from habitat_extensions.text import EMBEDDED_TEXT_MODEL
from habitat_extensions.utils import atomic_write_json


def timed(fn: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    """Median wall time of ``fn`` in ms."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1000)
    return statistics.median(times)


def gemm_peak_tflops(dtype: torch.dtype, n: int = 4096, repeats: int = 3) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    ms = timed(lambda: a @ b, repeats)
    return 2 * n**3 / (ms / 1000) / 1e12


def conv_peak_tflops(dtype: torch.dtype, repeats: int = 3) -> float:
    """A large 3x3 convolution through oneDNN (channels_last, 256 -> 256 channels at 48 x 48, batch 8)."""
    x = torch.randn(8, 256, 48, 48, dtype=dtype).contiguous(memory_format=torch.channels_last)
    w = torch.randn(256, 256, 3, 3, dtype=dtype).contiguous(memory_format=torch.channels_last)
    ms = timed(lambda: torch.nn.functional.conv2d(x, w, padding=1), repeats)
    return 2 * 8 * 48 * 48 * 256 * 256 * 9 / (ms / 1000) / 1e12


def machine_peaks(dtypes: tuple[torch.dtype, ...]) -> dict[str, dict[str, float]]:
    """Per dtype: a large GEMM, a large convolution, and the peak (the larger). Both, because the GEMM goes
    through MKL, which on AMD CPUs takes slower paths than oneDNN's convolutions (measured: fp32 GEMM 0.08 vs
    3x3 convolution 0.11 TFLOP/s on a 2-core EPYC), and the networks here are mostly convolutions. Only the
    ``dtypes`` asked for: bf16 without AMX or AVX512-BF16 is emulated, and its 4096^3 GEMM alone takes minutes."""
    out = {}
    for name, dtype in (("bf16", torch.bfloat16), ("fp32", torch.float32)):
        if dtype in dtypes:
            gemm, conv = gemm_peak_tflops(dtype), conv_peak_tflops(dtype)
            out[name] = {"gemm": gemm, "conv3x3": conv, "peak": max(gemm, conv)}
    return out


def cpu_description() -> dict[str, Any]:
    """The CPU's model name and the matrix instructions torch sees (what bounds bf16 speed)."""
    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    probes = {"amx": "_is_amx_tile_supported", "avx512_bf16": "_is_avx512_bf16_supported"}
    isa = {k: bool(getattr(torch.cpu, fn, lambda: False)()) for k, fn in probes.items()}
    return {"model_name": name, "cores": os.cpu_count(), **isa}


def _tensors(value: Any) -> Iterator[torch.Tensor]:
    if isinstance(value, torch.Tensor):
        yield value
    elif isinstance(value, (tuple, list)):
        for v in value:
            yield from _tensors(v)
    elif isinstance(value, dict):
        for v in value.values():
            yield from _tensors(v)


def _detach_inputs(value: Any) -> Any:
    """A copy of captured inputs cut from the graph; floats that carried gradient keep requiring it."""
    if isinstance(value, torch.Tensor):
        out = value.detach().clone()
        return out.requires_grad_(True) if value.requires_grad and out.is_floating_point() else out
    if isinstance(value, tuple):
        return tuple(_detach_inputs(v) for v in value)
    if isinstance(value, list):
        return [_detach_inputs(v) for v in value]
    if isinstance(value, dict):
        return {k: _detach_inputs(v) for k, v in value.items()}
    return value


def capture_part_inputs(model: CM2, batch: dict[str, torch.Tensor]) -> dict[str, tuple[tuple, dict]]:
    captured: dict[str, tuple[tuple, dict]] = {}
    modules = dict(model.named_modules())
    handles = [
        modules[name].register_forward_pre_hook(
            lambda _m, args, kwargs, name=name: captured.setdefault(name, _detach_inputs((args, kwargs))),
            with_kwargs=True,
        )
        for name in PARTS
        if name in modules
    ]
    try:
        model(batch)
    finally:
        for handle in handles:
            handle.remove()
    return captured


def forward_backward(module: torch.nn.Module, args: tuple, kwargs: dict) -> Callable[[], None]:
    def run() -> None:
        module.zero_grad(set_to_none=True)
        outputs = module(*args, **kwargs)
        total = sum(t.float().sum() for t in _tensors(outputs) if t.requires_grad)
        if isinstance(total, torch.Tensor):
            total.backward()

    return run


def flops_of(fn: Callable[[], object]) -> int:
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return int(counter.get_total_flops())


def profile_variant(
    variant: str,
    batch_size: int,
    repeats: int,
    map_size: int,
    dtype: torch.dtype,
    store_dir: Path,
    preset: str = "cpu_small",
) -> dict[str, Any]:
    torch.manual_seed(0)
    config = CM2ModelConfig.from_preset(
        preset, variant=variant, map_size=map_size, text_encoder_name_or_path=EMBEDDED_TEXT_MODEL
    )
    model, criterion = CM2(config).train(), CM2Loss()
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=2e-4)
    dataset = CM2SampleDataset(str(store_dir), MapGeometry(size=map_size), variant)
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(0)).tolist()
    batches = (
        collate([dataset[order[(n * batch_size + i) % len(order)]] for i in range(batch_size)])
        for n in range(10**9)
    )
    batch = next(batches)
    targets = batch  # the loss reads its targets from the same collated dict

    rows: list[dict[str, Any]] = []

    def add(part: str, ms: float, flops: int = 0) -> None:
        rows.append({"part": part, "ms": ms, "gflop_per_sample": flops / batch_size / 1e9})

    add("data loading (dataset + collate, main process)", timed(lambda: next(batches), repeats))
    with autocast(dtype, torch.device("cpu")):
        inputs = capture_part_inputs(model, batch)
        modules = dict(model.named_modules())
        for name, (args, kwargs) in inputs.items():
            run = forward_backward(modules[name], args, kwargs)
            add(f"{name} (fwd+bwd)", timed(run, repeats), flops_of(run))
        if "text_encoder" in inputs:
            encoder = model.text_encoder
            encoder.cache_frozen = False
            run = forward_backward(encoder, *inputs["text_encoder"])
            add("text_encoder uncached (fwd+bwd, reference)", timed(run, repeats), flops_of(run))
            encoder.cache_frozen = True
        outputs = {k: v.detach().requires_grad_(v.is_floating_point()) for k, v in model(batch).items()}
        add("loss (fwd+bwd)", timed(lambda: criterion(outputs, targets)["loss"].backward(), repeats))

    def update() -> None:
        optimizer.zero_grad(set_to_none=True)
        with autocast(dtype, torch.device("cpu")):
            loss = criterion(model(batch), targets)["loss"]
        loss.backward()
        optimizer.step()

    update()  # Adam's state exists from here on
    add("optimizer step (Adam)", timed(optimizer.step, repeats))
    step_ms = timed(update, repeats)
    step_flops = flops_of(update)
    return {
        "variant": variant,
        "batch_size": batch_size,
        "parts": rows,
        "update_ms": step_ms,
        "update_gflop_per_sample": step_flops / batch_size / 1e9,
        "samples_per_s": batch_size / (step_ms / 1000),
        "achieved_tflops": step_flops / (step_ms / 1000) / 1e12,
        "text_cache": {
            "hits": model.text_encoder.frozen_cache.hits,
            "misses": model.text_encoder.frozen_cache.misses,
        },
    }


# The throughput issue's training targets (samples/s on 2 CPU cores, cpu_small preset).
TARGET_SAMPLES_PER_S = {"cm2_gt": 80.0, "cm2": 20.0}


def throughput_bound(result: dict[str, Any], peak_tflops: float, preset: str) -> dict[str, Any]:
    """What the machine allows: samples/s at 100 % of the measured peak, and the share of the peak the target
    would need (above 1: no implementation of this network reaches it on this machine)."""
    gflop = result["update_gflop_per_sample"]
    at_peak = peak_tflops * 1e3 / gflop
    target = TARGET_SAMPLES_PER_S.get(result["variant"]) if preset == "cpu_small" else None
    out: dict[str, Any] = {"samples_per_s_at_peak": at_peak, "target_samples_per_s": target}
    text = f"{at_peak:.1f} samples/s at 100 % of the peak ({gflop:.2f} GFLOP/sample)"
    if target is not None:
        out["target_fraction_of_peak"] = target / at_peak
        text += f"; the target {target:g} samples/s needs {100 * target / at_peak:.0f} % of the peak"
    out["text"] = text
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--variant", nargs="+", default=["cm2", "cm2_gt"], choices=["cm2", "cm2_gt"])
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--preset", default="cpu_small", help="cm2.model.preset (the CPU targets: cpu_small)")
    parser.add_argument("--map-size", type=int, default=192)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--precision", default="auto", help="training autocast: auto | bfloat16 | float32")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/profile.json"))
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    dtype = resolve_precision(args.precision, torch.device("cpu"))
    cpu = cpu_description()
    # fp32 always (the reference); bf16 where it is native or asked for.
    native_bf16 = bfloat16_is_fast(torch.device("cpu"))
    peaks = machine_peaks(
        (torch.float32, torch.bfloat16) if native_bf16 or dtype == torch.bfloat16 else (torch.float32,)
    )
    peak = peaks["bf16" if dtype == torch.bfloat16 else "fp32"]["peak"]
    with tempfile.TemporaryDirectory() as tmp:
        store = Path(tmp) / "store"
        write_synthetic_store(str(store), episodes=16, steps=8, map_size=args.map_size)
        results = [
            profile_variant(v, args.batch_size, args.repeats, args.map_size, dtype, store, args.preset)
            for v in args.variant
        ]

    print(
        f"cpu: {cpu['model_name']} ({cpu['cores']} cores; AMX {cpu['amx']}, AVX512-BF16 {cpu['avx512_bf16']})"
    )
    for name, p in peaks.items():
        print(
            f"{name} peak ({args.threads} threads): {p['peak']:.3f} TFLOP/s "
            f"(GEMM {p['gemm']:.3f}, 3x3 convolution {p['conv3x3']:.3f})"
        )
    for result in results:
        result["fraction_of_peak"] = result["achieved_tflops"] / peak
        result["bound"] = throughput_bound(result, peak, args.preset)
        print(
            f"\n{result['variant']} ({args.preset}): batch {result['batch_size']}, {dtype}, update {result['update_ms']:.0f} ms "
            f"= {result['samples_per_s']:.1f} samples/s, {result['update_gflop_per_sample']:.2f} GFLOP/sample, "
            f"{result['achieved_tflops']:.3f} TFLOP/s = {100 * result['fraction_of_peak']:.1f} % of peak"
        )
        print(f"  bound: {result['bound']['text']}")
        print(f"  {'part':58} {'ms':>8} {'GFLOP/sample':>13} {'% of peak':>10}")
        for row in result["parts"]:
            tflops = (
                row["gflop_per_sample"] * result["batch_size"] / max(row["ms"], 1e-9)
            )  # GFLOP/ms = TFLOP/s
            row["fraction_of_peak"] = tflops / peak
            share = f"{100 * tflops / peak:9.1f}%" if row["gflop_per_sample"] else ""
            print(f"  {row['part']:58} {row['ms']:8.1f} {row['gflop_per_sample']:13.3f} {share:>10}")
    atomic_write_json(
        args.out,
        {
            "torch": torch.__version__,
            "threads": args.threads,
            "precision": str(dtype),
            "cpu": cpu,
            "matmul_peak_tflops": peaks,
            "map_size": args.map_size,
            "preset": args.preset,
            "results": results,
        },
    )
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
