"""Start-up of CM2-GT training from the ground truth: replaying every train episode against reading the replayed
poses back from ``cm2.data.ground_truth_cache``.

    python benchmarks/bench_replay_cache.py [--data-root DIR] [--scenes 4] [--episodes-per-scene 20]
                                            [--repeats 3] [--out benchmarks/results/replay_cache.json]

``--data-root``: a generated world (``datasets/`` and ``scene_datasets/``, e.g. the large budget's
``~/.cache/cm2-habitat/large/data``); without it a small world is generated first. Rows: the replay alone (what a
training without the cache does at every start; the first start with it adds writing the file) and the later
starts (reading the file back, key included); the poses read back are checked equal to the replayed ones. Prints a table, writes JSON
atomically.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cm2_habitat.data.ground_truth import (
    cached_reference_poses,
    replay_cache_key,
    replay_reference_poses,
    write_replay_cache,
)
from cm2_habitat.registration import compose_config, register_all
from habitat_extensions.utils import atomic_write_json

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import load_average, prepare_world


def gt_config(data: Path, cache: Path | None):
    split = "R2R_VLNCE_v1-3_embedded/{split}/{split}.json.gz"
    overrides = [
        f"habitat.dataset.data_path='{data / 'datasets' / split}'",
        f"habitat.dataset.scenes_dir='{data / 'scene_datasets'}'",
        f"habitat.task.lab_sensors.gt_semantic_map.cache_dir='{data / 'gt_maps'}'",
        f"habitat.task.lab_sensors.gt_occupancy_map.cache_dir='{data / 'gt_maps'}'",
        "cm2.data.split=train",
        "cm2.data.source=ground_truth",
    ]
    if cache is not None:
        overrides.append(f"cm2.data.ground_truth_cache='{cache}'")
    return compose_config("cm2_gt", overrides)


def seconds(fn) -> tuple[float, object]:
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-root", type=Path, default=None)
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--episodes-per-scene", type=int, default=20)
    p.add_argument("--repeats", type=int, default=3, help="cached reads timed")
    p.add_argument(
        "--out", type=Path, default=Path(__file__).resolve().parent / "results" / "replay_cache.json"
    )
    args = p.parse_args()
    register_all()
    with tempfile.TemporaryDirectory(prefix="bench_replay_cache_") as tmp:
        work = Path(tmp)
        data = args.data_root
        if data is None:
            data = prepare_world(work, None, args.scenes, args.episodes_per_scene) / "data"
        data = data.resolve()
        cache = work / "replays"
        replay_s, replayed = seconds(lambda: replay_reference_poses(gt_config(data, None)))
        # The file the first start with the cache writes (at the key's name), written from this replay.
        config = gt_config(data, cache)
        cache_file = cache / f"replay-{replay_cache_key(config)[:24]}.npz"
        write_s, _ = seconds(lambda: write_replay_cache(cache_file, replayed))
        reads = []
        for _ in range(args.repeats):
            read_s, read = seconds(lambda: cached_reference_poses(gt_config(data, cache)))
            reads.append(read_s)
        equal = read.keys == replayed.keys and all(
            np.array_equal(getattr(read, k), getattr(replayed, k))
            for k in ("steps", "map_index", "world_pose", "waypoints", "relative_pose")
        )
        size_mb = cache_file.stat().st_size / 2**20
    result = {
        "machine": platform.processor() or platform.machine(),
        "load": load_average(),
        "data_root": str(args.data_root)
        if args.data_root
        else f"generated: {args.scenes} x {args.episodes_per_scene}",
        "episodes": len(replayed.episodes),
        "samples": len(replayed.keys),
        "replay_s": replay_s,
        "write_s": write_s,
        "cached_read_s": statistics.median(reads),
        "cache_file_mb": size_mb,
        "read_back_equal": bool(equal),
    }
    rows = [
        ("replay (no cache: every start)", replay_s),
        ("first start with the cache: + writing the file", write_s),
        (f"later starts: read back (median of {len(reads)})", result["cached_read_s"]),
    ]
    print(f"{result['episodes']} episodes, {result['samples']:,} samples; cache file {size_mb:.1f} MB")
    print(f"{'start of a CM2-GT training':<48} {'s':>8}")
    for name, s in rows:
        print(f"{name:<48} {s:>8.2f}")
    print(f"speed-up of a later start: {replay_s / max(result['cached_read_s'], 1e-9):.0f}x; equal: {equal}")
    atomic_write_json(args.out, result)
    return 0 if equal else 1


if __name__ == "__main__":
    raise SystemExit(main())
