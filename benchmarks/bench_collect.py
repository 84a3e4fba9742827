"""CM2 training-data collection speed: samples/s with the RGB segmenter and 2 environments, beside a baseline
commit in the same run, and where the time of one loop iteration goes.

    python benchmarks/bench_collect.py [--baseline 1c1a607] [--downsample 2 1] [--repeats 2]

Each measurement is ``collect_training_data`` of every train episode of a small generated world (``--scenes`` x
``--episodes-per-scene``; or ``--data``) into a fresh store, in a fresh process, today's tree and the baseline's
(``git archive`` first on PYTHONPATH) interleaved. An untrained segmenter of the default widths stands in for
the pretrained one (the same network cost). "samples/s" includes the start (env workers, first reset), "loop"
starts at the first reset. The profile is one more run of today's tree with its parts timed: the main process
(segmenter network, chi_hat projection, occupancy projection + map update, sample arrays, store writes) and how
long it waits for the workers (render, lab sensors, measures). Prints a table and writes
benchmarks/results/collect.json (atomically); the JSON records the load average before and after.
"""

from __future__ import annotations

import argparse
import json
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


def collect_run(work: Path, tag: str, downsample: int, profile: bool) -> dict[str, Any]:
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
            (observations, "segment"): "segmenter network",
            (GroundProjector, "project_labels"): "chi_hat projection",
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--baseline", default="1c1a607", help="commit to compare with ('' for none)")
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
    args = parser.parse_args(argv)
    if args.child:
        tag, downsample = args.child.rsplit(":", 1)
        print(json.dumps(collect_run(args.work, tag, int(downsample), args.profile)))
        return 0

    result: dict[str, Any] = {"load_before": load_average(), "baseline": args.baseline, "envs": 2}
    with tempfile.TemporaryDirectory(prefix="cm2_collect_bench_") as tmp:
        work = Path(tmp)
        cwd = prepare_world(work, args.data, args.scenes, args.episodes_per_scene)
        trees: dict[str, Path | None] = {"today": None}
        if args.baseline:
            trees = {
                f"baseline {args.baseline}": baseline_tree(args.baseline, work / "baseline"),
                "today": None,
            }

        def measure(tree: Path | None, downsample: int, tag: str, profile: bool = False) -> dict:
            child_args = ["--work", str(work), "--child", f"{tag}:{downsample}"] + ["--profile"] * profile
            proc = run_child(__file__, tree, cwd, child_args)
            return json.loads(proc.stdout.strip().splitlines()[-1])

        rates: dict[str, dict[str, list[dict]]] = {}
        for downsample in args.downsample:
            runs: dict[str, list[dict]] = {name: [] for name in trees}
            for r in range(args.repeats):
                for name, tree in trees.items():  # interleaved: baseline, today, baseline, today, ...
                    runs[name].append(measure(tree, downsample, f"{name.split()[0]}-{downsample}-{r}"))
            rates[f"downsample {downsample}"] = runs
        result["rates"] = medians(rates, ("samples_per_s", "loop_samples_per_s"))
        result["profile"] = {
            f"downsample {d}": measure(None, d, f"profile-{d}", profile=True) for d in args.downsample
        }
    result["load_after"] = load_average()
    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.json, result, sort_keys=True)

    print(f"CM2 collection with the segmenter, 2 envs (load {result['load_before']})")
    print(f"  {'segmenter input':<16} {'code':<22} {'samples/s':>10} {'loop':>8}  samples")
    for key, by_tree in result["rates"].items():
        for name, m in by_tree.items():
            print(
                f"  {key:<16} {name:<22} {m['median_samples_per_s']:>10.1f} "
                f"{m['median_loop_samples_per_s']:>8.1f}  {m['runs'][0]['samples']}"
            )
    for key, prof in result["profile"].items():
        print(f"\none loop iteration (2 envs), today, {key}: ms ({prof['iterations']} iterations)")
        for name, ms in prof["ms_per_iteration"].items():
            print(f"  {name:<36} {ms:8.2f}")
    print(f"load average after: {result['load_after']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
