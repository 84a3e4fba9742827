"""chi_hat per frame: the ``segmented_semantics`` lab sensor (segmenter network, upsampling, softmax, ground
projection, per-cell classes) inside an env worker's loop, today's tree beside a baseline commit's.

    python benchmarks/bench_chi_hat.py [--baseline 0c8b257] [--downsample 2] [--rounds 6] [--steps 300]

This is what a collection or evaluation env worker spends most of its step on (benchmarks/bench_collect.py,
"one env worker's step"), timed alone: each round steps one env (in a fresh process of each tree, one thread,
the trees alternating) along the train reference paths of a small generated world for ``--steps`` steps and
times the sensor in every step. Measured live, not on recorded frames replayed back to back: between two
frames the renderer and the other sensors run, so the sensor's buffers are cold and fresh allocations fault
their pages in, which back-to-back replay hides. The table reports the median ms per frame over all rounds and
the chi_hat maps' agreement with the baseline's (the same frames in both trees). An untrained segmenter of the
default widths stands in for the pretrained one (the same network cost). Writes benchmarks/results/chi_hat.json
(atomically).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench_collect import write_segmenter
from bench_common import ROOT, baseline_tree, load_average, prepare_world, run_child

from habitat_extensions.utils import atomic_write_json


def sensor_config(work: Path, downsample: int) -> Any:
    from cm2_habitat.data.collect import collection_config
    from cm2_habitat.registration import compose_config

    cfg = compose_config(
        "cm2",
        [
            f"cm2.segmenter.checkpoint={work / 'segmenter.pth'}",
            f"cm2.segmenter.input_downsample={downsample}",
            "cm2.segmenter.runs_in=env_workers",
        ],
    )
    return collection_config(cfg)


def time_sensor(work: Path, downsample: int, steps: int, out: Path) -> dict[str, Any]:
    """ms of the sensor in each of the first ``steps`` steps of an env worker's loop along the train
    reference paths (child of either tree, one thread); its maps go to ``out``."""
    import numpy as np
    import torch

    from cm2_habitat.data.ground_truth import load_gt_actions, reference_action
    from cm2_habitat.envs import make_cm2_env

    cfg = sensor_config(work, downsample)
    env = make_cm2_env(cfg)  # one thread, as in a worker
    habitat_env = env.habitat_env
    sensor = habitat_env.task.sensor_suite.sensors["segmented_semantics"]
    get_observation, maps, ms = sensor.get_observation, [], []

    def timed(observations: dict, *args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        result = get_observation(observations, *args, **kwargs)
        ms.append((time.perf_counter() - start) * 1000)
        maps.append(np.array(result))
        return result

    sensor.get_observation = timed
    gt = load_gt_actions(cfg, "train")
    try:
        while len(ms) < steps:
            env.reset()
            episode, t = habitat_env.current_episode, 0
            while not habitat_env.episode_over and len(ms) < steps:
                env.step(reference_action(gt[str(episode.episode_id)], t, 500))
                t += 1
    finally:
        env.close()
    np.save(out, np.stack(maps[:steps]))
    return {"ms": ms[:steps], "torch_threads": torch.get_num_threads()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--baseline", default="0c8b257", help="commit to compare with")
    parser.add_argument("--downsample", type=int, default=2, help="cm2.segmenter.input_downsample")
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--steps", type=int, default=300, help="env steps (frames) per round")
    parser.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "chi_hat.json")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--work", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(time_sensor(args.work, args.downsample, args.steps, args.out)))
        return 0

    import numpy as np

    result: dict[str, Any] = {"load_before": load_average(), "baseline": args.baseline}
    with tempfile.TemporaryDirectory(prefix="cm2_chi_hat_bench_") as tmp:
        work = Path(tmp)
        cwd = prepare_world(work, None, 2, 4)
        write_segmenter(work / "segmenter.pth")
        common = ["--work", str(work), "--downsample", str(args.downsample), "--steps", str(args.steps)]
        trees = {f"baseline {args.baseline}": baseline_tree(args.baseline, work / "baseline"), "today": None}
        ms: dict[str, list[float]] = {name: [] for name in trees}
        for r in range(args.rounds):
            names = list(trees) if r % 2 == 0 else list(reversed(trees))
            for name in names:
                out = work / f"maps-{name.split()[0]}.npy"
                flags = [*common, "--child", "--out", str(out)]
                proc = run_child(__file__, trees[name], cwd, flags, threads=1)
                ms[name] += json.loads(proc.stdout.strip().splitlines()[-1])["ms"]
        baseline_maps = np.load(work / "maps-baseline.npy")
        today_maps = np.load(work / "maps-today.npy")
    result["frames"], result["rounds"] = len(today_maps), args.rounds
    result["ms_per_frame"] = {name: statistics.median(v) for name, v in ms.items()}
    result["frames_with_equal_maps"] = int(
        sum(np.array_equal(a, b) for a, b in zip(baseline_maps, today_maps))
    )
    result["cells_equal"] = float((baseline_maps == today_maps).mean())
    result["load_after"] = load_average()
    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.json, result, sort_keys=True)

    print(
        f"segmented_semantics per 256x256 frame, downsample {args.downsample}, 1 thread (load {result['load_before']})"
    )
    for name, value in result["ms_per_frame"].items():
        print(f"  {name:<24} {value:8.2f} ms")
    print(
        f"  chi_hat equal to the baseline's on {result['frames_with_equal_maps']}/{result['frames']} frames "
        f"({100 * result['cells_equal']:.4f} % of cells)"
    )
    print(f"load average after: {result['load_after']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
