"""The main job on the embedded world, through ``python -m habitat_baselines.run`` subprocesses.

    python -m cm2_habitat.main_job [--workdir .] [--episodes 20] [--test-episodes 8]
    python -m cm2_habitat.main_job --train [--budget check|defaults] [--workdir .]

By default it **evaluates the shipped model** (``models/``: CM2 where it is shipped, else CM2-GT), trained on the
large embedded world, on the default embedded world's houses, whose val_unseen and test splits are that world's:

1. the default dataset (``python -m habitat_extensions.embedded.datasets.generate``: 30 houses) into
   ``data/default_world/`` if missing; its split files must be the ones the model card's numbers were measured on
   (their sha256 is in the model's ``model.json``);
2. ``--episodes`` val_unseen episodes spread over the split's houses (one wording per path, round-robin), and
   ``--test-episodes`` test episodes the same way;
3. the evaluation at the 500-step protocol (``habitat_baselines.evaluate=True``), the VLN-CE leaderboard file of
   the test episodes (``cm2.inference.enabled=True``), and one val_unseen episode again with its pictures (a GIF);
then prints the metrics table with SR's 95 % interval, and where the files are.

``--train`` runs the whole pipeline from scratch instead: the dataset, segmenter pretraining
(``--config-name=rgb_segmentation``), data collection along the train reference paths + CM2 training
(``--config-name=cm2``), the evaluation of the last checkpoint on val_unseen. Budgets: ``check`` (the default) is a
pipeline check (default model, 192 x 192 maps; 80 updates of 4 samples, 4 val_unseen episodes of at most 100 steps,
about 5 minutes on 2 CPU cores), not a trained agent; ``defaults`` runs the yaml defaults. They are named apart
from the experiments runner's budgets (``python -m experiments.run --budget smoke|small|medium|large|full``).

Every step is resumable: rerunning skips what is done.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from cm2_habitat.episode_metrics import wilson
from habitat_extensions.io import read_json_gz
from habitat_extensions.task.episode_subsets import select_spread, write_split_subset
from habitat_extensions.utils import file_sha256

DATASET = "data/datasets/R2R_VLNCE_v1-3_embedded"
MODELS = Path(__file__).resolve().parents[1] / "models"
SHIPPED = ("cm2", "cm2_gt")  # models/<name>/: the first one present is evaluated
WORLD = "data/default_world"  # the default embedded world of a shipped-model evaluation
EVAL = "data/shipped_eval"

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


def success_interval(stats: dict) -> str:
    """``SR 25.0 % (12.0-44.9), 6 of 24 episodes``: SR with its 95 % Wilson interval."""
    n = int(stats["num_episodes"])
    k = round(float(stats["SR"]) * n)
    lo, hi = wilson(k, n)
    return f"SR {100 * k / n:.1f} % ({100 * lo:.1f}-{100 * hi:.1f}, 95 % Wilson), {k} of {n} episodes"


def work_folder(path: str | Path) -> Path:
    """``path`` resolved, made if missing; NotADirectoryError naming it if it is something else."""
    folder = Path(path).resolve()
    if folder.exists() and not folder.is_dir():
        raise NotADirectoryError(f"--workdir {path}: {folder} exists and is not a folder")
    folder.mkdir(parents=True, exist_ok=True)
    return folder


# ---- the shipped model ----------------------------------------------------------------------------------------
def shipped_model(models: Path = MODELS) -> tuple[Path, dict[str, Any]]:
    """The folder and ``model.json`` of the first shipped model of :data:`SHIPPED` present under ``models``."""
    for name in SHIPPED:
        card = models / name / "model.json"
        if card.is_file():
            return card.parent, json.loads(card.read_text())
    raise SystemExit(
        f"no shipped model under {models} (looked for {', '.join(f'{n}/model.json' for n in SHIPPED)}): "
        "train one with --train"
    )


def check_world(dataset: Path, expected: dict[str, str]) -> None:
    """The split files the model's numbers were measured on: ``expected`` maps a file (relative to the
    dataset folder) to its sha256; SystemExit naming each file that differs."""
    wrong = []
    for rel, sha in sorted(expected.items()):
        path = dataset / rel
        actual = file_sha256(path) if path.is_file() else "missing"
        if actual != sha:
            wrong.append(f"{path}: sha256 {actual[:16]}, the model card's {sha[:16]}")
    if wrong:
        raise SystemExit(
            "the generated world is not the one the shipped model was evaluated on:\n  "
            + "\n  ".join(wrong)
            + f"\n(remove {dataset.parent.parent} to generate it again)"
        )


def write_eval_subsets(dataset: Path, out: Path, episodes: int, test_episodes: int) -> None:
    """``out/{split}/{split}.json.gz``: val_unseen (with its ``_gt``) and test episodes spread over houses."""
    for split, n, gt in (("val_unseen", episodes, True), ("test", test_episodes, False)):
        source = dataset / split / f"{split}.json.gz"
        ids = [e["episode_id"] for e in select_spread(read_json_gz(source)["episodes"], n)]
        gt_path = dataset / split / f"{split}_gt.json.gz" if gt else None
        write_split_subset(source, ids, out, split, gt_path=gt_path)


def shipped_eval_overrides(
    world: Path, subsets: Path, checkpoint: Path, out: Path, extra: list[str]
) -> list[str]:
    """One evaluation run of ``checkpoint`` on the subsets at the 500-step protocol (``extra``: what differs)."""
    return [
        f"habitat.dataset.data_path='{subsets}/{{split}}/{{split}}.json.gz'",
        f"habitat.dataset.scenes_dir={world}/scene_datasets",
        f"habitat.task.measurements.ndtw.gt_path='{subsets}/{{split}}/{{split}}_gt.json.gz'",
        f"habitat.task.lab_sensors.gt_semantic_map.cache_dir={world}/gt_maps",
        f"habitat.task.lab_sensors.gt_occupancy_map.cache_dir={world}/gt_maps",
        "habitat.seed=0",
        "cm2.seed=0",
        "habitat_baselines.num_environments=2",
        "habitat_baselines.evaluate=True",
        f"habitat_baselines.eval_ckpt_path_dir={checkpoint}",
        "habitat_baselines.eval.split=val_unseen",
        "habitat.environment.max_episode_steps=500",
        f"cm2.eval.output_dir={out}",
        f"habitat_baselines.tensorboard_dir={out}/tb",
        f"habitat_baselines.video_dir={out}/videos",
        *extra,
    ]


def shipped_runs(
    world: Path, subsets: Path, checkpoint: Path, out: Path, predictions: Path
) -> list[list[str]]:
    """The three runs of a shipped model: the evaluation of the val_unseen subset, the leaderboard file of the
    test subset (``cm2.inference.enabled``: inference instead of evaluation), and the first val_unseen episode
    again with its pictures (into ``out/video``)."""
    evaluation = ["habitat_baselines.test_episode_count=-1"]
    inference = [
        "habitat_baselines.test_episode_count=-1",
        "cm2.inference.enabled=True",
        "cm2.inference.split=test",
        f"cm2.inference.predictions_file={predictions}",
    ]
    pictures = [
        "habitat_baselines.test_episode_count=1",
        "cm2.eval.save_frames=True",
        "cm2.eval.max_frame_episodes=1",
    ]
    return [
        shipped_eval_overrides(world, subsets, checkpoint, out, evaluation),
        shipped_eval_overrides(world, subsets, checkpoint, out, inference),
        shipped_eval_overrides(world, subsets, checkpoint, out / "video", pictures),
    ]


def evaluate_shipped(cwd: Path, episodes: int, test_episodes: int) -> int:
    folder, card = shipped_model()
    checkpoint = folder / card["file"]
    py = sys.executable
    hb = [
        py,
        "-m",
        "habitat_baselines.run",
        f"--config-name={card['config_name']}",
        *card.get("overrides", []),
    ]
    t0 = time.time()
    world = cwd / WORLD
    dataset = world / "datasets" / "R2R_VLNCE_v1-3_embedded"
    if not (dataset / "manifest.json").is_file():
        _run(
            [
                py,
                "-m",
                "habitat_extensions.embedded.datasets.generate",
                "--out",
                str(world),
                "--workers",
                "2",
            ],
            cwd,
        )
    check_world(dataset, card["world"]["split_sha256"])
    subsets = cwd / EVAL / f"subsets_{episodes}_{test_episodes}"
    write_eval_subsets(dataset, subsets, episodes, test_episodes)
    out = cwd / EVAL / folder.name
    predictions = out / "predictions_test.json"
    for overrides in shipped_runs(world, subsets, checkpoint, out, predictions):
        _run([*hb, *overrides], cwd)
    stats_file = out / f"stats_ckpt{card['checkpoint_id']}_val_unseen.json"
    stats = json.loads(stats_file.read_text())
    print(
        f"\n{card['title']} (shipped: {os.path.relpath(checkpoint, cwd)}, {card['samples']:,} samples), "
        f"{(time.time() - t0) / 60:.1f} min in total"
    )
    print(metrics_table(stats))
    print(success_interval(stats) + f"; the model card: {os.path.relpath(folder / 'MODEL_CARD.md', cwd)}")
    print(f"stats: {os.path.relpath(stats_file, cwd)}")
    print(f"leaderboard file ({test_episodes} test episodes): {os.path.relpath(predictions, cwd)}")
    for gif in sorted((out / "video").rglob("*.gif")):
        print(f"video: {os.path.relpath(gif, cwd)}")
    return 0


# ---- the pipeline from scratch --------------------------------------------------------------------------------
def train_from_scratch(cwd: Path, budget_name: str) -> int:
    budget = BUDGETS[budget_name]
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
        f"\nCM2 ({budget_name} budget, checkpoint {last.name}, {stats.get('update')} updates), "
        f"{(time.time() - t0) / 60:.1f} min in total"
    )
    print(metrics_table(stats))
    print(f"stats: {os.path.relpath(cwd / f'data/cm2/cm2/eval/stats_ckpt{ckpt_id}_val_unseen.json', cwd)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m cm2_habitat.main_job", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--train", action="store_true", help="run the pipeline from scratch instead")
    parser.add_argument("--budget", choices=sorted(BUDGETS), default="check", help="with --train")
    parser.add_argument(
        "--episodes", type=int, default=20, help="val_unseen episodes of the shipped model's run"
    )
    parser.add_argument("--test-episodes", type=int, default=8, help="test episodes of its leaderboard file")
    parser.add_argument(
        "--workdir",
        default=".",
        help="folder whose data/ holds datasets, stores, checkpoints (made if missing)",
    )
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.test_episodes < 1:
        parser.error("--episodes and --test-episodes must be at least 1")
    try:
        cwd = work_folder(args.workdir)
    except NotADirectoryError as err:
        parser.error(str(err))
    if args.train:
        return train_from_scratch(cwd, args.budget)
    return evaluate_shipped(cwd, args.episodes, args.test_episodes)


if __name__ == "__main__":
    sys.exit(main())
