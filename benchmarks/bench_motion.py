"""Benchmark of the embedded world's motion: what a forward step costs, and how close it moves to habitat-sim's.

For one generated house, today's tree and a baseline commit (``git archive``, first on PYTHONPATH), each in a
fresh process, interleaved:
- ms per ``try_step`` of one forward step (0.25 m, any heading) from random navigable points, free moves and
  blocked ones apart (a blocked move is where the slide is solved);
- with habitat_sim importable, parity with habitat-sim's navmesh ``try_step`` (the house exported by today's
  tree, so both trees meet the same navmesh): blocked moves near obstacles within 1 / 5 cm, and 24 random
  walks of 200 actions (forward, 15-degree turns) stepped on both pathfinders;
- with habitat_sim importable, also today's tree moving on that navmesh (the navmesh beside a scene:
  ``worlds.navmesh``'s port of habitat-sim's tryStep), the same rows.

Usage: python benchmarks/bench_motion.py [--baseline badbac9] [--repeats 2] [--out benchmarks/results/motion.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_common import ROOT, baseline_tree, load_average, medians, run_child

from habitat_extensions.utils import atomic_write_json

HOUSE_SEED = 5
STEP = 0.25
TURN = math.radians(15.0)


def _house():
    from habitat_extensions.embedded.worlds.house import generate_house

    return generate_house(HOUSE_SEED, min_rooms=5, max_rooms=7)


def _moves(pf: Any, n: int, near_obstacles: bool, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    pf.seed(seed)
    moves = []
    while len(moves) < n:
        p = np.asarray(pf.get_random_navigable_point(), dtype=np.float64)
        if near_obstacles and pf.distance_to_closest_obstacle(p, 0.5) > 0.3:
            continue
        heading = rng.uniform(-math.pi, math.pi)
        moves.append((p, p + STEP * np.array([math.cos(heading), 0.0, math.sin(heading)])))
    return moves


def _cost(pf: Any) -> dict[str, float]:
    free, blocked = [], []
    for p, e in _moves(pf, 3000, near_obstacles=False, seed=0):
        start = time.perf_counter()
        q = pf.try_step(p, e)
        ms = (time.perf_counter() - start) * 1000
        (blocked if np.linalg.norm(np.asarray(q, dtype=np.float64) - e) > 1e-3 else free).append(ms)
    return {
        "ms_free_move": float(np.mean(free)),
        "ms_blocked_move": float(np.mean(blocked)),
        "blocked_fraction": len(blocked) / (len(free) + len(blocked)),
    }


def _parity(pf: Any, navmesh: str) -> dict[str, float]:
    import habitat_sim

    hpf = habitat_sim.nav.PathFinder()
    if not hpf.load_nav_mesh(navmesh):
        raise RuntimeError(f"habitat-sim could not load {navmesh}")
    errors = []
    for p, e in _moves(pf, 6000, near_obstacles=True, seed=1):
        qe = np.asarray(pf.try_step(p, e), dtype=np.float64)
        qh = np.asarray(hpf.try_step(p.astype(np.float32), e.astype(np.float32)), dtype=np.float64)
        if max(np.linalg.norm(qe - e), np.linalg.norm(qh - e)) > 1e-3:
            errors.append(float(np.linalg.norm((qe - qh)[[0, 2]])))
    worst, within = [], []
    rng = np.random.default_rng(7)
    pf.seed(3)
    for _ in range(24):
        start = np.asarray(pf.get_random_navigable_point(), dtype=np.float64)
        ph, pe, heading = start.copy(), start.copy(), rng.uniform(-math.pi, math.pi)
        walk = []
        for action in rng.choice([1, 1, 1, 2, 3], size=200):
            if action == 1:
                ahead = STEP * np.array([math.cos(heading), 0.0, math.sin(heading)])
                ph = np.asarray(
                    hpf.try_step(ph.astype(np.float32), (ph + ahead).astype(np.float32)), np.float64
                )
                pe = np.asarray(pf.try_step(pe, pe + ahead), dtype=np.float64)
            else:
                heading += TURN if action == 2 else -TURN
            walk.append(float(np.linalg.norm((ph - pe)[[0, 2]])))
        worst.append(max(walk))
        within.append(float(np.mean(np.asarray(walk) <= 0.01)))
    errors_a = np.asarray(errors)
    return {
        "blocked_moves": len(errors),
        "blocked_within_1cm": float(np.mean(errors_a <= 0.01)),
        "blocked_within_5cm": float(np.mean(errors_a <= 0.05)),
        "walk_steps_within_1cm": float(np.mean(within)),
        "walks_within_1cm_throughout": float(np.mean(np.asarray(worst) <= 0.01)),
        "walk_median_worst_cm": float(np.median(worst) * 100),
    }


def child(navmesh: str | None, on_navmesh: bool) -> None:
    from habitat_extensions.embedded.worlds.navigation import GridPathfinder, NavGrid

    pf = GridPathfinder(NavGrid.from_house(_house()))
    if on_navmesh:
        from habitat_extensions.embedded.worlds.navmesh import DetourNavMesh

        pf.navmesh = DetourNavMesh.load(navmesh)
    result = _cost(pf)
    if navmesh:
        result.update(_parity(pf, navmesh))
    print("RESULT " + json.dumps(result))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--baseline", default="badbac9", help="commit to compare with ('' for none)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", default="benchmarks/results/motion.json")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--navmesh", default="", help=argparse.SUPPRESS)
    parser.add_argument("--on-navmesh", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.navmesh or None, args.on_navmesh)
        return

    from habitat_extensions.embedded.habitat_sim_export import compute_navmesh, habitat_sim_available

    with tempfile.TemporaryDirectory(prefix="cm2_bench_motion_") as tmp:
        work = Path(tmp)
        navmesh = ""
        if habitat_sim_available():
            navmesh = str(compute_navmesh(_house(), work / "house.navmesh"))
        trees: dict[str, tuple[Path | None, list[str]]] = {"today": (None, [])}
        if navmesh:
            trees["today on the navmesh"] = (None, ["--on-navmesh"])
        if args.baseline:
            trees[f"baseline {args.baseline}"] = (baseline_tree(args.baseline, work / "baseline"), [])
        runs: dict[str, dict[str, list[dict]]] = {"motion": {name: [] for name in trees}}
        for _ in range(args.repeats):
            for name, (tree, extra) in trees.items():
                proc = run_child(__file__, tree, ROOT, ["--child", "--navmesh", navmesh, *extra], threads=1)
                line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))
                runs["motion"][name].append(json.loads(line.removeprefix("RESULT ")))
    keys = list(next(iter(runs["motion"].values()))[0])
    table = medians(runs, tuple(keys))["motion"]
    print(f"embedded motion, house seed {HOUSE_SEED}, {args.repeats} repeat(s), load {load_average()}")
    print(f"{'':<22}" + "".join(f"{name:>22}" for name in table))
    for key in keys:
        print(f"{key:<28}" + "".join(f"{row[f'median_{key}']:>14.4f}        " for row in table.values()))
    if not navmesh:
        print("(habitat_sim is not installed: no parity rows)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, {"house_seed": HOUSE_SEED, "habitat_sim": bool(navmesh), "results": table})
    print(f"wrote {out}")


if __name__ == "__main__":
    sys.exit(main())
