"""The whole CM2 pipeline on the embedded world, through ``python -m habitat_baselines.run`` subprocesses:

    python -m cm2_habitat.main_job [--budget check|defaults] [--workdir .]

1. the dataset (``python -m habitat_extensions.embedded.datasets.generate``) if ``data/datasets/...`` is missing;
2. segmenter pretraining (``--config-name=rgb_segmentation``);
3. data collection along the train reference paths + CM2 training (``--config-name=cm2``);
4. evaluation of the last checkpoint on val_unseen (``habitat_baselines.evaluate=True``);
then prints the metrics table. Every step is resumable: rerunning skips what is done.
Budgets: ``check`` (the default) is a pipeline check, ``defaults`` runs the yaml defaults. They are named apart from
the experiments runner's budgets (``python -m experiments.run --budget smoke|small|medium|full``: reproductions
of the paper's tables at growing scale), so a budget name means one thing. The check budget (default model,
192 x 192 maps; 80 updates of 4 samples, 4 val_unseen episodes of at most
100 steps) takes about 4 minutes on 2 idle CPU cores (measured 4.2 min from an empty folder); it is a pipeline
check, not a trained agent.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

DATASET = "data/datasets/R2R_VLNCE_v1-3_embedded"

BUDGETS: dict[str, dict[str, list[str]]] = {
    "check": {
        "generate": ["--scenes", "6", "--episodes-per-scene", "8"],
        "segmenter": [
            "cm2.segmenter.num_frames=240",
            "cm2.segmenter.frame_every_n_steps=2",
            "cm2.segmenter.num_updates=120",
            "cm2.segmenter.input_downsample=4",
            "cm2.segmenter.widths=[8,16,32,64]",
            "cm2.segmenter.batch_size=4",
        ],
        "train": [
            "cm2.data.num_episodes=12",
            "cm2.data.every_n_steps=4",
            "habitat_baselines.num_updates=80",
            "habitat_baselines.checkpoint_interval=40",
            "cm2.train.batch_size=4",
            "cm2.segmenter.input_downsample=4",
        ],
        "eval": [
            "habitat_baselines.test_episode_count=4",
            "habitat.environment.max_episode_steps=100",
            "cm2.segmenter.input_downsample=4",
        ],
    },
    "defaults": {
        "generate": [],
        "segmenter": [],
        "train": [],
        "eval": [],
    },
}
COLUMNS = ("TL", "NE", "OS", "SR", "SPL", "nDTW", "SDTW", "PCW")


def _run(cmd: list[str], cwd: Path) -> None:
    print(f"\n$ {' '.join(cmd)}", flush=True)
    t0 = time.time()
    proc = subprocess.run(cmd, cwd=cwd)
    if proc.returncode != 0:
        raise SystemExit(f"step failed ({proc.returncode}): {' '.join(cmd)}")
    print(f"  ({time.time() - t0:.0f} s)", flush=True)


def metrics_table(stats: dict) -> str:
    head = " | ".join(f"{c:>6}" for c in COLUMNS)
    row = " | ".join(f"{stats[c]:6.3f}" if isinstance(stats.get(c), float) else f"{'-':>6}" for c in COLUMNS)
    return f"{'split':<10} | {'eps':>4} | {head}\n{stats.get('split', '?'):<10} | {stats['num_episodes']:>4} | {row}"


def work_folder(path: str | Path) -> Path:
    """``path`` resolved, made if missing; NotADirectoryError naming it if it is something else."""
    folder = Path(path).resolve()
    if folder.exists() and not folder.is_dir():
        raise NotADirectoryError(f"--workdir {path}: {folder} exists and is not a folder")
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m cm2_habitat.main_job", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--budget", choices=sorted(BUDGETS), default="check")
    parser.add_argument(
        "--workdir",
        default=".",
        help="folder whose data/ holds datasets, stores, checkpoints (made if missing)",
    )
    args = parser.parse_args(argv)
    budget = BUDGETS[args.budget]
    try:
        cwd = work_folder(args.workdir)
    except NotADirectoryError as err:
        parser.error(str(err))
    py = sys.executable
    hb = [py, "-m", "habitat_baselines.run"]
    t0 = time.time()
    if not (cwd / DATASET / "manifest.json").is_file():
        _run(
            [py, "-m", "habitat_extensions.embedded.datasets.generate", "--out", "data", *budget["generate"]],
            cwd,
        )
    if not (cwd / "data/cm2/segmenter.pth").is_file():
        _run([*hb, "--config-name=rgb_segmentation", *budget["segmenter"]], cwd)
    _run([*hb, "--config-name=cm2", *budget["train"]], cwd)
    ckpts = sorted(
        (cwd / "data/cm2/cm2/checkpoints").glob("ckpt.*.pth"), key=lambda p: int(p.name.split(".")[1])
    )
    if not ckpts:
        raise SystemExit("training wrote no checkpoint")
    last = ckpts[-1]
    _run(
        [
            *hb,
            "--config-name=cm2",
            "habitat_baselines.evaluate=True",
            f"habitat_baselines.eval_ckpt_path_dir={last}",
            *budget["eval"],
        ],
        cwd,
    )
    ckpt_id = int(last.name.split(".")[1])
    stats = json.loads((cwd / f"data/cm2/cm2/eval/stats_ckpt{ckpt_id}_val_unseen.json").read_text())
    print(
        f"\nCM2 ({args.budget} budget, checkpoint {last.name}, {stats.get('update')} updates), "
        f"{(time.time() - t0) / 60:.1f} min in total"
    )
    print(metrics_table(stats))
    print(f"stats: {os.path.relpath(cwd / f'data/cm2/cm2/eval/stats_ckpt{ckpt_id}_val_unseen.json', cwd)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
