"""Benchmark of training data loading: samples/s out of the trainer's DataLoader (``make_loader``: batches of a
sample store, with 0..n worker processes, pinned when a GPU is there; the maps compact, uint8, beside what
the same batch takes as floats) against the samples/s of the model's update (widening the maps, forward, loss,
backward, Adam) on the same batches, and the memory that update takes. The loader must outrun the update, or the
device waits for data.

    OMP_NUM_THREADS=1 python benchmarks/bench_loader.py [--map-size 192] [--batch-size 8] [--batches 12]
        [--workers 0 1 2] [--updates 2] [--preset cpu_small] [--out benchmarks/results/loader.json]

A synthetic store (``cm2_habitat.data.synthetic``) in a temporary folder; CUDA when available, else the CPU.
Prints a table and writes the JSON atomically.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from cm2_habitat.configs import check_sensor_geometry, loss_config, model_config
from cm2_habitat.data.dataset import CM2SampleDataset
from cm2_habitat.data.synthetic import write_synthetic_store
from cm2_habitat.models import CM2, CM2Loss
from cm2_habitat.models.inputs import class_ids, dense_occupancy, dense_semantic_projection
from cm2_habitat.models.precision import autocast, grad_scaler, resolve_precision
from cm2_habitat.registration import compose_config, register_all
from cm2_habitat.training import Ranks, make_loader, to_device
from habitat_extensions.utils import atomic_write_json


def _config(store: Path, args: argparse.Namespace, workers: int) -> Any:
    return compose_config(
        "cm2",
        [
            f"cm2.model.preset={args.preset}",
            f"cm2.model.map_size={args.map_size}",
            f"cm2.data.store_path={store}",
            f"cm2.train.batch_size={args.batch_size}",
            f"cm2.train.num_workers={workers}",
        ],
    )


def loader_rate(cfg: Any, device: torch.device, batches: int) -> dict[str, float]:
    """samples/s of ``batches`` batches out of the loader and onto ``device`` (after one batch of warm-up,
    which starts the workers)."""
    dataset = CM2SampleDataset(cfg.cm2.data.store_path, check_sensor_geometry(cfg), "cm2")
    loader = make_loader(dataset, cfg, Ranks(), 0, device)
    it = iter(loader)
    to_device(next(it), device, False)
    t0 = time.perf_counter()
    for _ in range(batches):
        batch = to_device(next(it), device, False)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    wall = time.perf_counter() - t0
    size = int(cfg.cm2.train.batch_size)
    batch_mb = sum(v.nbytes for v in batch.values()) / 2**20
    # The same batch with its maps widened to the floats (and int64 targets) the model computes with.
    occupancy = dense_occupancy(batch["occupancy_input"])
    widened = {
        "occupancy_input": occupancy,
        "semantic_projection": dense_semantic_projection(batch["semantic_projection"], occupancy.dim()),
        "occupancy_target": class_ids(batch["occupancy_target"]),
        "semantic_target": class_ids(batch["semantic_target"]),
    }
    dense_mb = batch_mb + sum(widened[k].nbytes - batch[k].nbytes for k in widened) / 2**20
    return {"samples_per_s": batches * size / wall, "batch_mb": batch_mb, "dense_batch_mb": dense_mb}


def _peak_bytes(device: torch.device) -> int:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device)
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def update_rate(cfg: Any, device: torch.device, updates: int) -> tuple[float, float]:
    """samples/s of the model's update on one batch, repeated (the data already on ``device``), and the memory
    the model, its optimizer state and the updates took: on CUDA the peak allocated, on the CPU the growth of the
    peak resident set (MiB)."""
    base = _peak_bytes(device)
    torch.manual_seed(0)
    model = CM2(model_config(cfg.cm2)).to(device).train()
    criterion = CM2Loss(loss_config(cfg.cm2)).to(device)
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=2e-4)
    dtype = resolve_precision(cfg.cm2.train.precision, device)
    scaler = grad_scaler(dtype, device)
    dataset = CM2SampleDataset(cfg.cm2.data.store_path, check_sensor_geometry(cfg), "cm2")
    batch = to_device(next(iter(make_loader(dataset, cfg, Ranks(), 0))), device, False)

    def step() -> None:
        with autocast(dtype, device):
            outputs = model(batch)
        losses = criterion({k: v.float() for k, v in outputs.items()}, batch)
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(losses["loss"]).backward()
        scaler.step(optimizer)
        scaler.update()

    step()  # warm-up
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    for _ in range(updates):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    rate = updates * int(cfg.cm2.train.batch_size) / (time.perf_counter() - t0)
    return rate, (_peak_bytes(device) - base) / 2**20


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--map-size", type=int, default=192)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--batches", type=int, default=12)
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--updates", type=int, default=2)
    p.add_argument("--preset", default="cpu_small", choices=["cpu_small", "faithful"])
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--steps", type=int, default=16)
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "loader.json"))
    args = p.parse_args()
    register_all()
    device = torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")
    with tempfile.TemporaryDirectory(prefix="bench_loader_") as tmp:
        store = Path(tmp) / "store"
        write_synthetic_store(str(store), episodes=args.episodes, steps=args.steps, map_size=args.map_size)
        rows = {w: loader_rate(_config(store, args, w), device, args.batches) for w in args.workers}
        model, memory_mib = update_rate(_config(store, args, 0), device, args.updates)
    result = {
        "device": torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else platform.processor() or "cpu",
        "cpu_count": os.cpu_count(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "torch_threads": torch.get_num_threads(),
        "map_size": args.map_size,
        "batch_size": args.batch_size,
        "preset": args.preset,
        "pin_memory": device.type == "cuda",
        "loader": {str(w): r for w, r in rows.items()},
        "model_update_samples_per_s": model,
        "model_update_memory_mib": memory_mib,
    }
    print(f"device {result['device']}, map {args.map_size}, batch {args.batch_size}, preset {args.preset}")
    print(f"{'source':<26}{'samples/s':>12}{'batch MB':>10}{'as floats MB':>14}")
    for w, r in rows.items():
        print(
            f"{f'loader, {w} workers':<26}{r['samples_per_s']:>12.1f}{r['batch_mb']:>10.1f}"
            f"{r['dense_batch_mb']:>14.1f}"
        )
    print(f"{'model update':<26}{model:>12.1f}   memory {memory_mib:.0f} MiB (model, Adam state, updates)")
    atomic_write_json(args.out, result, sort_keys=True)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
