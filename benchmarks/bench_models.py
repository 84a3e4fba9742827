"""Benchmark the CM2 networks of each model preset (faithful, cpu_small): forward and forward+backward time,
peak memory, parameter counts and FLOPs per sample, beside the authors' public model counted from its layer
shapes (docs/fidelity.md).

    python benchmarks/bench_models.py [--out benchmarks/results/models.json] [--threads 1] [--device cpu]
        [--presets faithful cpu_small] [--batch-sizes 1 16]

FLOPs are 2 x multiply-accumulates of convolutions, linear layers and attention matmuls (torch's
FlopCounterMode; norms, activations and resizing are not counted), per sample at batch 1 with an 80-token
instruction; "without text encoder" is what a step costs once the instruction is encoded (the policy).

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
from collections.abc import Callable
from pathlib import Path

import torch
import torchvision
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from cm2_habitat.models import CM2, MODEL_PRESETS, CM2Loss, CM2ModelConfig, RGBSegmentationUNet
from cm2_habitat.models.cm2 import PARTS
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


MODULES = PARTS  # the named parts of CM2
ALL = "CM2 (all)"


def parameter_counts(model: CM2) -> dict[str, dict[str, int]]:
    def count(module: torch.nn.Module) -> dict[str, int]:
        parameters = list(module.parameters())
        return {
            "total": sum(p.numel() for p in parameters),
            "trainable": sum(p.numel() for p in parameters if p.requires_grad),
        }

    modules = {name: model.get_submodule(name) for name in MODULES}
    modules |= {ALL: model, "rgb_segmentation_unet (separate)": RGBSegmentationUNet()}
    return {name: count(module) for name, module in modules.items()}


def _sdpa_cpu_flops(query: tuple, key: tuple, value: tuple, *args: object, **kwargs: object) -> int:
    return sdpa_flop_count(query, key, value)


# FlopCounterMode knows the GPU attention kernels but not the CPU one nn.MultiheadAttention calls.
_FLOP_FORMULAS = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _sdpa_cpu_flops}


def flops_per_sample(model: CM2) -> dict[str, int]:
    """FLOPs of one forward at batch 1, per module, with the text encoder and without it."""
    batch = make_batch(model.config, 1, torch.device("cpu"))
    model.train()  # the counted (non-fused) attention path; BatchNorm's mode does not change the count
    with torch.no_grad(), FlopCounterMode(display=False, custom_mapping=_FLOP_FORMULAS) as counter:
        model(batch)
    counts = {k: sum(v.values()) for k, v in counter.get_flop_counts().items()}
    flops = {name: counts.get(f"CM2.{name}", 0) for name in MODULES}
    flops[ALL] = counts["CM2"]
    flops["CM2 without text encoder"] = counts["CM2"] - flops["text_encoder"]
    model.eval()
    return flops


# --------------------------------------------------------------------------- the authors' model, by shapes
# Counted from the layer shapes of ggeorgak11/CM2 (models/networks/*.py, models/__init__.py, train_options.py
# defaults; CM2 = --vln_no_map --use_first_waypoint, CM2-GT = --vln): 192 x 192 maps, d = 128, d_ff = 64,
# 8 heads, 4 encoder + 4 decoder layers, k - 1 = 9 predicted heatmaps of 24 x 24, BERT-base. "used" counts the
# layers the forward runs; "registered" adds what the modules hold but never run (each torchvision resnet18
# keeps its later stages and fc, and BERT's pooler, the only BERT part left trainable by
# --finetune_bert_last_layer, is not used). FLOPs as above (2 x MACs of convs, linears, attention matmuls).
BERT_BASE_PARAMETERS = 109_482_240  # BertModel bert-base-uncased, pooler included
BERT_BASE_POOLER = 768 * 768 + 768


class _Count:
    def __init__(self) -> None:
        self.used = self.registered = self.macs = 0

    def conv(self, cin: int, cout: int, k: int, out_hw: int, bias: bool = True, bn: bool = False) -> None:
        n = cin * cout * k * k + (cout if bias else 0) + (2 * cout if bn else 0)
        self.used += n
        self.registered += n
        self.macs += cin * cout * k * k * out_hw * out_hw

    def convrelu(self, cin: int, cout: int, k: int, out_hw: int) -> None:  # conv (bias) + BN + ReLU
        self.conv(cin, cout, k, out_hw, bias=True, bn=True)

    def linear(self, fan_in: int, fan_out: int, tokens: int) -> None:
        self.used += fan_in * fan_out + fan_out
        self.registered += fan_in * fan_out + fan_out
        self.macs += fan_in * fan_out * tokens

    def unused(self, n: int) -> None:
        self.registered += n

    def add(self, other: _Count) -> None:
        self.used += other.used
        self.registered += other.registered
        self.macs += other.macs

    def row(self) -> dict[str, int]:
        return {"used": self.used, "registered": self.registered, "flops": 2 * self.macs}


_RESNET18_STAGES = ((64, 64, 4), (64, 128, 8), (128, 256, 16), (256, 512, 32))  # (in, out, stride)


def _resnet18_trunk(c: _Count, in_channels: int, size: int, stages: int) -> None:
    """torchvision resnet18 with conv1 replaced: conv1 .. layer{stages} run; the rest is only registered."""
    c.conv(in_channels, 64, 7, size // 2, bias=False, bn=True)
    for index, (cin, cout, stride) in enumerate(_RESNET18_STAGES):
        target = c if index < stages else _Count()
        hw = size // stride
        for block in range(2):
            first_in = cin if block == 0 else cout
            target.conv(first_in, cout, 3, hw, bias=False, bn=True)
            target.conv(cout, cout, 3, hw, bias=False, bn=True)
            if block == 0 and cin != cout:
                target.conv(cin, cout, 1, hw, bias=False, bn=True)
        if target is not c:
            c.unused(target.used)
    c.unused(512 * 1000 + 1000)  # fc


def _authors_attention(c: _Count, d: int, d_ff: int, layers: int, text: int, tokens: int) -> None:
    def mha(queries: int, keys: int) -> None:
        c.linear(d, d, queries)  # W_Q
        c.linear(d, d, keys)  # W_K
        c.linear(d, d, keys)  # W_V
        c.linear(d, d, queries)  # output
        c.used, c.registered = c.used + 2 * d, c.registered + 2 * d  # LayerNorm
        c.macs += 2 * queries * keys * d  # QK^T and attention x V over all heads

    def ffn(n: int) -> None:
        c.linear(d, d_ff, n)
        c.linear(d_ff, d, n)
        c.used, c.registered = c.used + 2 * d, c.registered + 2 * d

    for _ in range(layers):  # encoder: the instruction
        mha(text, text)
        ffn(text)
    for _ in range(layers):  # decoder: map tokens, self then cross (K, V from the encoder output)
        mha(tokens, tokens)
        mha(tokens, text)
        ffn(tokens)


def _authors_map_unet(c: _Count, cin: int, cout: int, size: int, d: int) -> None:
    """ResNetUnetBlock of resnetUnetHierarchical.py (with the attention input at layer3)."""
    _resnet18_trunk(c, cin, size, stages=3)
    c.convrelu(64, 64, 1, size // 2)
    c.convrelu(64, 64, 1, size // 4)
    c.convrelu(128, 128, 1, size // 8)
    c.convrelu(256 + d, 256, 1, size // 16)
    c.convrelu(128 + 256, 256, 3, size // 8)
    c.convrelu(64 + 256, 256, 3, size // 4)
    c.convrelu(64 + 256, 128, 3, size // 2)
    c.convrelu(cin, 64, 3, size)
    c.convrelu(64, 64, 3, size)
    c.convrelu(64 + 128, 64, 3, size)
    c.conv(64, cout, 1, size)


def _authors_map_encoder(c: _Count, cin: int, size: int, d: int) -> None:
    """map_encoder.py: resnet18 conv1 .. layer2, then a 3x3 stride-2 conv (no bias) to d."""
    _resnet18_trunk(c, cin, size, stages=2)
    c.conv(128, d, 3, size // 16, bias=False)


def _authors_waypoint_unet(c: _Count, d: int, heatmap: int, out: int) -> None:
    """resnetUnetGoalPred.py on the d x 12 x 12 attention output upsampled to the heatmap size."""
    _resnet18_trunk(c, d, heatmap, stages=2)
    c.convrelu(64, 64, 1, heatmap // 2)
    c.convrelu(64, 64, 1, heatmap // 4)
    c.convrelu(128, 128, 1, heatmap // 8)
    c.convrelu(64 + 128, 128, 3, heatmap // 4)
    c.convrelu(64 + 128, 128, 3, heatmap // 2)
    c.convrelu(d, 64, 3, heatmap)
    c.convrelu(64, 64, 3, heatmap)
    c.convrelu(64 + 128, 64, 3, heatmap)
    c.conv(64, out, 1, heatmap)
    # Coverage (traversed) head: three stride-2 convs + BN, two linears, 2 classes per waypoint.
    c.conv(64, 32, 3, heatmap // 2, bn=True)
    c.conv(32, 16, 3, heatmap // 4, bn=True)
    c.conv(16, 8, 3, heatmap // 8, bn=True)
    c.linear(8 * (heatmap // 8) ** 2, 32, 1)
    c.linear(32, 2 * out, 1)


def authors_model_counts(variant: str = "cm2", words: int = INSTRUCTION_WORDS) -> dict[str, dict[str, int]]:
    """Parameters (used / registered) and FLOPs per sample of the authors' CM2 or CM2-GT, by module."""
    size, d, d_ff, layers, heatmap, k = 192, 128, 64, 4, 24, 10
    tokens = (size // 16) ** 2
    rows: dict[str, _Count] = {}
    text = rows["text_encoder"] = _Count()
    bert_layer_macs = 4 * 768 * 768 * words + 2 * words * words * 768 + 2 * 768 * 3072 * words
    text.used, text.registered = BERT_BASE_PARAMETERS - BERT_BASE_POOLER, BERT_BASE_PARAMETERS
    text.macs = 12 * bert_layer_macs
    text.linear(768, d, words)
    if variant == "cm2":
        _authors_map_encoder(rows.setdefault("map_predictor.occupancy_encoder", _Count()), 3, size, d)
        _authors_attention(
            rows.setdefault("map_predictor.attention", _Count()), d, d_ff, layers, words, tokens
        )
        _authors_map_unet(rows.setdefault("map_predictor.occupancy_unet", _Count()), 3, 3, size, d)
        semantic = rows["map_predictor.semantic_unet"] = _Count()
        semantic.convrelu(27, 1, 1, size)  # chi_hat reduced from 27 channels to 1
        _authors_map_unet(semantic, 3 + 1, 27, size, d)
        semantic_in = 27  # the semantic encoder reads g^s's raw logits
    else:
        semantic_in = 1  # CM2-GT: the ground-truth map as one channel of class indices
    _authors_map_encoder(rows.setdefault("semantic_encoder", _Count()), semantic_in, size, d)
    _authors_attention(rows.setdefault("path_attention", _Count()), d, d_ff, layers, words, tokens)
    waypoint = rows["waypoint_predictor"] = _Count()
    waypoint.conv(d + 1, d, 1, size // 16)  # conv_point1: the start heatmap P^0 joined at 12 x 12
    _authors_waypoint_unet(waypoint, d, heatmap, k - 1)
    total = _Count()
    for row in rows.values():
        total.add(row)
    out = {name: row.row() for name, row in rows.items()}
    out[ALL] = total.row()
    out["CM2 without text encoder"] = {
        key: out[ALL][key] - out["text_encoder"][key] for key in ("used", "registered", "flops")
    }
    return out


def _check_resnet18_shapes() -> None:
    """The shape counter reproduces torchvision's resnet18 parameter count (guards the authors' rows)."""
    c = _Count()
    _resnet18_trunk(c, 3, 224, stages=4)
    expected = sum(p.numel() for p in torchvision.models.resnet18(weights=None).parameters())
    if c.registered != expected:
        raise AssertionError(f"resnet18 shape count {c.registered} != torchvision's {expected}")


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
    parser.add_argument("--presets", nargs="+", default=list(MODEL_PRESETS), choices=list(MODEL_PRESETS))
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--text-encoder", default=EMBEDDED_TEXT_MODEL, help="name_or_path of the text model")
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    _check_resnet18_shapes()
    devices = [torch.device("cpu")] if args.device in ("cpu", "all") else []
    if args.device in ("cuda", "all") and torch.cuda.is_available():
        devices.append(torch.device("cuda"))
    results: dict[str, dict[str, object]] = {}
    for preset in args.presets:
        torch.manual_seed(0)
        model = CM2(CM2ModelConfig.from_preset(preset, text_encoder_name_or_path=args.text_encoder))
        parameters, flops = parameter_counts(model), flops_per_sample(model)
        rows = [
            row for device in devices for row in bench_device(model, device, args.batch_sizes, args.repeats)
        ]
        results[preset] = {
            "describe": model.config.describe(),
            "config": dict(vars(model.config)),
            "parameters": parameters,
            "flops_per_sample": flops,
            "timings": rows,
        }
        model.cpu()
        del model
    authors = {"cm2": authors_model_counts("cm2"), "cm2_gt": authors_model_counts("cm2_gt")}

    for device in devices:
        print(f"{device.type}: cm2.eval.precision=auto -> {resolve_precision('auto', device)}")
    print(f"\n{'preset':10} {'device':6} {'batch':>5}  {'case':62} {'ms':>10} {'peak MiB':>9}")
    for preset, result in results.items():
        for row in result["timings"]:
            print(
                f"{preset:10} {row['device']:6} {row['batch']:>5}  {row['case']:62} {row['ms']:>10.1f} "
                f"{row['peak_mib']:>9.1f}"
            )
    names = [*MODULES, ALL, "CM2 without text encoder"]
    header = "".join(f" {p + ' params':>18} {p + ' GFLOPs':>16}" for p in results)
    print(f"\n{'module (CM2, 192 x 192)':34}{header} {'authors params':>16} {'authors GFLOPs':>15}")
    for name in names:
        cells = ""
        for result in results.values():
            count = result["parameters"].get(name, {}).get("total")
            if name == "CM2 without text encoder":
                count = result["parameters"][ALL]["total"] - result["parameters"]["text_encoder"]["total"]
            cells += f" {count:>18,} {result['flops_per_sample'][name] / 1e9:>16.2f}"
        a = authors["cm2"][name]
        print(f"{name:34}{cells} {a['used']:>16,} {a['flops'] / 1e9:>15.2f}")
    a = authors["cm2"][ALL]
    print(
        f"\nauthors' CM2: {a['registered']:,} parameters registered (unused resnet18 stages / fc, BERT pooler); "
        f"CM2-GT: {authors['cm2_gt'][ALL]['used']:,} used, "
        f"{authors['cm2_gt']['CM2 without text encoder']['flops'] / 1e9:.2f} GFLOPs without the text encoder"
    )
    atomic_write_json(
        args.out,
        {
            "torch": torch.__version__,
            "threads": args.threads,
            "text_encoder": args.text_encoder,
            "instruction_tokens": INSTRUCTION_WORDS,
            "auto_precision": {d.type: str(resolve_precision("auto", d)) for d in devices},
            "bfloat16_native": {d.type: bfloat16_is_fast(d) for d in devices},
            "presets": results,
            "authors_model": authors,
            "target_ms_forward_batch1_cpu_1_thread": 50.0,
        },
    )
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
