"""Benchmark the CM2 networks: forward and forward+backward time, peak memory and parameter counts.

    python benchmarks/bench_models.py [--out benchmarks/results/models.json] [--threads 1] [--device cpu]

CPU peak memory is the growth of the process's max RSS (``resource.getrusage``) during a measurement: a lower
bound when an earlier measurement already raised the peak, so measurements run from small to large.
GPU peak memory is ``torch.cuda.max_memory_allocated``.
"""

from __future__ import annotations

import argparse
import copy
import resource
import statistics
import sys
import time
from pathlib import Path
from typing import Callable

import torch

from cm2_habitat.models import CM2, CM2Loss, CM2ModelConfig, RGBSegmentationUNet
from cm2_habitat.models.inference import prepare_for_inference
from cm2_habitat.models.precision import autocast, bfloat16_is_fast, resolve_precision
from habitat_extensions.conventions import NUM_OCCUPANCY_CLASSES
from habitat_extensions.semantics import NUM_CM2_CLASSES
from habitat_extensions.text import EMBEDDED_TEXT_MODEL
from habitat_extensions.utils import atomic_write_json

INSTRUCTION_WORDS = 80  # a typical R2R instruction (~30 words) is ~40-80 word pieces


def make_batch(config: CM2ModelConfig, batch_size: int, device: torch.device) -> dict[str, torch.Tensor]:
    size, heatmap = config.map_size, config.geometry.heatmap_size
    return {
        "occupancy_input": torch.rand(batch_size, NUM_OCCUPANCY_CLASSES, size, size, device=device),
        "semantic_projection": torch.rand(batch_size, NUM_CM2_CLASSES, size, size, device=device),
        "instruction_ids": torch.randint(1000, 5000, (batch_size, INSTRUCTION_WORDS), device=device),
        "instruction_mask": torch.ones(batch_size, INSTRUCTION_WORDS, dtype=torch.long, device=device),
        "start_heatmap": torch.rand(batch_size, 1, heatmap, heatmap, device=device),
    }


def make_targets(config: CM2ModelConfig, batch_size: int, device: torch.device) -> dict[str, torch.Tensor]:
    size, heatmap, k = config.map_size, config.geometry.heatmap_size, config.num_waypoints
    return {
        "occupancy_target": torch.randint(0, NUM_OCCUPANCY_CLASSES, (batch_size, size, size), device=device),
        "semantic_target": torch.randint(0, NUM_CM2_CLASSES, (batch_size, size, size), device=device),
        "waypoint_heatmaps": torch.rand(batch_size, k, heatmap, heatmap, device=device),
        "waypoint_visible": torch.ones(batch_size, k, device=device),
        "waypoint_traversed": torch.zeros(batch_size, k, device=device),
    }


def measure(
    fn: Callable[[], object], device: torch.device, repeats: int, warmup: int = 2
) -> dict[str, float]:
    """Median wall time (ms) over ``repeats`` calls and the peak memory (MiB) of those calls."""

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    # Memory baselines before the warm-up: the first call is the one that raises the peak.
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        baseline = torch.cuda.memory_allocated()
    rss_before_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - start) * 1000)
    if device.type == "cuda":
        peak_mib = (torch.cuda.max_memory_allocated() - baseline) / 2**20
    else:
        peak_mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before_kib) / 1024
    return {"ms": statistics.median(times), "peak_mib": peak_mib}


def parameter_counts(model: CM2) -> dict[str, dict[str, int]]:
    def count(module: torch.nn.Module) -> dict[str, int]:
        parameters = list(module.parameters())
        return {
            "total": sum(p.numel() for p in parameters),
            "trainable": sum(p.numel() for p in parameters if p.requires_grad),
        }

    modules = {
        "text_encoder": model.text_encoder,
        "map_predictor.occupancy_encoder": model.map_predictor.occupancy_encoder,
        "map_predictor.attention": model.map_predictor.attention,
        "map_predictor.occupancy_unet": model.map_predictor.occupancy_unet,
        "map_predictor.semantic_unet": model.map_predictor.semantic_unet,
        "semantic_encoder": model.semantic_encoder,
        "path_attention": model.path_attention,
        "waypoint_predictor": model.waypoint_predictor,
        "CM2 (all)": model,
        "rgb_segmentation_unet (separate)": RGBSegmentationUNet(),
    }
    return {name: count(module) for name, module in modules.items()}


def inference_runner(net: torch.nn.Module, inputs: dict[str, torch.Tensor]) -> Callable[[], object]:
    def run() -> object:
        with torch.inference_mode():
            return net(inputs)

    return run


def bench_device(
    model: CM2, device: torch.device, batch_sizes: list[int], repeats: int
) -> list[dict[str, object]]:
    config, criterion = model.config, CM2Loss()
    model.to(device)
    rows = []
    for batch_size in batch_sizes:
        batch = make_batch(config, batch_size, device)
        targets = make_targets(config, batch_size, device)
        n = repeats if batch_size == 1 else max(2, repeats // 5)
        with torch.no_grad():
            features, _ = model.encode_instruction(batch["instruction_ids"], batch["instruction_mask"])
        reused = {k: v for k, v in batch.items() if k != "instruction_ids"}
        reused["instruction_features"] = features

        def forward(inputs: dict[str, torch.Tensor]) -> Callable[[], object]:
            def run() -> object:
                with torch.inference_mode():
                    return model(inputs)

            return run

        def train_step(
            inputs: dict[str, torch.Tensor], labels: dict[str, torch.Tensor]
        ) -> Callable[[], None]:
            def run() -> None:
                model.zero_grad(set_to_none=True)
                criterion(model(inputs), labels)["loss"].backward()

            return run

        model.eval()
        cases = [
            ("forward, instruction encoded once", forward(reused)),
            ("forward, with text encoder", forward(batch)),
        ]
        if device.type == "cpu":
            cases.append(("forward, encoded once, channels_last", forward(reused)))
        for name, fn in cases:
            if "channels_last" in name:
                model.to(memory_format=torch.channels_last)
            rows.append({"device": device.type, "batch": batch_size, "case": name, **measure(fn, device, n)})
            model.to(memory_format=torch.contiguous_format)
        # What the policy runs: BatchNorm folded into the convolutions + channels_last (+ bf16 weights with
        # cm2.eval.precision=bfloat16, or auto on AMX CPUs / bf16 GPUs), on a copy.
        for precision in ("float32", "bfloat16"):
            prepared = prepare_for_inference(copy.deepcopy(model), precision)
            case = f"forward, encoded once, prepare_for_inference {precision} (policy)"
            run_prepared = inference_runner(prepared, reused)
            rows.append(
                {"device": device.type, "batch": batch_size, "case": case, **measure(run_prepared, device, n)}
            )
            del prepared, run_prepared
        model.train()
        for precision in ("float32", "bfloat16"):
            dtype = resolve_precision(precision, device)
            with autocast(dtype, device):
                result = measure(train_step(batch, targets), device, max(1, n // 2), warmup=1)
            case = f"forward+backward (train, {precision}{' autocast' if precision != 'float32' else ''})"
            rows.append({"device": device.type, "batch": batch_size, "case": case, **result})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/models.json"))
    parser.add_argument("--threads", type=int, default=1, help="CPU threads (1 = the single-core target)")
    parser.add_argument("--device", choices=["cpu", "cuda", "all"], default="all")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--text-encoder", default=EMBEDDED_TEXT_MODEL, help="name_or_path of the text model")
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = CM2(CM2ModelConfig(text_encoder_name_or_path=args.text_encoder))
    devices = [torch.device("cpu")] if args.device in ("cpu", "all") else []
    if args.device in ("cuda", "all") and torch.cuda.is_available():
        devices.append(torch.device("cuda"))
    rows = [row for device in devices for row in bench_device(model, device, args.batch_sizes, args.repeats)]
    parameters = parameter_counts(model.cpu())

    for device in devices:
        print(f"{device.type}: cm2.eval.precision=auto -> {resolve_precision('auto', device)}")
    print(f"{'device':6} {'batch':>5}  {'case':62} {'ms':>10} {'peak MiB':>9}")
    for row in rows:
        print(
            f"{row['device']:6} {row['batch']:>5}  {row['case']:62} {row['ms']:>10.1f} {row['peak_mib']:>9.1f}"
        )
    print(f"\n{'module':36} {'parameters':>12} {'trainable':>12}")
    for name, count in parameters.items():
        print(f"{name:36} {count['total']:>12,} {count['trainable']:>12,}")
    atomic_write_json(
        args.out,
        {
            "torch": torch.__version__,
            "threads": args.threads,
            "text_encoder": args.text_encoder,
            "instruction_tokens": INSTRUCTION_WORDS,
            "auto_precision": {d.type: str(resolve_precision("auto", d)) for d in devices},
            "bfloat16_native": {d.type: bfloat16_is_fast(d) for d in devices},
            "config": {k: v for k, v in vars(model.config).items()},
            "timings": rows,
            "parameters": parameters,
            "target_ms_forward_batch1_cpu_1_thread": 50.0,
        },
    )
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
