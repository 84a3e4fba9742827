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
import subprocess
import sys
import tempfile
import time
from pathlib import Path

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
    parser.add_argument("--out", type=str, default=str(ROOT / "benchmarks" / "results" / "trainer.json"))
    args = parser.parse_args()

    import torch

    with tempfile.TemporaryDirectory(prefix="cm2_bench_") as tmp:
        work = Path(tmp)
        data = Path(args.data) if args.data else work / "data"
        if not args.data:
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "habitat_extensions.embedded.datasets.generate",
                    "--out",
                    str(data),
                    "--scenes",
                    "3",
                    "--episodes-per-scene",
                    "3",
                    "--no-progress",
                ],
                check=True,
                capture_output=True,
            )
        (work / "cwd").mkdir()
        os.chdir(work / "cwd")  # the configs' relative data/ paths resolve here
        Path("data").mkdir()
        for name in ("datasets", "scene_datasets"):
            (Path("data") / name).symlink_to(data / name)
        result: dict = {
            "map_size": args.map_size,
            "batch_size": args.batch_size,
            "torch_threads": torch.get_num_threads(),
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "note": "shared machine: numbers vary with other load",
        }
        result.update(bench_collect(work, args.map_size, args.episodes))
        result["train_samples_per_s_cpu"] = bench_train(
            work, args.map_size, args.updates, args.batch_size, "cpu"
        )
        if torch.cuda.is_available():
            result["train_samples_per_s_cuda"] = bench_train(work, args.map_size, 20, args.batch_size, "cuda")
            result["cuda_device"] = torch.cuda.get_device_name()
        result.update(bench_eval(work, args.map_size, args.eval_steps))
        result.update(checkpoint_bytes(args.map_size))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, result, sort_keys=True)
    width = max(len(k) for k in result)
    print(
        "\n".join(
            f"{k:<{width}}  {v:.3f}" if isinstance(v, float) else f"{k:<{width}}  {v}"
            for k, v in result.items()
        )
    )
    print(json.dumps(result, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
