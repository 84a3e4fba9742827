"""The numbers of an interim look at a large-budget CM2-GT checkpoint (scripts/large_interim_eval.sh): per row
(the checkpoint on the spread val_unseen subset, and on the same episodes with shuffled instructions) SR with
its 95 % Wilson interval and the VLN-CE means; the large report's random and hand-crafted baselines on the very
same episodes; and CM2-GT minus every other row with a 95 % interval (two independent proportions).

    python scripts/large_interim_summary.py CHECKPOINT   # e.g. .../interim/ckpt.1.pth -> results/large/interim_cm2_gt_100k.json
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from habitat_extensions.utils import atomic_write_json

ROOT = Path(__file__).resolve().parents[1]
LARGE = Path(os.environ.get("CM2_LARGE_WORK", Path.home() / ".cache" / "cm2-habitat" / "large"))
INTERIM = LARGE / "interim"
MEANS = ("success", "oracle_success", "spl", "ndtw", "sdtw", "distance_to_goal", "path_length", "steps_taken")
BUDGET_STEPS = 500


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of k successes in n."""
    p, d = k / n, 1 + z * z / n
    centre, half = (p + z * z / (2 * n)) / d, z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, centre - half), min(1.0, centre + half)


def episode_metrics(folder: Path) -> dict[str, dict]:
    """episode id -> metrics of an evaluation folder's per-episode records (the last record of an episode)."""
    records: dict[str, dict] = {}
    for path in sorted(folder.glob("episodes_ckpt*_val_unseen.jsonl")):
        for line in path.read_text().splitlines():
            record = json.loads(line)
            records[str(record["episode_id"])] = record["metrics"]
    if not records:
        raise FileNotFoundError(
            f"no per-episode records in {folder}: run scripts/large_interim_eval.sh first"
        )
    return records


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


def main(checkpoint_path: Path) -> None:
    name = checkpoint_path.stem  # the evaluation folders' names (scripts/large_interim_eval.sh)
    checkpoint = torch.load(checkpoint_path, map_location="cpu", weights_only=False)
    update = int(checkpoint["extra_state"]["update"])
    samples = int(checkpoint["extra_state"].get("samples_seen", update * 8))
    rows = {
        kind: row(episode_metrics(INTERIM / f"eval_{name}_{kind}")) for kind in ("subset", "subset_shuffled")
    }
    ids = set(episode_metrics(INTERIM / f"eval_{name}_subset"))
    baselines = {}
    for agent in ("random", "handcrafted"):
        report = json.loads((ROOT / "results" / "large" / "runs" / "large" / f"{agent}.json").read_text())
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
    out = {
        "what": f"interim: the large CM2-GT run's {name} (update {update:,} = {samples:,} samples) on a spread subset "
        "of val_unseen at the 500-step budget; control = the same episodes with instructions of other paths",
        "subset": f"{n1} val_unseen episodes over its houses (experiments.cm2_runs.select_spread of the large "
        "evaluation subset)",
        "rows": {f"eval_{name}_{kind}": r for kind, r in rows.items()},
        "baselines_on_the_same_episodes": baselines,
        "cm2_gt_minus": differences,
    }
    target = ROOT / "results" / "large" / f"interim_cm2_gt_{samples // 1000}k.json"
    atomic_write_json(target, out, indent=1)
    print(target)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
