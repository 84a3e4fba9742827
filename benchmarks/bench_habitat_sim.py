"""Benchmark: habitat-sim (Sim-v0 on the exported house) against the embedded simulator, side by side in one run.

The same house (seed 1), the same three cameras (RGB + depth + semantic, 256x256), the same episodes and actions,
measured (a) through habitat.Env (VLN-v0 with the stock measures) and (b) through a habitat VectorEnv of 2 worker
processes running cm2_habitat.envs.CM2Env (the wrapper the trainer and evaluation use). habitat-sim renders on
the CPU here (Mesa llvmpipe, gpu_device_id=-1); its start-up (renderer and shader compilation) is timed apart.

Usage: python benchmarks/bench_habitat_sim.py [--steps 400] [--out benchmarks/results/habitat_sim.json]
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from habitat_extensions.utils import atomic_write_json

SIZE = 256
ACTIONS = np.array([1, 1, 1, 2, 1, 1, 3])
BACKENDS = ("CM2Embedded-v0", "Sim-v0")


def _config(sim_type: str, scene: str) -> Any:
    from habitat.config.default import get_config

    s = "habitat.simulator.agents.main_agent.sim_sensors"
    return get_config(
        "benchmark/nav/vln_r2r.yaml",
        overrides=[
            f"habitat.simulator.type={sim_type}",
            f"habitat.simulator.scene={scene}",
            "habitat.simulator.habitat_sim_v0.gpu_device_id=-1",
            "habitat.simulator.default_agent_navmesh=False",
            f"+habitat/simulator/sim_sensors@{s}.semantic_sensor=semantic_sensor",
            *(
                f"{s}.{k}_sensor.{d}={SIZE}"
                for k in ("rgb", "depth", "semantic")
                for d in ("width", "height")
            ),
            "habitat.task.measurements.success.success_distance=3.0",
        ],
    )


def _dataset(embedded_glb: str, scene_id: str, n: int = 8) -> Any:
    """Episodes sampled on the embedded house, stored with ``scene_id`` (either backend's file)."""
    from bench_world import _dataset as random_episodes  # (benchmarks/ is on sys.path, also in the workers)

    return random_episodes(embedded_glb, n, scene_id)


def _make_rl_env(config: Any, embedded_glb: str, scene_id: str) -> Any:
    import habitat_extensions.embedded.simulator  # noqa: F401  (registers CM2Embedded-v0 in the worker)
    from cm2_habitat.envs import CM2Env

    return CM2Env(config=config, dataset=_dataset(embedded_glb, scene_id))


def bench_env(sim_type: str, scene: str, embedded_glb: str, steps: int) -> dict[str, float]:
    import habitat

    import habitat_extensions.embedded.simulator  # noqa: F401

    t0 = time.perf_counter()
    with habitat.Env(_config(sim_type, scene), _dataset(embedded_glb, scene)) as env:
        env.reset()
        startup = time.perf_counter() - t0
        n, t = 0, time.perf_counter()
        for i in range(steps):
            if env.episode_over:
                env.reset()
            env.step(int(ACTIONS[i % len(ACTIONS)]))
            n += 1
        return {"startup_s": startup, "steps_per_s": n / (time.perf_counter() - t)}


def bench_vector(
    sim_type: str, scene: str, embedded_glb: str, steps: int, n_envs: int = 2
) -> dict[str, float]:
    import habitat

    cfg = _config(sim_type, scene)
    t0 = time.perf_counter()
    venv = habitat.VectorEnv(
        make_env_fn=_make_rl_env, env_fn_args=[(copy.deepcopy(cfg), embedded_glb, scene)] * n_envs
    )
    try:
        venv.reset()
        startup = time.perf_counter() - t0
        for _ in range(5):
            venv.step([1] * n_envs)
        t = time.perf_counter()
        for i in range(steps):
            venv.step([int(ACTIONS[(i + k) % len(ACTIONS)]) for k in range(n_envs)])
        return {"startup_s": startup, "steps_per_s": steps * n_envs / (time.perf_counter() - t)}
    finally:
        venv.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--out", default="benchmarks/results/habitat_sim.json")
    ap.add_argument("--skip-vector", action="store_true")
    args = ap.parse_args()

    from habitat_extensions.embedded.habitat_sim_export import export_house
    from habitat_extensions.embedded.worlds.house import generate_house
    from habitat_extensions.embedded.worlds.scene_files import write_scene

    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as d:
        house = generate_house(1)
        embedded_glb = str(write_scene(house, Path(d) / "embedded"))
        exported = export_house(house, Path(d) / "habitat_sim")
        scenes = {"CM2Embedded-v0": embedded_glb, "Sim-v0": str(exported.glb)}
        for sim_type in BACKENDS:
            results[f"{sim_type} habitat.Env"] = bench_env(
                sim_type, scenes[sim_type], embedded_glb, args.steps
            )
            if not args.skip_vector:
                results[f"{sim_type} VectorEnv x2"] = bench_vector(
                    sim_type, scenes[sim_type], embedded_glb, args.steps // 2
                )
    meta = {
        "sensors": f"rgb+depth+semantic {SIZE}x{SIZE}",
        "house": "generate_house(1)",
        "cpu_count": os.cpu_count(),
        "load_avg_1m_at_end": os.getloadavg()[0],
        "python": platform.python_version(),
        "note": "shared machine: other processes were running; numbers are indicative",
    }
    print(f"{'':<28}{'steps/s':>10}{'start-up s':>12}")
    for k, v in results.items():
        print(f"{k:<28}{v['steps_per_s']:10.1f}{v['startup_s']:12.1f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, {"results": results, "meta": meta})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
