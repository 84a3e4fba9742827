"""Benchmark of the embedded world: stepping + rendering, geodesics, house generation.

Measures steps/s with RGB + depth + semantic at 256x256 (a) on the raw simulator, (b) through habitat.Env
(VLN-v0 task with distance_to_goal / success / spl), (c) in a habitat VectorEnv of 2 worker processes
(cm2_habitat.envs.CM2Env, the wrapper the trainer and evaluation use);
geodesic queries/s with a cached and an uncached goal; houses generated + written per second.

Usage: python benchmarks/bench_world.py [--steps 600] [--out benchmarks/results/world.json]
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from habitat_extensions.utils import atomic_write_json

SIZE = 256


def _config(scene: str, size: int = SIZE) -> Any:
    from habitat.config.default import get_config

    s = "habitat.simulator.agents.main_agent.sim_sensors"
    return get_config(
        "benchmark/nav/vln_r2r.yaml",
        overrides=[
            "habitat.simulator.type=CM2Embedded-v0",
            f"habitat.simulator.scene={scene}",
            f"+habitat/simulator/sim_sensors@{s}.semantic_sensor=semantic_sensor",
            *(
                f"{s}.{k}_sensor.{d}={size}"
                for k in ("rgb", "depth", "semantic")
                for d in ("width", "height")
            ),
            "habitat.task.measurements.success.success_distance=3.0",
        ],
    )


def _dataset(glb: str, n: int = 8, scene_id: str | None = None) -> Any:
    """``n`` episodes between random navigable points 3-10 m apart on the embedded house ``glb``, stored with
    ``scene_id`` (default: ``glb``; bench_habitat_sim names the habitat-sim export of the same house)."""
    from habitat.core.dataset import Dataset
    from habitat.tasks.nav.nav import NavigationGoal
    from habitat.tasks.vln.vln import InstructionData, VLNEpisode

    from habitat_extensions.embedded.worlds.navigation import GridPathfinder
    from habitat_extensions.embedded.worlds.scene_files import load_house

    pf = GridPathfinder.from_house(load_house(glb), seed=0)
    eps = []
    while len(eps) < n:
        a, b = pf.get_random_navigable_point(), pf.get_random_navigable_point()
        if 3.0 < pf.geodesic_distance(a, b) < 10.0:
            eps.append(
                VLNEpisode(
                    episode_id=str(len(eps)),
                    scene_id=scene_id or glb,
                    start_position=a.tolist(),
                    start_rotation=[0.0, 0.0, 0.0, 1.0],
                    goals=[NavigationGoal(position=b.tolist(), radius=3.0)],
                    reference_path=[a.tolist(), b.tolist()],
                    instruction=InstructionData(instruction_text="go to the kitchen"),
                    trajectory_id=len(eps),
                )
            )
    ds = Dataset()
    ds.episodes = eps
    return ds


def _make_rl_env(config: Any, glb: str) -> Any:
    """VectorEnv worker factory: the project's own RLEnv wrapper; registers the simulator in the worker
    (registrations are not inherited)."""
    import habitat_extensions.embedded.simulator  # noqa: F401
    from cm2_habitat.envs import CM2Env

    return CM2Env(config=config, dataset=_dataset(glb))


_ACTIONS = np.array([1, 1, 1, 2, 1, 1, 3])


def bench_raw(glb: str, steps: int) -> float:
    import habitat_extensions.embedded.simulator as simmod

    sim = simmod.EmbeddedSimulator(config=_config(glb).habitat.simulator)
    sim.reset()
    for a in _ACTIONS[:5]:
        sim.step(int(a))
    t = time.perf_counter()
    for i in range(steps):
        sim.step(int(_ACTIONS[i % len(_ACTIONS)]))
    rate = steps / (time.perf_counter() - t)
    sim.close()
    return rate


def bench_env(glb: str, steps: int) -> float:
    import habitat

    import habitat_extensions.embedded.simulator  # noqa: F401

    with habitat.Env(_config(glb), _dataset(glb)) as env:
        env.reset()
        n, t = 0, time.perf_counter()
        for i in range(steps):
            if env.episode_over:
                env.reset()
            env.step(int(_ACTIONS[i % len(_ACTIONS)]))
            n += 1
        return n / (time.perf_counter() - t)


def bench_vector(glb: str, steps: int, n_envs: int = 2) -> float:
    import habitat

    cfg = _config(glb)
    venv = habitat.VectorEnv(make_env_fn=_make_rl_env, env_fn_args=[(cfg, glb)] * n_envs)
    try:
        venv.reset()
        for _ in range(5):
            venv.step([1] * n_envs)
        t = time.perf_counter()
        for i in range(steps):
            venv.step([int(_ACTIONS[(i + k) % len(_ACTIONS)]) for k in range(n_envs)])
        return steps * n_envs / (time.perf_counter() - t)
    finally:
        venv.close()


def bench_geodesic(glb: str, n: int) -> tuple[float, float]:
    from habitat_extensions.embedded.worlds.navigation import GridPathfinder
    from habitat_extensions.embedded.worlds.scene_files import load_house

    pf = GridPathfinder.from_house(load_house(glb), seed=1)
    pts = [pf.get_random_navigable_point() for _ in range(n + 1)]
    goal = pts[0]
    pf.geodesic_distance(pts[1], goal)
    t = time.perf_counter()
    for p in pts[1:]:
        pf.geodesic_distance(p, goal)
    cached = n / (time.perf_counter() - t)
    m = max(n // 10, 5)
    t = time.perf_counter()
    for k in range(m):
        pf._fields.clear()  # a fresh goal set each query: the fast-marching field is recomputed
        pf.geodesic_distance(pts[k + 1], pts[(k + 7) % n + 1] + np.float32(0.001 * k))
    uncached = m / (time.perf_counter() - t)
    return cached, uncached


def bench_generation(n: int) -> float:
    from habitat_extensions.embedded.worlds.house import generate_house
    from habitat_extensions.embedded.worlds.scene_files import write_scene

    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        for seed in range(100, 100 + n):
            write_scene(generate_house(seed), d)
        return n / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--out", default="benchmarks/results/world.json")
    ap.add_argument("--skip-vector", action="store_true")
    args = ap.parse_args()

    from habitat_extensions.embedded.worlds.house import generate_house
    from habitat_extensions.embedded.worlds.scene_files import write_scene

    with tempfile.TemporaryDirectory() as d:
        glb = str(write_scene(generate_house(1), d))
        results: dict[str, Any] = {
            "raw_sim_steps_per_s": bench_raw(glb, args.steps),
            "habitat_env_steps_per_s": bench_env(glb, args.steps),
        }
        if not args.skip_vector:
            results["vector_env_2proc_steps_per_s"] = bench_vector(glb, args.steps // 2)
        cached, uncached = bench_geodesic(glb, 2000)
        results["geodesic_queries_per_s_cached_goal"] = cached
        results["geodesic_queries_per_s_uncached_goal"] = uncached
        results["houses_generated_and_written_per_s"] = bench_generation(10)
    meta = {
        "sensors": f"rgb+depth+semantic {SIZE}x{SIZE}",
        "cpu_count": os.cpu_count(),
        "load_avg_1m_at_end": os.getloadavg()[0],
        "python": platform.python_version(),
        "note": "shared machine: other processes were running; numbers are indicative",
    }
    width = max(len(k) for k in results)
    for k, v in results.items():
        print(f"{k:<{width}}  {v:10.1f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, {"results": results, "meta": meta})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
