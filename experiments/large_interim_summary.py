"""The numbers of an interim look at a large-budget CM2-GT checkpoint (``python -m experiments.large_interim_eval``): per row
(the checkpoint on the spread val_unseen subset, and on the same episodes with shuffled instructions) SR with
its 95 % Wilson interval and the VLN-CE means; the large report's random and hand-crafted baselines on the very
same episodes; and CM2-GT minus every other row with a 95 % interval (two independent proportions). Then the
picture of every interim so far, ``results/large/figures/interim_sr.png``: SR with its interval against the
training samples, per run, for CM2-GT and its no-language control, over the baselines' SR.

    python -m experiments.large_interim_summary CHECKPOINT   # e.g. .../interim/ckpt.1.pth -> results/large/interim_cm2_gt_100k.json
    python -m experiments.large_interim_summary --figure     # the picture only

The run is the training run's number in ``progress_model_cm2_gt.json`` (1 + its previous runs): the first run's
files are ``interim_cm2_gt_<samples>k.json``, a later run's ``interim_cm2_gt_run<n>_<samples>k.json``. A file
without a ``run`` key is the first run's.
"""

from __future__ import annotations

import json
import math
import os
import re
import sys
from pathlib import Path

import torch

from experiments import instruction_controls
from experiments.baselines import DataPaths
from experiments.cm2_runs import StageError, read_eval_output
from experiments.figures import interim_sr_png
from experiments.paired_stats import wilson
from habitat_extensions.utils import atomic_write_bytes, atomic_write_json

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results" / "large"
LARGE = Path(os.environ.get("CM2_LARGE_WORK", Path.home() / ".cache" / "cm2-habitat" / "large"))
INTERIM = LARGE / "interim"
MEANS = ("success", "oracle_success", "spl", "ndtw", "sdtw", "distance_to_goal", "path_length", "steps_taken")
BUDGET_STEPS = 500


def split_file(large: Path = LARGE) -> Path:
    """The large world's episodes, with ``{split}`` (the dataset the large run generates)."""
    return Path(DataPaths(large / "data").data_path())


def episode_metrics(folder: Path) -> dict[str, dict]:
    """episode id -> metrics of an evaluation folder's per-episode records (every local rank's)."""
    try:
        episodes = read_eval_output(folder, "val_unseen")["episodes"]
    except StageError as err:
        raise FileNotFoundError(f"{err}: run python -m experiments.large_interim_eval first") from err
    return {e["episode_id"]: e["metrics"] for e in episodes}


def row(metrics: dict[str, dict]) -> dict:
    n = len(metrics)
    successes = sum(round(float(m["success"])) for m in metrics.values())
    means = {
        k: sum(float(m[k]) for m in metrics.values()) / n
        for k in MEANS
        if all(k in m for m in metrics.values())
    }
    stopped = sum(1 for m in metrics.values() if float(m.get("steps_taken", BUDGET_STEPS)) < BUDGET_STEPS)
    return {"episodes": n, "successes": successes, "SR_95ci": wilson(successes, n), "stopped_before_500": stopped,
            **means}  # fmt: skip


def run_number(results: Path = RESULTS) -> int:
    """The training run now under way: 1 + the previous runs its progress record keeps."""
    progress = results / "progress_model_cm2_gt.json"
    if not progress.is_file():
        return 1
    return 1 + len(json.loads(progress.read_text()).get("previous_runs", []))


def interim_file(results: Path, run: int, samples: int) -> Path:
    tag = f"{samples // 1000}k" if run == 1 else f"run{run}_{samples // 1000}k"
    return results / f"interim_cm2_gt_{tag}.json"


def interim_points(results: Path = RESULTS) -> list[dict]:
    """One point per interim file: run, samples, and per row (CM2-GT, its control, the random baseline) the
    SR and its 95 % interval, sorted by run and samples."""
    points = []
    for path in results.glob("interim_cm2_gt_*k.json"):
        record = json.loads(path.read_text())
        samples = record.get("samples") or int(re.search(r"(\d+)k\.json$", path.name).group(1)) * 1000
        rows = {}
        for name, r in record["rows"].items():
            kind = "control" if name.endswith("_shuffled") else "cm2_gt"
            rows[kind] = (r["successes"] / r["episodes"], *r["SR_95ci"])
        random = record["baselines_on_the_same_episodes"]["random"]
        rows["random"] = (random["successes"] / random["episodes"], *random["SR_95ci"])
        points.append({"run": int(record.get("run", 1)), "samples": int(samples), "rows": rows})
    return sorted(points, key=lambda p: (p["run"], p["samples"]))


def interim_figure(results: Path = RESULTS) -> str | None:
    """``figures/interim_sr.png`` of :func:`interim_points`; None when there is no interim yet."""
    return interim_sr_png(interim_points(results), results / "figures" / "interim_sr.png")


def main(checkpoint_path: Path) -> None:
    name = checkpoint_path.stem  # the evaluation folders' names (experiments.large_interim_eval)
    checkpoint = torch.load(checkpoint_path, map_location="cpu", weights_only=False)
    update = int(checkpoint["extra_state"]["update"])
    samples = int(checkpoint["extra_state"].get("samples_seen", update * 8))
    rows = {
        kind: row(episode_metrics(INTERIM / f"eval_{name}_{kind}")) for kind in ("subset", "subset_shuffled")
    }
    ids = set(episode_metrics(INTERIM / f"eval_{name}_subset"))
    baselines = {}
    for agent in ("random", "handcrafted"):
        report = json.loads((RESULTS / "runs" / "large" / f"{agent}.json").read_text())
        episodes = [e for e in report["splits"]["val_unseen"]["episodes"] if str(e["episode_id"]) in ids]
        k = sum(round(float(e["metrics"]["success"])) for e in episodes)
        baselines[agent] = {
            "episodes": len(episodes),
            "successes": k,
            "SR_95ci": wilson(k, len(episodes)),
            "oracle_success": sum(e["metrics"]["oracle_success"] for e in episodes) / len(episodes),
        }
    main_row = rows["subset"]
    p1, n1 = main_row["successes"] / main_row["episodes"], main_row["episodes"]
    differences = {}
    for other, r in [*baselines.items(), (f"eval_{name}_subset_shuffled", rows["subset_shuffled"])]:
        p2, n2 = r["successes"] / r["episodes"], r["episodes"]
        se = math.sqrt(p1 * (1 - p1) / n1 + p2 * (1 - p2) / n2)
        differences[other] = {"SR_difference": p1 - p2, "95ci": (p1 - p2 - 1.96 * se, p1 - p2 + 1.96 * se)}
    run = run_number()
    out = {
        "run": run,
        "samples": samples,
        "what": f"interim: the large CM2-GT run's {name} (update {update:,} = {samples:,} samples) on a spread subset "
        "of val_unseen at the 500-step budget; control = the same episodes with instructions of other paths",
        "subset": f"{n1} val_unseen episodes over its houses (experiments.cm2_runs.select_spread of the large "
        "evaluation subset)",
        "rows": {f"eval_{name}_{kind}": r for kind, r in rows.items()},
        "baselines_on_the_same_episodes": baselines,
        "cm2_gt_minus": differences,
    }
    target = interim_file(RESULTS, run, samples)
    atomic_write_json(target, out, indent=1)
    print(target)
    print(json.dumps(out, indent=1))
    print(interim_figure())


def controls_file(results: Path, run: int, samples: int) -> Path:
    return interim_file(results, run, samples).with_name(
        interim_file(results, run, samples).name.replace("interim_", "controls_")
    )


def controls(checkpoint_path: Path) -> Path:
    """The instruction controls of ``checkpoint_path`` (``experiments.large_interim_eval --controls``): every
    row's SR split by the named object's uniqueness and by house, each against the true instructions (paired),
    with the object-search agent's rows; ``results/large/controls_cm2_gt_<samples>k.json`` and the per-episode
    successes of every row beside it (``.jsonl``)."""
    name = checkpoint_path.stem
    checkpoint = torch.load(checkpoint_path, map_location="cpu", weights_only=False)
    update = int(checkpoint["extra_state"]["update"])
    samples = int(checkpoint["extra_state"].get("samples_seen", update * 8))
    kinds = ("subset", "subset_shuffled", *instruction_controls.KINDS)
    successes = {
        kind: {
            e: bool(round(float(m["success"])))
            for e, m in episode_metrics(INTERIM / f"eval_{name}_{kind}").items()
        }
        for kind in kinds
    }
    split = "val_unseen"
    facts = [json.loads(line) for line in (INTERIM / f"facts_{split}.jsonl").read_text().splitlines()]
    search = [
        json.loads(line) for line in (INTERIM / f"object_search_{split}.jsonl").read_text().splitlines()
    ]
    for key, row_name in (
        ("success_nearest", "object_search_nearest"),
        ("success_random", "object_search_random"),
    ):
        successes[row_name] = {str(r["episode_id"]): bool(r[key]) for r in search}
    summary = instruction_controls.summarize(successes, facts, reference="subset")
    run = run_number()
    target = controls_file(RESULTS, run, samples)
    out = {
        "run": run,
        "samples": samples,
        "what": f"instruction controls of the large CM2-GT run's {name} (update {update:,} = {samples:,} samples) "
        "on the interim val_unseen episodes at the 500-step budget; rows as in experiments.instruction_controls",
        **summary,
    }
    atomic_write_json(target, out, indent=1)
    records = instruction_controls.success_records(successes)
    atomic_write_bytes(target.with_suffix(".jsonl"), "".join(json.dumps(r) + "\n" for r in records).encode())
    print(target)
    return target


if __name__ == "__main__":
    if sys.argv[1:] == ["--figure"]:
        print(interim_figure())
    elif sys.argv[1:2] == ["--controls"]:
        controls(Path(sys.argv[2]))
    else:
        main(Path(sys.argv[1]))
