"""Evaluation speed: steps/s end to end for CM2-GT and CM2 (default model sizes, untrained weights) beside the
same measurement of a baseline commit in the same run, and a profile of one evaluation step split into its parts.

    python benchmarks/bench_eval_profile.py [--baseline a3ac889] [--episodes 4] [--steps 50] [--repeats 1]
        [--processes 1 2] [--set cm2.segmenter.input_downsample=2 ...]

Steps/s: ``evaluate_checkpoint`` on ``--episodes`` train episodes capped at ``--steps`` steps with the config's
2 environments, run in a fresh process per measurement, today's tree and the baseline (``git archive`` of
``--baseline`` first on PYTHONPATH) interleaved; today's tree also as ``--processes`` local ranks
(``cm2.eval.processes``: 2 ranks of 1 env each). "loop" excludes the start (model build, env workers; from the
first act of any rank). The
profile runs one environment in this process (simulator render, lab sensors, measures; the VectorEnv transport is
a 1-env VectorEnv's step minus the in-process step) and times every part of ``CM2Policy.act`` by wrapping it.
On a CPU-only machine CM2's segmenter runs in the env worker (``cm2.segmenter.runs_in=auto``): its time is then
in "lab sensors", and the main process's "segmenter" rows read 0.
Prints tables, writes benchmarks/results/eval_profile.json (atomically). The machine is shared: the JSON records
the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from bench_common import ROOT, Timers, baseline_tree, load_average, medians, prepare_world, run_child
from habitat.config import read_write
from habitat_baselines.common.tensorboard_utils import TensorboardWriter
from omegaconf import OmegaConf

import cm2_habitat.evaluation as evaluation
import cm2_habitat.observations as observations_module
import cm2_habitat.policy as policy_module
from cm2_habitat.checkpoints import atomic_torch_save, text_encoder_record, trainable_state_dict
from cm2_habitat.configs import geometry_record, model_config
from cm2_habitat.envs import make_cm2_env
from cm2_habitat.models import CM2, RGBSegmentationUNet
from cm2_habitat.observations import INSTRUCTION
from cm2_habitat.policy import CM2Policy
from cm2_habitat.registration import compose_config
from habitat_extensions.utils import atomic_write_json

VARIANTS = ("cm2_gt", "cm2")


def write_checkpoints(work: Path) -> None:
    """Untrained default-size checkpoints of both variants (seeded) and an untrained segmenter, in the checkpoint
    layout of the tree that runs this (today's or the baseline's)."""
    for variant in VARIANTS:
        torch.manual_seed(0)
        cfg = compose_config(variant, [])
        model = CM2(model_config(cfg.cm2))
        checkpoint = {
            "state_dict": trainable_state_dict(model),
            "text_encoder": text_encoder_record(model),
            "geometry": geometry_record(model.config.geometry),
            "config": OmegaConf.to_container(cfg, resolve=False),
            "extra_state": {"update": 0, "samples_seen": 0, "checkpoint_id": 0},
        }
        (work / variant).mkdir(parents=True, exist_ok=True)
        atomic_torch_save(checkpoint, work / variant / "ckpt.0.pth")
    seg = RGBSegmentationUNet(use_depth=False, widths=(16, 32, 64, 128))
    atomic_torch_save(
        {"state_dict": seg.state_dict(), "use_depth": False, "widths": [16, 32, 64, 128]},
        work / "segmenter.pth",
    )


EXTRA_OVERRIDES: list[str] = []  # --set: e.g. the large budget's cm2.segmenter.input_downsample=2


def overrides(variant: str, ckpts: Path, out: Path, episodes: int, steps: int) -> list[str]:
    # CM2-GT: GT projected semantics, as the experiments ran it before (the baseline's CM2-GT policy fails
    # without a chi_hat source; today's ignores it).
    gt = ["cm2.segmenter.use_gt_semantics=True"] if variant == "cm2_gt" else []
    return [
        *gt,
        f"cm2.eval.output_dir={out}",
        f"habitat_baselines.tensorboard_dir={out / 'tb'}",
        f"habitat.environment.max_episode_steps={steps}",
        f"habitat_baselines.test_episode_count={episodes}",
        f"cm2.segmenter.checkpoint={ckpts / 'segmenter.pth'}",
        "habitat_baselines.eval.split=train",
        *EXTRA_OVERRIDES,
    ]


def _first_act_recorded(record: Path) -> None:
    """Patch PolicyAgent.act to write the wall-clock time of this process's first act to ``record``."""
    act = evaluation.PolicyAgent.act

    def timed_act(self, *args, **kwargs):
        if not record.exists():
            record.write_text(repr(time.time()))
        return act(self, *args, **kwargs)

    evaluation.PolicyAgent.act = timed_act


def _timed_rank(config: Any) -> None:
    """One local rank of a ``--processes`` > 1 measurement (a spawned process)."""
    from cm2_habitat.registration import register_all

    register_all()
    rank = int(os.environ["RANK"])
    _first_act_recorded(Path(config.cm2.eval.output_dir) / f"first_act.rank{rank}")
    evaluation.evaluate_checkpoints(config, torch.device("cpu"))


def eval_run(
    variant: str, work: Path, ckpts: Path, out: Path, episodes: int, steps: int, processes: int = 1
) -> dict:
    """One evaluation in this process (run by the child processes), or with ``processes`` > 1 in that many
    local ranks (today's tree only): wall time with and without the start (the first act of any rank)."""
    out.mkdir(parents=True, exist_ok=True)
    ckpt = ckpts / variant / "ckpt.0.pth"
    cfg = compose_config(variant, overrides(variant, ckpts, out, episodes, steps))
    t0 = time.time()
    if processes > 1:
        from cm2_habitat.local_ranks import run_local_ranks

        with read_write(cfg):
            cfg.habitat_baselines.eval_ckpt_path_dir = str(ckpt)
        run_local_ranks(_timed_rank, cfg, processes)
        stats = json.loads((out / "stats_ckpt0_train.json").read_text())
    else:
        _first_act_recorded(out / "first_act.rank0")
        stats = evaluation.evaluate_checkpoint(cfg, str(ckpt), TensorboardWriter(""), torch.device("cpu"))
    end = time.time()
    first = min(float(p.read_text()) for p in out.glob("first_act.rank*"))
    n = stats["steps"] * stats["num_episodes"]
    metrics = {k: stats[k] for k in ("TL", "NE", "nDTW", "PCW", "steps", "num_episodes")}
    return {
        "steps": n,
        "processes": processes,
        "steps_per_s": n / (end - t0),
        "loop_steps_per_s": n / (end - first),
        "metrics": metrics,
    }


def child(
    tree: Path | None, work: Path, *args: str, threads: int | None = None
) -> subprocess.CompletedProcess:
    """This script in a fresh process (:func:`bench_common.run_child`) with ``--work``."""
    return run_child(__file__, tree, work / "cwd", ["--work", str(work), *args], threads)


def measure(
    variant: str,
    tree: Path | None,
    work: Path,
    episodes: int,
    steps: int,
    tag: str,
    threads: int | None,
    processes: int = 1,
) -> dict:
    """:func:`eval_run` in a fresh process of ``tree``, with that tree's checkpoints; ``threads``: the main
    process's torch threads (OMP_NUM_THREADS), None for the code's own choice; ``processes``: local ranks."""
    ckpts = work / ("ckpt-today" if tree is None else "ckpt-baseline")
    out = work / "eval" / tag
    args = ["--child", variant, "--ckpts", str(ckpts), "--out", str(out), "--processes", str(processes)]
    args += [f"--set={value}" for value in EXTRA_OVERRIDES]
    proc = child(tree, work, *args, "--episodes", str(episodes), "--steps", str(steps), threads=threads)
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ---- the profile of one step -----------------------------------------------------------------------------------
def _batch(obs: dict) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(np.asarray(v))[None] for k, v in obs.items()}


def profile_step(variant: str, work: Path, steps: int) -> dict:
    """Per-step ms of every part of one evaluation step (1 environment, this process)."""
    config = compose_config(
        variant, overrides(variant, work / "ckpt-today", work / "eval" / "profile", 1, 10_000)
    )
    cfg = evaluation.eval_config(config, "train", policy_only=True)
    env = make_cm2_env(cfg)
    torch.set_num_threads(1)  # as in evaluation with 2 env workers on 2 cores (envs.leave_cores_to_workers)
    policy = CM2Policy.from_config(config, device="cpu", num_envs=1)
    policy.load_checkpoint(str(work / "ckpt-today" / variant / "ckpt.0.pth"))
    timers = Timers()
    habitat_env = env.habitat_env
    sim, task = habitat_env.sim, habitat_env.task
    sim.get_sensor_observations = timers.wrap("simulator render", sim.get_sensor_observations)
    task.sensor_suite.get_observations = timers.wrap("lab sensors", task.sensor_suite.get_observations)
    task.measurements.update_measures = timers.wrap("measures", task.measurements.update_measures)
    mapper = policy.mapper
    mapper.projector.points = timers.wrap("projection + map update", mapper.projector.points)
    mapper.projector.occupancy_from_points = timers.wrap(
        "projection + map update", mapper.projector.occupancy_from_points
    )
    mapper.global_map.update = timers.wrap("projection + map update", mapper.global_map.update)
    mapper.global_map.egocentric_crop = timers.wrap(
        "projection + map update", mapper.global_map.egocentric_crop
    )
    mapper.projector.project_labels = timers.wrap(
        "segmenter (softmax + chi_hat projection)", mapper.projector.project_labels
    )
    patched = {
        (observations_module, "segment_logits"): "segmenter (network + upsampling)",
        (policy_module, "model_inputs"): "model inputs (one-hot, start heatmap)",
        (policy_module, "decode_waypoints"): "decoding",
    }
    originals = {key: getattr(*key) for key in patched}
    for (module, attr), name in patched.items():
        setattr(module, attr, timers.wrap(name, originals[(module, attr)]))
    policy.model.forward = timers.wrap("model", policy.model.forward)
    policy._encode = timers.wrap("instruction encoder (per episode)", policy._encode)
    planner = policy.controller.planner
    planner.act_on_path = timers.wrap("planner", planner.act_on_path)
    policy.controller.act = timers.wrap("controller (incl. planner)", policy.controller.act)
    act = timers.wrap("policy.act", policy.act)
    step = timers.wrap("env.step", env.step)
    obs, first, pickled, n = env.reset(), True, [], 0
    try:
        for t in range(steps + 5):
            if t == 5:  # warm-up done
                timers.ms.clear()
            out = act(_batch(obs), masks=torch.tensor([[not first]]))
            action = int(out.actions[0]) or 1  # STOP -> forward: keep stepping one long episode
            result = step(
                {"action": action, "action_args": {"predicted_waypoints": np.zeros((10, 3), np.float32)}}
            )
            start = time.perf_counter()
            blob = pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL)
            pickle.loads(blob)
            if t >= 5:
                pickled.append(((time.perf_counter() - start) * 1000, len(blob)))
                n += 1
            obs, first = result[0], bool(result[2])
            if first:
                obs = env.reset()
    finally:
        for key, fn in originals.items():
            setattr(*key, fn)
        env.close()
    parts = {
        name: timers.per_step(name, n)
        for name in (
            "simulator render",
            "lab sensors",
            "measures",
            "projection + map update",
            "segmenter (network + upsampling)",
            "segmenter (softmax + chi_hat projection)",
            "model inputs (one-hot, start heatmap)",
            "model",
            "decoding",
            "planner",
            "instruction encoder (per episode)",
        )
    }
    parts["controller (without planner)"] = (
        timers.per_step("controller (incl. planner)", n) - parts["planner"]
    )
    parts["transport (pickle round trip)"] = statistics.mean(ms for ms, _ in pickled)
    parts["env.step (total, worker side)"] = timers.per_step("env.step", n)
    parts["policy.act (total, main process)"] = timers.per_step("policy.act", n)
    return {
        "steps": n,
        "ms_per_step": parts,
        "observation_bytes": int(statistics.mean(b for _, b in pickled)),
        "instruction_tokens_shape": list(np.asarray(obs[INSTRUCTION]).shape),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--baseline", default="a3ac889", help="commit to compare with ('' for none)")
    parser.add_argument("--variant", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--profile-steps", type=int, default=40)
    parser.add_argument(
        "--main-threads",
        type=int,
        nargs="+",
        default=None,
        help="also measure with these main-process thread counts (default: the evaluation's own choice)",
    )
    parser.add_argument(
        "--processes",
        type=int,
        nargs="+",
        default=[1, 2],
        help="today's tree with these numbers of local ranks (cm2.eval.processes; the baseline runs 1)",
    )
    parser.add_argument("--data", type=Path, default=None, help="folder with datasets/ and scene_datasets/")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a config override for every measurement (repeatable), e.g. cm2.segmenter.input_downsample=2",
    )
    parser.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "eval_profile.json")
    parser.add_argument("--child", choices=VARIANTS, help=argparse.SUPPRESS)
    parser.add_argument("--work", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--ckpts", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--write-checkpoints", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    EXTRA_OVERRIDES.extend(args.set)
    if args.write_checkpoints:
        write_checkpoints(args.write_checkpoints)
        return 0
    if args.child:
        run = eval_run(
            args.child, args.work, args.ckpts, args.out, args.episodes, args.steps, args.processes[0]
        )
        print(json.dumps(run))
        return 0

    result: dict[str, Any] = {
        "overrides": list(EXTRA_OVERRIDES),
        "cpu_count": os.cpu_count(),
        "load_before": load_average(),
        "baseline": args.baseline,
    }
    with tempfile.TemporaryDirectory(prefix="cm2_eval_bench_") as tmp:
        work = Path(tmp)
        prepare_world(work, args.data, 6, 4)
        os.chdir(work / "cwd")
        trees: dict[str, Path | None] = {"today": None}
        if args.baseline:
            base = baseline_tree(args.baseline, work / "baseline")
            trees = {f"baseline {args.baseline}": base, "today": None}
        for tree in trees.values():
            child(
                tree,
                work,
                "--write-checkpoints",
                str(work / ("ckpt-today" if tree is None else "ckpt-baseline")),
            )
        runs: dict[str, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
        for r in range(args.repeats):
            for variant in args.variant:
                for name, tree in trees.items():  # interleaved: baseline, today, baseline, today, ...
                    for threads in args.main_threads or [None]:
                        for processes in [1] if tree is not None else args.processes:
                            row = (
                                name if threads is None else f"{name}, {threads} thread{'s' * (threads > 1)}"
                            )
                            if processes > 1:
                                row += f", {processes} processes"
                            tag = f"{variant}-{name.split()[0]}-{threads}-{processes}-{r}"
                            runs[variant][row].append(
                                measure(
                                    variant, tree, work, args.episodes, args.steps, tag, threads, processes
                                )
                            )
        result["steps_per_s"] = medians(runs, ("steps_per_s", "loop_steps_per_s"))
        result["profile"] = {v: profile_step(v, work, args.profile_steps) for v in args.variant}
    result["load_after"] = load_average()
    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.json, result, sort_keys=True)

    print(
        f"evaluation steps/s ({args.episodes} episodes x {args.steps} steps, 2 envs; load {result['load_before']})"
    )
    print(f"{'variant':<8} {'code':<22} {'steps/s':>8} {'loop':>8}  TL / NE / nDTW")
    for variant, by_tree in result["steps_per_s"].items():
        for name, m in by_tree.items():
            met = m["runs"][0]["metrics"]
            print(
                f"{variant:<8} {name:<28} {m['median_steps_per_s']:>8.2f} {m['median_loop_steps_per_s']:>8.2f}  "
                f"{met['TL']:.4f} / {met['NE']:.4f} / {met['nDTW']:.4f}"
            )
    for variant, prof in result["profile"].items():
        print(
            f"\none evaluation step, {variant} (1 env, 1 thread, ms per step; {prof['observation_bytes']} B shipped)"
        )
        for name, ms in prof["ms_per_step"].items():
            print(f"  {name:<40} {ms:8.2f}")
    print(f"load average after: {result['load_after']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
