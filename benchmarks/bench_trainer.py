"""Benchmark of the CM2 pipeline: samples/s collected, samples/s trained (CPU; CUDA when available),
evaluation steps/s end to end with the full model, bytes per stored sample.

    python benchmarks/bench_trainer.py [--map-size 192] [--episodes 2] [--updates 3] [--eval-steps 30]

Prints a table and writes benchmarks/results/trainer.json (atomically). Uses a small generated embedded
dataset in a temporary folder (or --data, a folder holding datasets/ and scene_datasets/).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

from bench_common import prepare_world

from habitat_extensions.utils import atomic_write_json

ROOT = Path(__file__).resolve().parents[1]


def _config(work: Path, map_size: int, overrides: list[str]):
    from cm2_habitat.registration import compose_config

    return compose_config(
        "cm2",
        [
            f"cm2.model.map_size={map_size}",
            f"cm2.data.store_path={work / 'store'}",
            f"habitat_baselines.checkpoint_folder={work / 'ckpt'}",
            f"habitat_baselines.tensorboard_dir={work / 'tb'}",
            f"cm2.eval.output_dir={work / 'eval'}",
            "cm2.segmenter.use_gt_semantics=True",
            *overrides,
        ],
    )


def bench_collect(work: Path, map_size: int, episodes: int) -> dict:
    from cm2_habitat.data.collect import collect_training_data

    cfg = _config(work, map_size, [f"cm2.data.num_episodes={episodes}"])
    stats = collect_training_data(cfg)
    return {
        "collect_samples_per_s": stats["samples_per_s"],
        "bytes_per_sample": stats["bytes_per_sample"],
        "collected_samples": stats["collected_samples"],
        "num_envs": int(cfg.habitat_baselines.num_environments),
    }


def bench_train(work: Path, map_size: int, updates: int, batch_size: int, device_name: str) -> float:
    import torch

    from cm2_habitat.configs import loss_config, model_config
    from cm2_habitat.data.dataset import CM2SampleDataset, ResumableBatchSampler, collate
    from cm2_habitat.models import CM2, CM2Loss

    cfg = _config(work, map_size, [])
    device = torch.device(device_name)
    model = CM2(model_config(cfg.cm2)).to(device).train()
    criterion = CM2Loss(loss_config(cfg.cm2)).to(device)
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=2e-4)
    dataset = CM2SampleDataset(str(work / "store"), model.config.geometry)
    sampler = iter(ResumableBatchSampler(len(dataset), batch_size, 0))

    def step() -> None:
        batch = {k: v.to(device) for k, v in collate([dataset[i] for i in next(sampler)]).items()}
        loss = criterion(model(batch), batch)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    step()  # warm-up
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(updates):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return updates * batch_size / (time.perf_counter() - t0)


# Training paths compared in one run, each one change on top of the previous: today's path first (the store,
# contiguous tensors, the frozen text blocks run every update), the new defaults last.
TRAIN_ARMS = {
    "before (store, contiguous, text cache off)": {"source": "store", "channels_last": False, "cache": False},
    "+ text cache": {"source": "store", "channels_last": False, "cache": True},
    "+ channels_last": {"source": "store", "channels_last": True, "cache": True},
    "+ ground-truth samples (cm2_gt)": {"source": "ground_truth", "channels_last": True, "cache": True},
}


class TrainArm:
    """One training path: the trainer's model, loader and update (forward under autocast, loss, backward,
    Adam, loss record and meters), as :func:`cm2_habitat.training.train_cm2` runs them."""

    def __init__(self, cfg, variant: str, arm: dict, device) -> None:
        import torch

        from cm2_habitat.configs import check_sensor_geometry, loss_config, model_config
        from cm2_habitat.data.dataset import CM2SampleDataset
        from cm2_habitat.data.ground_truth import GroundTruthSampleDataset
        from cm2_habitat.models import CM2, CM2Loss
        from cm2_habitat.models.precision import resolve_precision
        from cm2_habitat.training import Ranks, TrainMeters, make_loader

        torch.manual_seed(0)
        self.device, self.channels_last = device, arm["channels_last"]
        self.model = CM2(model_config(cfg.cm2)).to(device).train()
        self.model.text_encoder.cache_frozen = arm["cache"]
        if self.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.criterion = CM2Loss(loss_config(cfg.cm2)).to(device)
        self.optimizer = torch.optim.Adam([p for p in self.model.parameters() if p.requires_grad], lr=2e-4)
        self.dtype = resolve_precision(cfg.cm2.train.precision, device)
        geometry = check_sensor_geometry(cfg)
        if arm["source"] == "ground_truth":
            dataset = GroundTruthSampleDataset(cfg, geometry, variant)
        else:
            dataset = CM2SampleDataset(cfg.cm2.data.store_path, geometry, variant)
        self.batches = iter(make_loader(dataset, cfg, Ranks(), 0))
        self.meters = TrainMeters(self.model.config.num_waypoints, geometry)
        self.batch_size = int(cfg.cm2.train.batch_size)
        self.losses: list[float] = []

    def update(self) -> None:
        from cm2_habitat.models.precision import autocast
        from cm2_habitat.training import to_device

        batch = to_device(next(self.batches), self.device, self.channels_last)
        with autocast(self.dtype, self.device):
            outputs = self.model(batch)
        outputs = {k: v.float() for k, v in outputs.items()}
        losses = self.criterion(outputs, batch)
        self.optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        self.optimizer.step()
        self.losses.append(float(losses["loss"]))
        self.meters.update(outputs, batch)

    def samples_per_s(self, updates: int) -> float:
        t0 = time.perf_counter()
        for _ in range(updates):
            self.update()
        return updates * self.batch_size / (time.perf_counter() - t0)


def bench_train_ab(
    work: Path, map_size: int, batch_size: int, updates: int, rounds: int, workers: int, variants: list[str]
) -> dict:
    """samples/s of every arm of :data:`TRAIN_ARMS`, interleaved (rounds x arms, the arm order reversed every
    other round) on the same machine in the same run; min / median / max over rounds, and the load average."""
    import statistics

    import torch

    device = torch.device("cpu")
    out: dict = {"train_batch_size": batch_size, "train_updates_per_round": updates, "train_rounds": rounds}
    for variant in variants:
        arms = {}
        for name, arm in TRAIN_ARMS.items():
            if arm["source"] == "ground_truth" and variant != "cm2_gt":
                continue
            cfg = _config(
                work,
                map_size,
                [
                    f"cm2.model.variant={variant}",
                    f"cm2.train.batch_size={batch_size}",
                    f"cm2.train.num_workers={workers if arm['source'] == 'ground_truth' else 0}",
                ],
            )
            arms[name] = TrainArm(cfg, variant, arm, device)
            for _ in range(2):  # warm-up: oneDNN primitives, Adam state, text cache, loader workers
                arms[name].update()
        rates: dict[str, list[float]] = {name: [] for name in arms}
        loads = []
        for r in range(rounds):
            order = list(arms) if r % 2 == 0 else list(reversed(arms))
            loads.append(os.getloadavg()[0])
            for name in order:
                rates[name].append(arms[name].samples_per_s(updates))
        out[variant] = {
            name: {"min": min(v), "median": statistics.median(v), "max": max(v), "all": v}
            for name, v in rates.items()
        }
        out[variant]["load_average_1min"] = loads
        del arms
    return out


def bench_eval(work: Path, map_size: int, steps: int) -> dict:
    import torch
    from habitat_baselines.common.tensorboard_utils import TensorboardWriter

    from cm2_habitat.evaluation import evaluate_checkpoint
    from cm2_habitat.trainer import CM2Trainer

    cfg = _config(
        work,
        map_size,
        [
            "cm2.stage=train",
            "habitat_baselines.num_updates=1",
            "cm2.train.batch_size=1",
            "habitat_baselines.test_episode_count=2",
            f"habitat.environment.max_episode_steps={steps}",
        ],
    )
    CM2Trainer(cfg).train()  # one update: a checkpoint of the full model
    ckpt = str(work / "ckpt" / "ckpt.0.pth")
    t0 = time.perf_counter()
    stats = evaluate_checkpoint(cfg, ckpt, TensorboardWriter(""), torch.device("cpu"))
    elapsed = time.perf_counter() - t0
    total_steps = stats["steps"] * stats["num_episodes"]
    return {
        "eval_steps_per_s": total_steps / elapsed,
        "eval_steps": total_steps,
        "eval_seconds_incl_env_start": elapsed,
    }


def checkpoint_bytes(map_size: int) -> dict:
    """Serialized bytes of a checkpoint of the default model at ``map_size`` after one Adam step: the latest
    (trainable weights + optimizer), an earlier one (trainable weights only) and the layout before (the whole
    state dict, frozen text encoder included, and the optimizer, in every checkpoint)."""
    import io

    import torch

    from cm2_habitat.checkpoints import text_encoder_record, trainable_state_dict
    from cm2_habitat.configs import model_config
    from cm2_habitat.models import CM2
    from cm2_habitat.registration import compose_config

    cfg = compose_config("cm2", [f"cm2.model.map_size={map_size}"])
    model = CM2(model_config(cfg.cm2))
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=2e-4)
    for p in params:
        p.grad = torch.zeros_like(p)
    optimizer.step()  # Adam's moments exist from the first step on

    def size(obj: dict) -> int:
        buf = io.BytesIO()
        torch.save(obj, buf)
        return buf.tell()

    weights = {"state_dict": trainable_state_dict(model), "text_encoder": text_encoder_record(model)}
    return {
        "checkpoint_parameters_total": sum(p.numel() for p in model.parameters()),
        "checkpoint_parameters_trainable": sum(p.numel() for p in params),
        "checkpoint_bytes_latest": size({**weights, "optimizer": optimizer.state_dict()}),
        "checkpoint_bytes_earlier": size(weights),
        "checkpoint_bytes_before_every": size(
            {"state_dict": model.state_dict(), "optimizer": optimizer.state_dict()}
        ),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--map-size", type=int, default=192)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--updates", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--eval-steps", type=int, default=30)
    parser.add_argument("--data", type=str, default=None)
    parser.add_argument(
        "--train-rounds", type=int, default=3, help="interleaved A/B rounds of the training arms"
    )
    parser.add_argument(
        "--train-workers", type=int, default=1, help="DataLoader workers of the ground-truth arm"
    )
    parser.add_argument("--variants", nargs="+", default=["cm2_gt", "cm2"], choices=["cm2_gt", "cm2"])
    parser.add_argument(
        "--only-train", action="store_true", help="collect the store, then the training A/B only"
    )
    parser.add_argument("--out", type=str, default=str(ROOT / "benchmarks" / "results" / "trainer.json"))
    args = parser.parse_args()

    import torch

    with tempfile.TemporaryDirectory(prefix="cm2_bench_") as tmp:
        work = Path(tmp)
        os.chdir(prepare_world(work, Path(args.data) if args.data else None, 3, 3))  # relative data/ paths
        result: dict = {
            "map_size": args.map_size,
            "batch_size": args.batch_size,
            "torch_threads": torch.get_num_threads(),
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "note": "shared machine: numbers vary with other load",
        }
        result.update(bench_collect(work, args.map_size, args.episodes))
        result["train_ab"] = bench_train_ab(
            work,
            args.map_size,
            args.batch_size,
            args.updates,
            args.train_rounds,
            args.train_workers,
            args.variants,
        )
        if not args.only_train:
            result["train_samples_per_s_cpu"] = bench_train(
                work, args.map_size, args.updates, args.batch_size, "cpu"
            )
        if torch.cuda.is_available():
            result["train_samples_per_s_cuda"] = bench_train(work, args.map_size, 20, args.batch_size, "cuda")
            result["cuda_device"] = torch.cuda.get_device_name()
        if not args.only_train:
            result.update(bench_eval(work, args.map_size, args.eval_steps))
            result.update(checkpoint_bytes(args.map_size))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, result, sort_keys=True)
    train_ab = result.pop("train_ab")
    width = max(len(k) for k in result)
    print(
        "\n".join(
            f"{k:<{width}}  {v:.3f}" if isinstance(v, float) else f"{k:<{width}}  {v}"
            for k, v in result.items()
        )
    )
    print(f"\ntraining samples/s (batch {args.batch_size}, {args.train_rounds} interleaved rounds, CPU)")
    print(f"  {'variant':8} {'path':44} {'min':>7} {'median':>7} {'max':>7}")
    for variant in args.variants:
        for name, r in train_ab[variant].items():
            if name != "load_average_1min":
                print(f"  {variant:8} {name:44} {r['min']:7.1f} {r['median']:7.1f} {r['max']:7.1f}")
        print(f"  {variant:8} load average (1 min) at each round: {train_ab[variant]['load_average_1min']}")
    result["train_ab"] = train_ab
    print(json.dumps(result, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
