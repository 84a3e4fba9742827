"""What the A/B benchmarks share: a small generated world, a baseline commit's source tree, a child process of
one tree, and timers that wrap functions. The machine is shared and noisy, so every benchmark measures today's
tree and the baseline's interleaved in one run, each in a fresh process.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def prepare_world(work: Path, data: Path | None, scenes: int, episodes_per_scene: int) -> Path:
    """``work/cwd`` with ``data/datasets`` and ``data/scene_datasets`` (a generated world, or ``data``'s), the
    folder the configs' relative data paths resolve in."""
    if data is None:
        data = work / "data"
        generate = [sys.executable, "-m", "habitat_extensions.embedded.datasets.generate", "--out", str(data)]
        generate += [
            "--scenes",
            str(scenes),
            "--episodes-per-scene",
            str(episodes_per_scene),
            "--no-progress",
        ]
        proc = subprocess.run(generate, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f"generating the benchmark world failed:\n{proc.stderr[-4000:]}")
    cwd = work / "cwd"
    (cwd / "data").mkdir(parents=True, exist_ok=True)
    for name in ("datasets", "scene_datasets"):
        (cwd / "data" / name).symlink_to(Path(data).resolve() / name)
    return cwd


def baseline_tree(commit: str, dest: Path) -> Path:
    """The source tree of ``commit`` (``git archive``), put first on a child's PYTHONPATH."""
    dest.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", commit], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive.stdout, check=True)
    return dest


def run_child(
    script: str, tree: Path | None, cwd: Path, args: list[str], threads: int | None = None
) -> subprocess.CompletedProcess:
    """``script`` with ``args`` in a fresh process in ``cwd``; ``tree``: a source tree first on PYTHONPATH (the
    baseline), None for today's; ``threads``: OMP_NUM_THREADS (None: unset, the code picks its own)."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    if tree is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(tree), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, script, *args], cwd=cwd, env=env, capture_output=True, text=True, check=False
    )
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} ({tree or 'today'}) failed:\n{proc.stderr[-4000:]}")
    return proc


def medians(groups: dict[str, dict[str, list[dict]]], rates: tuple[str, ...]) -> dict[str, dict[str, dict]]:
    """Repeated measurements ``{group: {row: [run, ...]}}`` -> ``{group: {row: {"median_<rate>": ..., "runs":
    [...]}}}`` for each name in ``rates`` (a key of every run)."""
    return {
        group: {
            row: {**{f"median_{r}": statistics.median(m[r] for m in runs) for r in rates}, "runs": runs}
            for row, runs in rows.items()
        }
        for group, rows in groups.items()
    }


def load_average() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


class Timers:
    """Milliseconds spent in wrapped functions, per name."""

    def __init__(self) -> None:
        self.ms: dict[str, list[float]] = defaultdict(list)

    def wrap(self, name: str, fn: Callable) -> Callable:
        def timed(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.ms[name].append((time.perf_counter() - start) * 1000)

        return timed

    def patch(self, owner: Any, attr: str, name: str) -> None:
        """Replace ``owner.attr`` by its timed self (a class's method times every instance)."""
        setattr(owner, attr, self.wrap(name, getattr(owner, attr)))

    def per_step(self, name: str, steps: int) -> float:
        return sum(self.ms.get(name, [])) / max(steps, 1)
