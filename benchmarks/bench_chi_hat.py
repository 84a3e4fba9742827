"""chi_hat per frame: the ``segmented_semantics`` lab sensor (segmenter network, upsampling, softmax, ground
projection, per-cell classes) on the same recorded frames, today's tree beside a baseline commit's.

    python benchmarks/bench_chi_hat.py [--baseline 0c8b257] [--downsample 2] [--rounds 6] [--frames 60]

This is what a collection or evaluation env worker spends most of its step on (benchmarks/bench_collect.py,
"one env worker's step"), measured without the rest of the step: the first ``--frames`` 256 x 256 RGB-D
observations along the reference paths of a small generated world are recorded once, then each round runs the
sensor on all of them in a fresh process of each tree, the trees alternating (``--rounds`` rounds, one thread).
The table reports the median ms per frame over all rounds and the chi_hat maps' agreement with the baseline's.
An untrained segmenter of the default widths stands in for the pretrained one (the same network cost). Writes
benchmarks/results/chi_hat.json (atomically).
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


def record_frames(work: Path, downsample: int, frames: int) -> None:
    """The RGB-D observations the sensor reads, along the train reference paths (child of today's tree)."""
    import numpy as np

    from cm2_habitat.data.ground_truth import load_gt_actions, reference_action
    from cm2_habitat.envs import make_cm2_env

    cfg = sensor_config(work, downsample)
    env = make_cm2_env(cfg)
    habitat_env, recorded = env.habitat_env, []
    sensor = habitat_env.task.sensor_suite.sensors["segmented_semantics"]
    get_observation = sensor.get_observation

    def keep(observations: dict, *args: Any, **kwargs: Any) -> Any:
        recorded.append({k: np.array(observations[k]) for k in ("rgb", "depth")})
        return get_observation(observations, *args, **kwargs)

    sensor.get_observation = keep
    gt = load_gt_actions(cfg, "train")
    try:
        while len(recorded) < frames:
            env.reset()
            episode, t = habitat_env.current_episode, 0
            while not habitat_env.episode_over and len(recorded) < frames:
                env.step(reference_action(gt[str(episode.episode_id)], t, 500))
                t += 1
    finally:
        env.close()
    np.savez(
        work / "frames.npz", **{f"{k}_{i}": v for i, frame in enumerate(recorded) for k, v in frame.items()}
    )


def time_sensor(work: Path, downsample: int, out: Path) -> dict[str, Any]:
    """ms per frame of the sensor on the recorded frames (child of either tree); its maps go to ``out``."""
    import numpy as np
    import torch

    from cm2_habitat.envs import make_cm2_env

    torch.set_num_threads(1)
    env = make_cm2_env(sensor_config(work, downsample))
    sensor = env.habitat_env.task.sensor_suite.sensors["segmented_semantics"]
    data = np.load(work / "frames.npz")
    frames = [{k: data[f"{k}_{i}"] for k in ("rgb", "depth")} for i in range(len(data.files) // 2)]
    maps, ms = [], []
    try:
        sensor.get_observation(frames[0])  # warm-up
        for frame in frames:
            start = time.perf_counter()
            maps.append(sensor.get_observation(frame))
            ms.append((time.perf_counter() - start) * 1000)
    finally:
        env.close()
    np.save(out, np.stack(maps))
    return {"ms": ms, "torch_threads": torch.get_num_threads()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--baseline", default="0c8b257", help="commit to compare with")
    parser.add_argument("--downsample", type=int, default=2, help="cm2.segmenter.input_downsample")
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "chi_hat.json")
    parser.add_argument("--child", choices=("record", "time"), help=argparse.SUPPRESS)
    parser.add_argument("--work", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child == "record":
        record_frames(args.work, args.downsample, args.frames)
        return 0
    if args.child == "time":
        print(json.dumps(time_sensor(args.work, args.downsample, args.out)))
        return 0

    import numpy as np

    result: dict[str, Any] = {"load_before": load_average(), "baseline": args.baseline}
    with tempfile.TemporaryDirectory(prefix="cm2_chi_hat_bench_") as tmp:
        work = Path(tmp)
        cwd = prepare_world(work, None, 2, 4)
        write_segmenter(work / "segmenter.pth")
        common = ["--work", str(work), "--downsample", str(args.downsample)]
        run_child(
            __file__, None, cwd, [*common, "--child", "record", "--frames", str(args.frames)], threads=1
        )
        trees = {f"baseline {args.baseline}": baseline_tree(args.baseline, work / "baseline"), "today": None}
        ms: dict[str, list[float]] = {name: [] for name in trees}
        for r in range(args.rounds):
            names = list(trees) if r % 2 == 0 else list(reversed(trees))
            for name in names:
                out = work / f"maps-{name.split()[0]}.npy"
                flags = [*common, "--child", "time", "--out", str(out)]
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
