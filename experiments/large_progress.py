"""The large run's training progress as ``results/large/progress_<variant>.json`` (for a run that outlives
sessions: the checkpoints stay outside the work tree, this record goes in the repository).

    python -m experiments.large_progress [--variant model_cm2_gt] [--work ~/.cache/cm2-habitat/large/work]
        [--session "NAME: ..."] [--machine "..."] [--restarted "why the run began again at update 0"]

It keeps the losses every 100 updates (the last record of each update: a resumed run rewrites its tail), the
checkpoint files, and one line per session: ``--session`` adds a line, or replaces the last one when it names the
same session (the first word). ``--restarted`` moves the record so far under ``previous_runs`` (with the reason)
before writing the new run's. Written atomically, with ``results/large/figures/progress_<variant>.png``: the
losses of this run and of the previous ones against the training samples (a running median of
``SMOOTHING`` records, as one record is one batch's loss), from the first full window on (the first records'
~760 would flatten the rest).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from experiments.figures import learning_curves_png
from habitat_extensions.utils import atomic_write_json

ROOT = Path(__file__).resolve().parents[1]
RUN_KEYS = ("machine", "work_folder", "sessions", "updates_done", "samples_done", "checkpoint_files")
SMOOTHING = 10  # records (1,000 updates) per running median in the figure
CURVES = {"loss": "train/loss", "loss_waypoint": "train/loss_waypoint"}  # record key -> figures' tag


def work_folder(work: Path, variant: str) -> Path:
    """The newest ``<work>/<variant>-<hash>`` folder (the experiment runner's)."""
    folders = sorted(work.glob(f"{variant}-*"), key=lambda p: p.stat().st_mtime)
    if not folders:
        raise FileNotFoundError(f"no {variant}-* run folder under {work}")
    return folders[-1]


def loss_records(folder: Path) -> dict[int, dict[str, Any]]:
    """The last record of each update in ``tb/losses.jsonl``."""
    path = folder / "tb" / "losses.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"{path} (the run's loss log) does not exist")
    records = {}
    for line in path.read_text().splitlines():
        if line.strip():
            record = json.loads(line)
            records[int(record["update"])] = record
    return records


def smoothed_curves(records: list[dict[str, Any]], batch_size: int) -> dict[str, list[list[float]]]:
    """``[[samples, median of this and the SMOOTHING - 1 losses before], ...]`` per tag of :data:`CURVES`, from
    the SMOOTHING-th record on."""
    samples = [float(r["update"]) * batch_size for r in records]
    curves = {}
    for key, tag in CURVES.items():
        values = np.asarray([float(r[key]) for r in records])
        curves[tag] = [
            [samples[i], float(np.median(values[i + 1 - SMOOTHING : i + 1]))]
            for i in range(SMOOTHING - 1, len(values))
        ]
    return curves


def progress_figure(progress: dict[str, Any], batch_size: int, path: Path) -> str | None:
    """The losses of the run and of each previous run (:func:`smoothed_curves`) as one PNG."""
    runs = {
        f"previous run {i + 1} ({run.get('updates_done', 0):,} updates)": run["losses_every_100_updates"]
        for i, run in enumerate(progress.get("previous_runs", []))
    }
    runs[f"this run ({progress['updates_done']:,} updates)"] = progress["losses_every_100_updates"]
    curves = {name: smoothed_curves(records, batch_size) for name, records in runs.items() if records}
    return learning_curves_png(curves, path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variant", default="model_cm2_gt")
    p.add_argument("--work", type=Path, default=Path.home() / ".cache" / "cm2-habitat" / "large" / "work")
    p.add_argument("--out", type=Path, default=ROOT / "results" / "large")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--session", default=None, help="this session's line")
    p.add_argument("--machine", default=None, help="the machine the run now trains on")
    p.add_argument("--restarted", default=None, help="the run began again at update 0: why")
    args = p.parse_args(argv)

    folder = work_folder(args.work.expanduser(), args.variant)
    records = loss_records(folder)
    out = args.out / f"progress_{args.variant}.json"
    progress: dict[str, Any] = json.loads(out.read_text()) if out.is_file() else {}
    if args.restarted:
        previous = {k: v for k, v in progress.items() if k in (*RUN_KEYS, "losses_every_100_updates")}
        progress["previous_runs"] = [
            *progress.get("previous_runs", []),
            {**previous, "why_it_ended": args.restarted},
        ]
        progress["sessions"] = []
    sessions = list(progress.get("sessions", []))
    if args.session:
        same = sessions and sessions[-1].split()[0] == args.session.split()[0]
        sessions = [*sessions[:-1], args.session] if same else [*sessions, args.session]
    done = max(records) + 1
    home = str(Path.home())
    progress.update(
        {
            "machine": args.machine or progress.get("machine"),
            "work_folder": str(folder).replace(home, "~"),
            "sessions": sessions,
            "updates_done": done,
            "samples_done": done * args.batch_size,
            "checkpoint_files": sorted(p.name for p in (folder / "checkpoints").glob("*.pth")),
            "losses_every_100_updates": [
                {k: round(v, 4) if isinstance(v, float) else v for k, v in records[u].items()}
                for u in sorted(records)
                if u % 100 == 0
            ],
        }
    )
    atomic_write_json(out, progress)
    figure = progress_figure(progress, args.batch_size, args.out / "figures" / f"progress_{args.variant}.png")
    print(f"{out}: {done:,} updates, checkpoints {progress['checkpoint_files']}; {figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
