"""Record habitat-sim's navmesh of a small embedded house and habitat-sim's own motion on it, for the tests
that check the navmesh port (``tests/test_navmesh.py``) where habitat-sim is not installed. Needs habitat_sim.

    python -m experiments.record_navmesh_fixture          # writes tests/data/navmesh/{house.navmesh,habitat_sim.npz}
"""

from __future__ import annotations

import math
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from conftest import make_habitat_config  # noqa: E402

from habitat_extensions.conventions import Action, quaternion_coeffs_from_yaw  # noqa: E402
from habitat_extensions.embedded.habitat_sim_export import export_house  # noqa: E402
from habitat_extensions.embedded.worlds.house import generate_house  # noqa: E402
from habitat_extensions.embedded.worlds.navigation import GridPathfinder  # noqa: E402
from habitat_extensions.utils import atomic_write_bytes  # noqa: E402

OUT = REPO / "tests" / "data" / "navmesh"
# The house (tests regenerate it: generate_house is deterministic).
HOUSE_SEED, MIN_ROOMS, MAX_ROOMS = 4, 3, 4
N_MOVES, N_WALKS, WALK_STEPS = 200, 3, 200


def main() -> int:
    import io

    import quaternion as npq
    from habitat.sims import make_sim

    house = generate_house(HOUSE_SEED, min_rooms=MIN_ROOMS, max_rooms=MAX_ROOMS)
    grid = GridPathfinder.from_house(house, seed=0)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        exported = export_house(house, tmp, navmesh=True)
        atomic_write_bytes(OUT / "house.navmesh", exported.navmesh.read_bytes())
        cfg = make_habitat_config(
            str(exported.glb),
            size=32,
            semantic=False,
            extra=(
                "habitat.simulator.type=Sim-v0",
                "habitat.simulator.habitat_sim_v0.gpu_device_id=-1",
                "habitat.simulator.default_agent_navmesh=False",
            ),
        )
        sim = make_sim("Sim-v0", config=cfg.habitat.simulator)
        try:
            pf = sim.pathfinder
            starts, targets, slide, no_slide = [], [], [], []
            while len(starts) < N_MOVES:
                p = np.asarray(grid.get_random_navigable_point(), dtype=np.float64)
                if grid.distance_to_closest_obstacle(p, 0.5) > 0.3:
                    continue
                p = np.asarray(pf.snap_point(p.astype(np.float32)), dtype=np.float32)
                heading = rng.uniform(-math.pi, math.pi)
                t = (p + 0.25 * np.array([math.cos(heading), 0.0, math.sin(heading)])).astype(np.float32)
                starts.append(p)
                targets.append(t)
                slide.append(np.asarray(pf.try_step(p, t), dtype=np.float32))
                no_slide.append(np.asarray(pf.try_step_no_sliding(p, t), dtype=np.float32))
            walk_starts, walk_yaws, walk_actions, walk_positions, walk_collided = [], [], [], [], []
            for _ in range(N_WALKS):
                p = np.asarray(grid.get_random_navigable_point(), dtype=np.float32)
                yaw = float(rng.uniform(-math.pi, math.pi))
                x, y, z, w = quaternion_coeffs_from_yaw(yaw)
                sim.get_observations_at(p, npq.quaternion(w, x, y, z), keep_agent_at_new_pose=True)
                actions = rng.choice(
                    [Action.MOVE_FORWARD] * 3 + [Action.TURN_LEFT, Action.TURN_RIGHT], size=WALK_STEPS
                ).astype(np.int64)
                positions, collided = [], []
                for a in actions:
                    sim.step(int(a))
                    positions.append(np.asarray(sim.get_agent_state().position, dtype=np.float32))
                    collided.append(bool(sim.previous_step_collided))
                walk_starts.append(p)
                walk_yaws.append(yaw)
                walk_actions.append(actions)
                walk_positions.append(positions)
                walk_collided.append(collided)
        finally:
            sim.close()
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        house=np.array([HOUSE_SEED, MIN_ROOMS, MAX_ROOMS]),
        starts=np.array(starts),
        targets=np.array(targets),
        try_step=np.array(slide),
        try_step_no_sliding=np.array(no_slide),
        walk_starts=np.array(walk_starts),
        walk_yaws=np.array(walk_yaws),
        walk_actions=np.array(walk_actions),
        walk_positions=np.array(walk_positions),
        walk_collided=np.array(walk_collided),
    )
    atomic_write_bytes(OUT / "habitat_sim.npz", buf.getvalue())
    hits = int(np.array(walk_collided).sum())
    print(f"recorded under {OUT}: navmesh {(OUT / 'house.navmesh').stat().st_size} bytes, {N_MOVES} moves, "
          f"{N_WALKS} walks of {WALK_STEPS} actions ({hits} collisions)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
