"""The large run's RGB segmenter, chosen by a table: the plain UNet against the authors' ResNet18 UNet
(``cm2.segmenter.architecture``), pre-trained on the same train frames, scored on the same val_unseen frames.

    python -m experiments.segmenter_choice [--updates 210] [--val-frames 400]

It reads the large budget's segmenter folder (``work/segmenter-*``: its train frames and its plain segmenter,
made by ``bash scripts/large_run.sh --only segmenter``), collects ``--val-frames`` frames along val_unseen
reference paths once (``interim/segmenter_choice/val_unseen_frames``), pre-trains each architecture for
``--updates`` updates on the train frames (one ``habitat_baselines.run`` each, timed), then scores every
segmenter on the val_unseen frames: the mIoU over the 27 classes (those present in the labels or the
predictions), pixel accuracy, and milliseconds per frame as the policy runs it (batch 1, BatchNorm folded). The
table goes to ``results/large/segmenter_choice.json`` (written atomically) and to stdout. Run it with the
training paused or on a core of its own (``OMP_NUM_THREADS=1``): its times are one thread's.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path
from typing import Any

from experiments import large_interim_summary
from experiments.baselines import DataPaths
from experiments.cm2_runs import data_overrides as cm2_data_overrides
from experiments.cm2_runs import overrides_list, run_stage
from habitat_extensions.utils import atomic_write_json

ROOT = Path(__file__).resolve().parents[1]
ARCHITECTURES = ("plain", "resnet18")
DOWNSAMPLE = 2  # the large budget's segmenter input: 256-pixel frames at 128 x 128
OUT = ROOT / "results" / "large" / "segmenter_choice.json"


def data_overrides(large: Path) -> dict[str, Any]:
    """The large world's files, as the large budget's stages name them."""
    return {
        **cm2_data_overrides(DataPaths(large / "data")),
        "habitat.seed": 0,
        "cm2.seed": 0,
        "habitat_baselines.num_environments": 1,
        "cm2.segmenter.input_downsample": DOWNSAMPLE,
    }


def segmenter_folder(large: Path) -> Path:
    """The large budget's segmenter folder (``work/segmenter-*``), with its frames and plain segmenter."""
    folders = sorted(p for p in (large / "work").glob("segmenter-*") if (p / "segmenter.pth").is_file())
    if not folders:
        raise FileNotFoundError(
            f"no trained segmenter-* folder under {large / 'work'}: make it with "
            "bash scripts/large_run.sh --only segmenter"
        )
    return folders[0]


def collect_val_frames(large: Path, path: Path, frames: int) -> None:
    """``frames`` RGB frames with their labels along val_unseen reference paths (skipped when there)."""
    from cm2_habitat.data.collect import collect_frames
    from cm2_habitat.registration import compose_config, register_all

    register_all()
    overrides = {
        **data_overrides(large),
        "cm2.data.split": "val_unseen",
        "cm2.segmenter.frames_path": str(path),
        "cm2.segmenter.num_frames": frames,
    }
    collect_frames(compose_config("rgb_segmentation", overrides_list(overrides)))


def pretrain(large: Path, train_frames: Path, architecture: str, updates: int, out: Path) -> float:
    """Pre-train ``architecture`` for ``updates`` updates on ``train_frames``; returns the wall time (s)."""
    overrides = {
        **data_overrides(large),
        "cm2.segmenter.frames_path": str(train_frames),
        "cm2.segmenter.num_frames": 2000,
        "cm2.segmenter.num_updates": updates,
        "cm2.segmenter.architecture": architecture,
        "cm2.segmenter.checkpoint": str(out),
        "habitat_baselines.tensorboard_dir": str(out.with_suffix("")) + "_tb",
    }
    return run_stage("rgb_segmentation", overrides, out.with_suffix(".log"))


def score(checkpoint: Path, val_frames: Path, batch: int = 16) -> dict[str, float]:
    """mIoU (27 classes), pixel accuracy and ms per frame of a segmenter on the val frames."""
    import torch

    from cm2_habitat.data.frames import FrameDataset
    from cm2_habitat.models import ConfusionMatrix
    from cm2_habitat.observations import load_segmenter
    from habitat_extensions.semantics import NUM_CM2_CLASSES

    net = load_segmenter(str(checkpoint), "float32", torch.device("cpu"))
    frames = FrameDataset(str(val_frames), downsample=DOWNSAMPLE)
    matrix = ConfusionMatrix(NUM_CM2_CLASSES)
    with torch.no_grad():
        for start in range(0, len(frames), batch):
            images, labels = frames.batch(list(range(start, min(start + batch, len(frames)))))
            matrix.update(net(images.contiguous(memory_format=torch.channels_last)), labels)
        image = frames.batch([0])[0].contiguous(memory_format=torch.channels_last)
        net(image)
        times = []
        for _ in range(15):
            t0 = time.perf_counter()
            net(image)
            times.append(1000 * (time.perf_counter() - t0))
    result = matrix.compute()
    counts = matrix.matrix.double()
    return {
        "miou": float(result["mean_iou"]),
        "pixel_accuracy": float(counts.diag().sum() / counts.sum()),
        "ms_per_frame": statistics.median(times),
        "frames": len(frames),
        "parameters": sum(p.numel() for p in net.parameters()),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--updates", type=int, default=210, help="pre-training updates of each architecture")
    p.add_argument("--val-frames", type=int, default=400)
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args(argv)
    large = large_interim_summary.LARGE
    folder = segmenter_folder(large)
    work = large_interim_summary.INTERIM / "segmenter_choice"
    val_frames = work / "val_unseen_frames"
    collect_val_frames(large, val_frames, args.val_frames)
    rows: dict[str, dict[str, Any]] = {}
    budget = folder / "segmenter.pth"
    rows["plain, the large budget's"] = {
        **score(budget, val_frames),
        "architecture": "plain",
        "updates": 1500,
        "checkpoint": str(budget),
    }
    for architecture in ARCHITECTURES:
        checkpoint = work / f"{architecture}_{args.updates}.pth"
        wall = None
        if not checkpoint.is_file():
            wall = pretrain(large, folder / "frames", architecture, args.updates, checkpoint)
        rows[f"{architecture}, {args.updates} updates"] = {
            **score(checkpoint, val_frames),
            "architecture": architecture,
            "updates": args.updates,
            "pretraining_wall_s": wall,
            "checkpoint": str(checkpoint),
        }
    result = {
        "threads": os.environ.get("OMP_NUM_THREADS"),
        "val_unseen_frames": args.val_frames,
        "rows": rows,
    }
    atomic_write_json(args.out, result, sort_keys=True)
    print(
        "| segmenter | parameters | updates | pre-training (min) | val_unseen mIoU | pixel accuracy | ms / frame |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, r in rows.items():
        wall = r.get("pretraining_wall_s")
        print(
            f"| {name} | {r['parameters']:,} | {r['updates']:,} | {'' if wall is None else f'{wall / 60:.0f}'} | "
            f"{r['miou']:.3f} | {r['pixel_accuracy']:.3f} | {r['ms_per_frame']:.0f} |"
        )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
