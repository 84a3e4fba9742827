"""CM2 training-data collection speed: samples/s with the RGB segmenter and 2 environments, beside a baseline
commit in the same run, and where the time of one loop iteration goes.

    python benchmarks/bench_collect.py [--baseline 4f1fc7e] [--runs-in env_workers main] [--downsample 2 1]
                                       [--repeats 2]

Each measurement is ``collect_training_data`` of every train episode of a small generated world (``--scenes`` x
``--episodes-per-scene``; or ``--data``) into a fresh store, in a fresh process, the baseline's tree (``git
archive`` first on PYTHONPATH) and today's with each ``cm2.segmenter.runs_in`` (the segmenter in the env
workers or in the main process) interleaved. An untrained segmenter of the default widths stands in for the
pretrained one (the same network cost). "samples/s" includes the start (env workers, first reset), "loop"
starts at the first reset. The profile is one more run of today's tree per runs_in with the main process's
parts timed (segmenter network, chi_hat projection, occupancy projection + map update, sample arrays, store
writes) and how long it waits for the workers (render, lab sensors and measures, and there the segmenter when
they run it); and one env worker's step split into its parts (render, each lab sensor, measures), run in one
process on one thread, for the baseline's tree and today's, interleaved (median of the repeats). Prints a table and writes
benchmarks/results/collect.json (atomically); the JSON records the load average before and after.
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

from bench_common import ROOT, Timers, baseline_tree, load_average, medians, prepare_world, run_child

from habitat_extensions.utils import atomic_write_json

SEGMENTER_WIDTHS = [16, 32, 64, 128]  # cm2.segmenter.widths' default


def write_segmenter(path: Path) -> None:
    import torch

    from cm2_habitat.checkpoints import atomic_torch_save
    from cm2_habitat.models import RGBSegmentationUNet

    torch.manual_seed(0)
    net = RGBSegmentationUNet(use_depth=False, widths=tuple(SEGMENTER_WIDTHS))
    state = {"state_dict": net.state_dict(), "use_depth": False, "widths": SEGMENTER_WIDTHS}
    atomic_torch_save(state, path)


def collect_run(work: Path, tag: str, downsample: int, profile: bool, runs_in: str) -> dict[str, Any]:
    """One collection in this process (the child): rates, and with ``profile`` the per-iteration parts."""
    import torch
    from habitat import VectorEnv

    import cm2_habitat.data.collect as collect
    import cm2_habitat.observations as observations
    from cm2_habitat.registration import compose_config
    from habitat_extensions.task.mapping import GlobalMap, GroundProjector

    segmenter = work / f"segmenter-{tag}.pth"
    write_segmenter(segmenter)
    cfg = compose_config(
        "cm2",
        [
            f"cm2.data.store_path={work / 'stores' / tag}",
            f"cm2.segmenter.checkpoint={segmenter}",
            f"cm2.segmenter.input_downsample={downsample}",
            "habitat_baselines.num_environments=2",
            *([f"cm2.segmenter.runs_in={runs_in}"] if runs_in else []),  # a baseline may predate the key
        ],
    )
    timers, loop_start = Timers(), []
    begin = collect.SampleCollector.begin

    def timed_begin(self: Any, envs: Any) -> None:  # called once the env workers are up
        loop_start.append(time.perf_counter())
        begin(self, envs)

    collect.SampleCollector.begin = timed_begin
    if profile:
        parts = {
            (observations, "segment_logits"): "segmenter network + upsampling",
            (GroundProjector, "project_labels"): "chi_hat projection (softmax + histogram)",
            (GroundProjector, "points"): "occupancy projection + map update",
            (GroundProjector, "occupancy_from_points"): "occupancy projection + map update",
            (GlobalMap, "update"): "occupancy projection + map update",
            (GlobalMap, "egocentric_crop"): "occupancy projection + map update",
            (collect.SampleCollector, "_sample"): "sample arrays",
            (collect.SampleCollector, "flush"): "store writes",
            (VectorEnv, "wait_step"): "waiting for the workers",
            (observations.ObservationMapper, "step"): "mapping step",
        }
        for (owner, attr), name in parts.items():
            timers.patch(owner, attr, name)
    start = time.perf_counter()
    stats = collect.collect_training_data(cfg)
    end = time.perf_counter()
    samples = int(stats["collected_samples"])
    out: dict[str, Any] = {
        "samples": samples,
        "episodes": int(stats["episodes"]),
        "samples_per_s": samples / (end - start),
        "loop_samples_per_s": samples / (end - loop_start[0]),
        "torch_threads": torch.get_num_threads(),
    }
    if profile:
        iterations = len(timers.ms["mapping step"])
        out["iterations"] = iterations
        out["ms_per_iteration"] = {
            name: timers.per_step(name, iterations) for name in sorted(set(parts.values()))
        }
    return out


def worker_profile(work: Path, downsample: int, episodes: int = 6) -> dict[str, Any]:
    """One env worker's step (what a worker does per sample when the segmenter runs there), in this process
    on one thread: the simulator (render), each lab sensor, the measures, replaying the reference actions."""
    import torch

    from cm2_habitat.data.collect import collection_config
    from cm2_habitat.data.ground_truth import load_gt_actions, reference_action
    from cm2_habitat.envs import make_cm2_env
    from cm2_habitat.registration import compose_config

    segmenter = work / "segmenter-worker.pth"
    write_segmenter(segmenter)
    cfg = compose_config(
        "cm2",
        [
            f"cm2.segmenter.checkpoint={segmenter}",
            f"cm2.segmenter.input_downsample={downsample}",
            "cm2.segmenter.runs_in=env_workers",
        ],
    )
    env = make_cm2_env(collection_config(cfg))  # one thread, as in a worker
    timers, habitat_env = Timers(), env.habitat_env
    habitat_env.sim.step = timers.wrap("simulator step + render", habitat_env.sim.step)
    for key, sensor in habitat_env.task.sensor_suite.sensors.items():
        sensor.get_observation = timers.wrap(f"lab sensor {key}", sensor.get_observation)
    measures = habitat_env.task.measurements
    measures.update_measures = timers.wrap("measures", measures.update_measures)
    step = timers.wrap("worker step (total)", env.step)
    gt = load_gt_actions(cfg, "train")
    try:
        for _ in range(episodes):
            env.reset()
            episode, t = habitat_env.current_episode, 0
            while not habitat_env.episode_over:
                step(reference_action(gt[str(episode.episode_id)], t, 500))
                t += 1
    finally:
        env.close()
    steps = len(timers.ms["worker step (total)"])
    return {
        "steps": steps,
        "torch_threads": torch.get_num_threads(),
        "ms_per_step": {name: timers.per_step(name, steps) for name in sorted(timers.ms)},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--baseline", default="4f1fc7e", help="commit to compare with ('' for none)")
    parser.add_argument(
        "--runs-in", nargs="+", default=["env_workers", "main"], help="today's cm2.segmenter.runs_in values"
    )
    parser.add_argument(
        "--downsample", type=int, nargs="+", default=[2], help="cm2.segmenter.input_downsample"
    )
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--episodes-per-scene", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--data", type=Path, default=None, help="folder with datasets/ and scene_datasets/")
    parser.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "collect.json")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--work", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--profile", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--worker-profile", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        tag, downsample, runs_in = args.child.rsplit(":", 2)
        if args.worker_profile:
            print(json.dumps(worker_profile(args.work, int(downsample))))
        else:
            print(json.dumps(collect_run(args.work, tag, int(downsample), args.profile, runs_in)))
        return 0

    result: dict[str, Any] = {"load_before": load_average(), "baseline": args.baseline, "envs": 2}
    with tempfile.TemporaryDirectory(prefix="cm2_collect_bench_") as tmp:
        work = Path(tmp)
        cwd = prepare_world(work, args.data, args.scenes, args.episodes_per_scene)
        # name -> (source tree, cm2.segmenter.runs_in); None: today's tree; "": the baseline's own setting.
        trees: dict[str, tuple[Path | None, str]] = {}
        if args.baseline:
            trees[f"baseline {args.baseline}"] = (baseline_tree(args.baseline, work / "baseline"), "")
        trees.update({f"today, {r}": (None, r) for r in args.runs_in})

        def measure(name: str, downsample: int, tag: str, *flags: str) -> dict:
            tree, runs_in = trees[name] if name else (None, "env_workers")
            child = f"{tag}:{downsample}:{runs_in}"
            proc = run_child(__file__, tree, cwd, ["--work", str(work), "--child", child, *flags])
            return json.loads(proc.stdout.strip().splitlines()[-1])

        rates: dict[str, dict[str, list[dict]]] = {}
        for downsample in args.downsample:
            runs: dict[str, list[dict]] = {name: [] for name in trees}
            for r in range(args.repeats):
                for k, name in enumerate(trees):  # interleaved: baseline, today, baseline, today, ...
                    runs[name].append(measure(name, downsample, f"run{k}-{downsample}-{r}"))
            rates[f"downsample {downsample}"] = runs
        result["rates"] = medians(rates, ("samples_per_s", "loop_samples_per_s"))
        result["profile"] = {
            f"downsample {d}, {name}": measure(name, d, f"profile{k}-{d}", "--profile")
            for d in args.downsample
            for k, name in enumerate(trees)
            if trees[name][0] is None
        }
        # One worker's step per tree whose workers segment (the baseline's and today's), interleaved.
        worker_trees = [name for name in trees if trees[name][1] in ("", "env_workers")]
        result["worker_profile"] = {}
        for d in args.downsample:
            profiles: dict[str, list[dict]] = {name: [] for name in worker_trees}
            for r in range(args.repeats):
                for k, name in enumerate(worker_trees):
                    profiles[name].append(measure(name, d, f"worker{k}-{d}-{r}", "--worker-profile"))
            result["worker_profile"][f"downsample {d}"] = {
                name: {
                    "steps": runs[0]["steps"],
                    "ms_per_step": {
                        part: statistics.median(run["ms_per_step"][part] for run in runs)
                        for part in runs[0]["ms_per_step"]
                    },
                    "runs": runs,
                }
                for name, runs in profiles.items()
            }
    result["load_after"] = load_average()
    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.json, result, sort_keys=True)

    print(f"CM2 collection with the segmenter, 2 envs (load {result['load_before']})")
    print(f"  {'segmenter input':<16} {'code, segmenter in':<22} {'samples/s':>10} {'loop':>8}  samples")
    for key, by_tree in result["rates"].items():
        for name, m in by_tree.items():
            print(
                f"  {key:<16} {name:<22} {m['median_samples_per_s']:>10.1f} "
                f"{m['median_loop_samples_per_s']:>8.1f}  {m['runs'][0]['samples']}"
            )
    for key, prof in result["profile"].items():
        print(f"\none loop iteration (2 envs), {key}: main-process ms ({prof['iterations']} iterations)")
        for name, ms in prof["ms_per_iteration"].items():
            print(f"  {name:<36} {ms:8.2f}")
    for key, by_tree in result["worker_profile"].items():
        names = list(by_tree)
        steps = by_tree[names[-1]]["steps"]
        print(f"\none env worker's step, segmenter in the worker, {key}: median ms ({steps} steps, 1 thread)")
        print(f"  {'':<36}" + "".join(f" {name:>22}" for name in names))
        today = by_tree[names[-1]]["ms_per_step"]
        for part in sorted(today, key=lambda p: -today[p]):
            cells = "".join(f" {by_tree[n]['ms_per_step'].get(part, float('nan')):>22.2f}" for n in names)
            print(f"  {part:<36}{cells}")
    print(f"load average after: {result['load_after']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
