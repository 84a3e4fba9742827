"""The two RGB segmenters (``cm2.segmenter.architecture``: plain | resnet18) per frame, as the policy runs them.

    OMP_NUM_THREADS=1 python benchmarks/bench_segmenter.py [--sizes 128 256] [--repeats 7]
                                                           [--json benchmarks/results/segmenter.json]

Parameters, and milliseconds per frame (batch 1, RGB) of each network prepared for inference (BatchNorm folded,
channels_last) at float32 and at ``cm2.eval.precision=auto`` (bf16 weights where native), the architectures
interleaved within every repeat; the table and the JSON report the median over repeats. Writes the JSON
atomically.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

from bench_common import ROOT, load_average

ARCHITECTURES = {"plain": {"widths": (16, 32, 64, 128)}, "resnet18": {}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "segmenter.json")
    args = parser.parse_args(argv)

    import torch

    from cm2_habitat.models import RGBSegmentationUNet
    from cm2_habitat.models.inference import prepare_for_inference
    from habitat_extensions.utils import atomic_write_json

    result: dict[str, Any] = {"load_before": load_average(), "torch_threads": torch.get_num_threads()}
    nets, params = {}, {}
    for name, kwargs in ARCHITECTURES.items():
        for precision in ("float32", "auto"):
            torch.manual_seed(0)
            net = RGBSegmentationUNet(architecture=name, **kwargs)
            params[name] = sum(p.numel() for p in net.parameters())
            nets[(name, precision)] = prepare_for_inference(net, precision)
    times: dict[str, list[float]] = {}
    with torch.no_grad():
        for size in args.sizes:
            image = torch.rand(1, 3, size, size).contiguous(memory_format=torch.channels_last)
            for net in nets.values():
                net(image)  # warm-up
            for _ in range(args.repeats):
                for (name, precision), net in nets.items():
                    start = time.perf_counter()
                    net(image)
                    times.setdefault(f"{name} {precision} {size}", []).append(
                        1000 * (time.perf_counter() - start)
                    )
    result["parameters"] = params
    result["ms_per_frame"] = {key: statistics.median(v) for key, v in times.items()}
    result["load_after"] = load_average()
    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.json, result, sort_keys=True)
    print(f"{result['torch_threads']} thread(s), load {result['load_before']}")
    print(
        "| architecture | parameters | " + " | ".join(f"{s} px fp32 | {s} px auto" for s in args.sizes) + " |"
    )
    print("|---|---:|" + "---:|---:|" * len(args.sizes))
    for name in ARCHITECTURES:
        cells = [
            f"{result['ms_per_frame'][f'{name} {p} {s}']:.0f} ms"
            for s in args.sizes
            for p in ("float32", "auto")
        ]
        print(f"| {name} | {params[name]:,} | " + " | ".join(cells) + " |")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
