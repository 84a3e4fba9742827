"""Benchmark the dataset generator: episodes/s with 1 and 2 worker processes, instruction and path statistics.

    python benchmarks/bench_dataset.py [--scenes 6] [--episodes-per-scene 30] [--workers 1 2]
                                       [--out benchmarks/results/dataset.json]

Each run builds a fresh dataset in a temporary folder (houses, paths, follower ground truth, instructions,
split files) and times the whole ``generate`` call, start-up of worker processes included.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

from habitat_extensions.embedded.datasets.generate import GenerationParams, generate
from habitat_extensions.io import write_json


def run_once(params: GenerationParams, workers: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_dataset_") as tmp:
        t0 = time.perf_counter()
        manifest = generate(Path(tmp), params, workers=workers, progress=False)
        wall = time.perf_counter() - t0
    stats = manifest["statistics"]
    episodes = sum(stats["episodes"].values())
    return {
        "workers": workers,
        "wall_s": wall,
        "episodes": episodes,
        "trajectories": stats["trajectories"],
        "episodes_per_s": episodes / wall,
        "scenes_per_s": params.scenes / wall,
        "statistics": stats,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenes", type=int, default=6)
    p.add_argument("--episodes-per-scene", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "dataset.json"))
    args = p.parse_args()
    params = GenerationParams(scenes=args.scenes, episodes_per_scene=args.episodes_per_scene, seed=args.seed)
    runs = [run_once(params, w) for w in args.workers]
    s = runs[0]["statistics"]
    print(f"dataset generation: {params.scenes} scenes x {params.episodes_per_scene} episodes/scene")
    print(f"{'workers':>8} {'wall s':>8} {'episodes':>9} {'episodes/s':>11} {'scenes/s':>9}")
    for r in runs:
        print(
            f"{r['workers']:>8} {r['wall_s']:>8.2f} {r['episodes']:>9} {r['episodes_per_s']:>11.1f} "
            f"{r['scenes_per_s']:>9.2f}"
        )
    print(
        f"instruction words {s['instruction_words_mean']:.1f} +- {s['instruction_words_std']:.1f}; "
        f"geodesic mean {s['geodesic_m_mean']:.2f} m; follower steps mean {s['follower_steps_mean']:.1f} "
        f"(max {s['follower_steps_max']}); vocab {s['vocab_size']}"
    )
    print(f"geodesic histogram (m): {s['geodesic_m_histogram']}")
    print(f"reference nodes: {s['reference_nodes_histogram']}; rejections: {s['rejections']}")
    result = {
        "benchmark": "dataset_generation",
        "params": params.to_dict(),
        "machine": {
            "cpus": os.cpu_count(),
            "python": sys.version.split()[0],
            "platform": platform.platform(),
        },
        "note": "wall time of generate() on a shared machine; includes worker start-up",
        "runs": [{k: v for k, v in r.items() if k != "statistics"} for r in runs],
        "statistics": s,
    }
    write_json(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
