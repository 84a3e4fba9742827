"""A trained checkpoint of the large run made into a shipped model: ``models/<name>/``.

    python -m experiments.ship_model CHECKPOINT --name cm2_gt --metrics results/large/interim_cm2_gt_run3_150k.json \\
        [--controls results/large/controls_cm2_gt_run3_150k.json] [--world ~/.cache/cm2-habitat/large/data] \\
        [--wall "about 5 h on 2 CPU cores"]
    python -m experiments.ship_model CHECKPOINT --name cm2_gt \\
        --metrics results/large/runs/large/cm2_gt.json results/large/runs/large/cm2_gt_no_language.json

``--metrics`` takes an interim file (``experiments.large_interim_summary``) or the experiment runner's results of
navigation rows on the whole splits (``results/large/runs/large/<row>.json``), one card row per file and split.

It writes, atomically:

- ``<name>.pth``: the trainable weights in bf16, no optimizer or RNG state
  (:func:`cm2_habitat.checkpoints.shippable_checkpoint`); it loads like any checkpoint;
- ``model.json``: what ``python -m cm2_habitat.main_job`` needs (the file, the config name, the sha256 of the
  val_unseen and test files it must evaluate on) and the card's facts;
- ``MODEL_CARD.md``: world, data, samples, updates, wall time, the metrics with their intervals, the instruction
  controls (``--controls``), the commands.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from cm2_habitat.checkpoints import (
    load_checkpoint_file,
    save_checkpoint,
    shippable_checkpoint,
    weights_sha256,
)
from experiments import instruction_controls, large_interim_summary
from experiments.common import atomic_write_json
from habitat_extensions.utils import atomic_write_text, file_sha256

ROOT = Path(__file__).resolve().parents[1]
TITLES = {"cm2_gt": "CM2-GT", "cm2": "CM2", "cm2_no_map_attention": "CM2-w/o-MapAttn"}
SPLIT_FILES = ("val_unseen/val_unseen.json.gz", "val_unseen/val_unseen_gt.json.gz", "test/test.json.gz")
DATASET = "datasets/R2R_VLNCE_v1-3_embedded"
ROW_NAMES = instruction_controls.ROW_LABELS


def split_hashes(world: Path) -> dict[str, str]:
    """sha256 of the val_unseen and test files of the world under ``world`` (its data root)."""
    dataset = world / DATASET
    missing = [rel for rel in SPLIT_FILES if not (dataset / rel).is_file()]
    if missing:
        raise FileNotFoundError(f"{dataset}: no {', '.join(missing)}")
    return {rel: file_sha256(dataset / rel) for rel in SPLIT_FILES}


def metric_rows(metrics: dict[str, Any]) -> list[dict[str, Any]]:
    """The rows of an interim file (``experiments.large_interim_summary``) or of a runner's navigation result
    (:func:`split_rows`) in the card's terms."""
    if "splits" in metrics:
        return split_rows(metrics)
    rows = []
    for key, row in metrics["rows"].items():
        kind = key.split("_", 2)[-1]  # eval_<ckpt>_<kind>
        rows.append(
            {
                "row": ROW_NAMES.get(kind, kind),
                "episodes": row["episodes"],
                "SR": row["success"],
                "SR_95ci": list(row["SR_95ci"]),
                "OS": row["oracle_success"],
                "SPL": row["spl"],
                "nDTW": row["ndtw"],
                "NE": row["distance_to_goal"],
                "TL": row["path_length"],
            }
        )
    return rows


def split_rows(result: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per split of the experiment runner's result of a navigation row (val_unseen first), from its
    per-episode records: SR with its 95 % Wilson interval and the VLN-CE means."""
    if result.get("status") not in ("ok", "partial"):  # partial: the row's finished splits
        raise ValueError(
            f"the runner's result {result.get('name')!r} holds no finished split (status {result.get('status')!r})"
        )
    rows = []
    for split in sorted(result["splits"], key=lambda s: s != "val_unseen"):
        episodes = result["splits"][split]["episodes"]
        if not episodes:
            raise ValueError(f"the runner's result {result['name']!r} has no episode records for {split}")
        r = large_interim_summary.row({e["episode_id"]: e["metrics"] for e in episodes})
        rows.append(
            {
                "row": f"{result['label']}, {split}",
                "episodes": r["episodes"],
                "SR": r["success"],
                "SR_95ci": list(r["SR_95ci"]),
                "OS": r["oracle_success"],
                "SPL": r["spl"],
                "nDTW": r["ndtw"],
                "NE": r["distance_to_goal"],
                "TL": r["path_length"],
            }
        )
    return rows


def metrics_what(metrics: dict[str, Any]) -> str:
    """What a metrics file measures, in the card's words."""
    if "splits" not in metrics:
        return metrics["what"]
    splits = " and ".join(sorted(metrics["splits"], key=lambda s: s != "val_unseen"))
    steps = metrics.get("config", {}).get("max_steps", "?")
    noun = "splits" if len(metrics["splits"]) > 1 else "split"
    return f"the `{metrics.get('budget', '?')}` run's rows on the whole {splits} {noun} at the {steps}-step budget"


def check_evaluated_weights(metrics: dict[str, Any], name: str, weights: str, source: Path) -> None:
    """A runner's result must evaluate the shipped model: its row's model is ``name`` and its stats name the
    weights' sha256 (:func:`cm2_habitat.checkpoints.weights_sha256`) of the shipped checkpoint."""
    if "splits" not in metrics:
        return
    model = metrics.get("config", {}).get("model")
    if model != name:
        raise ValueError(f"{source}: its rows evaluate {model!r}, not the shipped {name!r}")
    for split, entry in metrics["splits"].items():
        evaluated = entry.get("stats", {}).get("settings", {}).get("checkpoint", {})
        if evaluated.get("weights_sha256") != weights:
            raise ValueError(
                f"{source}: its {split} rows evaluate {evaluated.get('file', '?')} (weights "
                f"{str(evaluated.get('weights_sha256'))[:12]}...), not the shipped checkpoint ({weights[:12]}...)"
            )


def control_rows(controls: dict[str, Any]) -> list[dict[str, Any]]:
    """The rows of a controls file (``experiments.large_interim_summary.controls``) in the card's terms: SR,
    SR where the named object is unique in its house / has copies, and the paired test against the reference."""
    rows = []
    for key, row in controls["rows"].items():
        split = row.get("by_named_object", {})
        versus = row.get("vs_reference")
        rows.append(
            {
                "row": ROW_NAMES.get(key, key),
                "episodes": row["episodes"],
                "SR": row["success"],
                "SR_95ci": list(row["SR_95ci"]),
                "unique": [split["unique"]["successes"], split["unique"]["episodes"]]
                if "unique" in split
                else None,
                "several": [split["several"]["successes"], split["several"]["episodes"]]
                if "several" in split
                else None,
                "only_reference": versus["mcnemar"]["a_only"] if versus else None,
                "only_this": versus["mcnemar"]["b_only"] if versus else None,
                "p": versus["mcnemar"]["p"] if versus else None,
                "difference_ci_by_path": versus["difference_by_path"]["ci95"] if versus else None,
            }
        )
    return rows


def _share(pair: list[int] | None) -> str:
    """``13 / 40 (32.5)``: successes of episodes, and the percentage."""
    return "" if not pair or not pair[1] else f"{pair[0]} / {pair[1]} ({100 * pair[0] / pair[1]:.1f})"


def _p_value(p: float) -> str:
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def controls_text(record: dict[str, Any]) -> list[str]:
    controls = record.get("controls")
    if not controls:
        return []
    lines = [
        "",
        f"## Instruction controls: {controls['what']}",
        "",
        "The template instructions end by naming an object near the goal, so a success rate alone cannot tell "
        "route following from object search. Each row is the same episodes with other words; the last columns "
        "pair it with the instructions as given (episodes only those solved / only this row solved, McNemar's "
        "exact p, the SR difference's 95 % interval resampling paths).",
        "",
        "| row | n | SR % (95 % CI) | object unique in house: successes (%) | several copies: successes (%) "
        "| as given only / this only | p | difference, 95 % CI |",
        "|:---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in controls["rows"]:
        lo, hi = r["SR_95ci"]
        paired = ["", "", ""]
        if r["p"] is not None:
            d_lo, d_hi = r["difference_ci_by_path"]
            paired = [
                f"{r['only_reference']} / {r['only_this']}",
                _p_value(r["p"]),
                f"{100 * d_lo:+.1f} to {100 * d_hi:+.1f}",
            ]
        lines.append(
            f"| {r['row']} | {r['episodes']} | {100 * r['SR']:.1f} ({100 * lo:.1f}-{100 * hi:.1f}) | "
            f"{_share(r['unique'])} | {_share(r['several'])} | {' | '.join(paired)} |"
        )
    lines += [
        "",
        f"Source: `{controls['file']}` and the per-episode successes of every row beside it (`.jsonl`).",
    ]
    return lines


def card_text(record: dict[str, Any]) -> str:
    t = record["training"]
    lines = [
        f"# {record['title']}, trained on the large embedded world",
        "",
        f"`{record['file']}`: the trainable weights of CM2's {record['title']} variant in bf16 "
        f"({record['parameters']:,} parameters, {record['size_mb']:.1f} MB), without the frozen instruction "
        f"transformer ({t['text_encoder']}, built from its name at load time) and without optimizer state. "
        "It loads like any CM2 checkpoint (the weights are copied into the model's dtype).",
        "",
        "| | |",
        "|:---|:---|",
        f"| world | {record['world']['description']} |",
        f"| data | {t['data']} |",
        f"| model | `{record['config_name']}` config, `cm2.model` of the checkpoint ({t['model_preset']}) |",
        f"| samples | {record['samples']:,} of the run's budget of {t['budget_samples']:,} |",
        f"| updates | {record['update']:,} (batch {t['batch_size']}) |",
        f"| wall time | {t['wall']} |",
        "",
        "**Limits.** It was trained and evaluated on the embedded world alone: procedurally generated houses, a "
        "CPU renderer and template instructions of a ~100-word vocabulary. It has seen neither Matterport3D scans "
        "nor R2R's free-form English, and its numbers do not carry over to them."
        + (
            " CM2-GT reads the ground-truth semantic map, so it needs one (the embedded world's, or MP3D's "
            "annotations) at every step."
            if record["name"].startswith("cm2_gt")
            else ""
        ),
        "",
        f"## Metrics: {record['metrics']['what']}",
        "",
        "| row | n | SR % (95 % CI) | OS % | SPL % | nDTW % | NE m | TL m |",
        "|:---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in record["metrics"]["rows"]:
        lo, hi = r["SR_95ci"]
        lines.append(
            f"| {r['row']} | {r['episodes']} | {100 * r['SR']:.1f} ({100 * lo:.1f}-{100 * hi:.1f}) | "
            f"{100 * r['OS']:.1f} | {100 * r['SPL']:.1f} | {100 * r['nDTW']:.1f} | {r['NE']:.2f} | {r['TL']:.2f} |"
        )
    lines += [
        "",
        f"Source: {', '.join(f'`{f}`' for f in record['metrics']['files'])}. Success = STOP within 3 m of the "
        "goal, at most 500 steps.",
        *controls_text(record),
        "",
        "## Commands",
        "",
        "```bash",
        "bash scripts/main_job.sh      # evaluates this model on val_unseen episodes of the default embedded world",
        "```",
        "",
        f"It was trained by `{t['command']}`, and made into this file by `{record['shipped_by']}`.",
        "",
    ]
    return "\n".join(lines)


def _relative(path: Path) -> str:
    return str(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path)


def ship(
    checkpoint_path: Path,
    name: str,
    metrics_paths: Sequence[Path],
    world: Path,
    wall: str,
    out_root: Path,
    controls_path: Path | None = None,
) -> Path:
    """Write ``<out_root>/<name>/`` (see the module docstring); returns the folder."""
    checkpoint = load_checkpoint_file(str(checkpoint_path))
    # Everything is checked before anything is written: the numbers must be the checkpoint's.
    metrics = [json.loads(path.read_text()) for path in metrics_paths]
    for path, m in zip(metrics_paths, metrics):
        check_evaluated_weights(m, name, weights_sha256(checkpoint), path)
    rows, hashes = [row for m in metrics for row in metric_rows(m)], split_hashes(world)
    shipped = shippable_checkpoint(checkpoint, torch.bfloat16)
    folder = out_root / name
    folder.mkdir(parents=True, exist_ok=True)
    weights = folder / f"{name}.pth"
    save_checkpoint(weights, shipped)
    extra, config = checkpoint["extra_state"], checkpoint["config"]
    record = {
        "name": name,
        "title": TITLES.get(name, name),
        "file": weights.name,
        "config_name": name,
        "overrides": [],
        "update": int(extra["update"]),
        "checkpoint_id": int(extra.get("checkpoint_id", 0)),
        "samples": int(extra.get("samples_seen", int(extra["update"]) * 8)),
        "parameters": sum(v.numel() for v in shipped["state_dict"].values() if v.is_floating_point()),
        "size_mb": weights.stat().st_size / 1e6,
        "weights_sha256": file_sha256(weights),
        "world": {
            "description": "the embedded world of `python -m experiments.run --budget large`: the default "
            "dataset's 30 houses (seed 0) plus 130 train-only houses; val_unseen (360 episodes, 4 houses) and "
            "test are the default dataset's, which `bash scripts/main_job.sh` generates",
            "split_sha256": hashes,
        },
        "training": {
            "data": "ground-truth maps and waypoints at the replayed reference poses of every train episode "
            "(13,680 episodes, 873,255 poses, 152 houses)",
            "model_preset": "cpu_small",
            "text_encoder": checkpoint.get("text_encoder", {}).get("name", "?"),
            "budget_samples": int(config["habitat_baselines"]["num_updates"])
            * int(config["cm2"]["train"]["batch_size"]),
            "batch_size": int(config["cm2"]["train"]["batch_size"]),
            "wall": wall,
            "command": f"bash scripts/large_run.sh --only {name}",
        },
        "metrics": {
            "what": "; ".join(dict.fromkeys(metrics_what(m) for m in metrics)),
            "files": [_relative(path) for path in metrics_paths],
            "rows": rows,
        },
        "shipped_by": f"python -m experiments.ship_model <checkpoint> --name {name} --metrics "
        + " ".join(path.name for path in metrics_paths),
    }
    if controls_path is not None:
        controls = json.loads(controls_path.read_text())
        record["controls"] = {
            "what": controls["what"],
            "file": _relative(controls_path),
            "rows": control_rows(controls),
        }
    atomic_write_json(folder / "model.json", record)
    atomic_write_text(folder / "MODEL_CARD.md", card_text(record))
    return folder


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--name", required=True, choices=sorted(TITLES))
    p.add_argument(
        "--metrics",
        type=Path,
        nargs="+",
        required=True,
        help="its numbers: an interim file, or the runner's results of its navigation rows",
    )
    p.add_argument("--controls", type=Path, help="the instruction controls of the same checkpoint")
    p.add_argument("--world", type=Path, default=Path("~/.cache/cm2-habitat/large/data").expanduser())
    p.add_argument("--wall", default="not recorded", help="the training's wall time, in words")
    p.add_argument("--out", type=Path, default=ROOT / "models")
    args = p.parse_args(argv)
    controls = args.controls.resolve() if args.controls else None
    folder = ship(
        args.checkpoint,
        args.name,
        [m.resolve() for m in args.metrics],
        args.world,
        args.wall,
        args.out,
        controls,
    )
    print(f"shipped {folder}: {', '.join(sorted(f.name for f in folder.iterdir()))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
