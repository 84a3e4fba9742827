"""Mapping cost per step: ground projection (o_t) + global-map update + egocentric crop, batched.

    python benchmarks/bench_mapping.py [--steps 30] [--repeats 3] [--threads 1] [--out benchmarks/results/mapping.json]

256 x 256 depth (HFOV 90, 1.25 m, a synthetic room: floor and walls at per-env distances), 192 x 192 map of
5 cm, a 768 x 768 global map, for 1 and 8 environments on the CPU (and CUDA when available). Each repeat runs
``steps`` steps on fresh maps and takes the median ms per step of each phase; the table and the JSON report the
median over repeats (robust to a shared machine), per step and per environment, against the target of
``TARGET_MS_PER_ENV`` per environment and step on the CPU. Writes the JSON atomically.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time
from pathlib import Path

import torch

from habitat_extensions.conventions import DEFAULT_MAP
from habitat_extensions.task.mapping import CameraIntrinsics, GlobalMap, GroundProjector

RESULTS = Path(__file__).resolve().parent / "results" / "mapping.json"
TARGET_MS_PER_ENV = 2.0  # issue 5: projection + update + crop per environment and step, CPU, 1 thread
PHASES = ("projection", "update", "crop", "total")


def synthetic_depth(batch: int, size: int = 256, hfov: float = 90.0) -> torch.Tensor:
    """Normalised depth (B, 1, size, size) of a floor and a wall ahead at 1.5 .. 4.5 m (max depth 10 m)."""
    f = (size / 2) / math.tan(math.radians(hfov) / 2)
    v = -(torch.arange(size) + 0.5 - size / 2) / f
    distances = torch.linspace(1.5, 4.5, batch)
    floor = torch.where(v < 0, 1.25 / -v.clamp(max=-1e-6), torch.full_like(v, math.inf))  # (H,)
    depth = torch.minimum(floor[None, :, None], distances[:, None, None]).expand(batch, size, size)
    return (depth.clamp(max=10.0) / 10.0).unsqueeze(1).contiguous()


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run_once(batch: int, device: torch.device, steps: int, warmup: int = 5) -> dict[str, float]:
    """Median ms per step of each phase over ``steps`` steps (after ``warmup``) on fresh maps."""
    camera = CameraIntrinsics(256, 256, 90.0, max_depth=10.0, normalize_depth=True)
    projector = GroundProjector(camera, DEFAULT_MAP, device=device)
    gmap = GlobalMap(batch, size=768, device=device)
    depth = synthetic_depth(batch).to(device)
    times: dict[str, list[float]] = {key: [] for key in PHASES}
    for step in range(warmup + steps):
        # The agent walks forward and turns a little each step, as in an episode.
        pose = torch.tensor([[0.0, -0.25 * step, math.radians(15) * (step % 7)]] * batch, device=device)
        _sync(device)
        t0 = time.perf_counter()
        o_t = projector.project_occupancy(depth)
        _sync(device)
        t1 = time.perf_counter()
        gmap.update(o_t.ids, pose)
        _sync(device)
        t2 = time.perf_counter()
        crop = gmap.egocentric_crop(pose, DEFAULT_MAP.size)
        _ = crop.ids
        _sync(device)
        t3 = time.perf_counter()
        if step >= warmup:
            for key, dt in zip(PHASES, (t1 - t0, t2 - t1, t3 - t2, t3 - t0)):
                times[key].append(dt * 1000.0)
    return {key: statistics.median(values) for key, values in times.items()}


def bench(batch: int, device: torch.device, steps: int, repeats: int) -> dict:
    runs = [run_once(batch, device, steps) for _ in range(repeats)]
    med = {key: statistics.median(run[key] for run in runs) for key in PHASES}
    per_env = med["total"] / batch
    return {
        "device": str(device),
        "num_envs": batch,
        **{f"{key}_ms": round(value, 3) for key, value in med.items()},
        "total_ms_per_env": round(per_env, 3),
        **{f"{key}_ms_per_env": round(med[key] / batch, 3) for key in PHASES[:-1]},
        "target_ms_per_env": TARGET_MS_PER_ENV if device.type == "cpu" else None,
        "pass": bool(per_env <= TARGET_MS_PER_ENV) if device.type == "cpu" else None,
        "repeats": repeats,
        "total_ms_per_env_runs": [round(run["total"] / batch, 3) for run in runs],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument(
        "--repeats", type=int, default=3, help="runs per configuration; the median is reported"
    )
    parser.add_argument(
        "--threads", type=int, default=1, help="torch CPU threads (1: one env worker per core)"
    )
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    rows = [bench(batch, device, args.steps, args.repeats) for device in devices for batch in (1, 8)]
    print(
        f"{'device':8} {'envs':>4} {'project':>9} {'update':>9} {'crop':>9} {'total':>9} {'per env':>9} "
        f"{'target':>7}  result   (ms/step; per env: project / update / crop)"
    )
    for r in rows:
        verdict = "-" if r["pass"] is None else ("PASS" if r["pass"] else "FAIL")
        target = "-" if r["target_ms_per_env"] is None else f"{r['target_ms_per_env']:.2f}"
        print(
            f"{r['device']:8} {r['num_envs']:4d} {r['projection_ms']:9.2f} {r['update_ms']:9.2f} "
            f"{r['crop_ms']:9.2f} {r['total_ms']:9.2f} {r['total_ms_per_env']:9.2f} {target:>7}  {verdict:6}   "
            f"{r['projection_ms_per_env']:.2f} / {r['update_ms_per_env']:.2f} / {r['crop_ms_per_env']:.2f}"
        )
    result = {
        "benchmark": "ground projection + global map update + egocentric crop per step",
        "depth": [256, 256],
        "map": DEFAULT_MAP.size,
        "global_map": 768,
        "steps": args.steps,
        "repeats": args.repeats,
        "target_ms_per_env": TARGET_MS_PER_ENV,
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "cpu": platform.processor() or platform.machine(),
        "cuda_device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "rows": rows,
    }
    from habitat_extensions.utils import atomic_write_bytes

    atomic_write_bytes(args.out, (json.dumps(result, indent=2) + "\n").encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
