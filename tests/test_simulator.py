"""CM2Embedded-v0: rendering, motion, collision, follower, and habitat.Env / VLN-v0 integration."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import CORRIDOR_HALF_LENGTH, CORRIDOR_HALF_WIDTH, make_habitat_config

from habitat_extensions.conventions import (
    FORWARD_STEP_M,
    Action,
    local_to_world,
    quaternion_coeffs_from_yaw,
    yaw_from_quaternion_coeffs,
)
from habitat_extensions.embedded.worlds.model import WALL_THICKNESS
from habitat_extensions.embedded.worlds.scene_files import load_house

EYE = 1.25  # the stock sensor height
SIZE = 64
END_WALL_ID, RIGHT_WALL_ID = 2, 5  # see conftest.corridor_house


def _yaw(sim) -> float:
    q = sim.get_agent_state().rotation
    return yaw_from_quaternion_coeffs([q.x, q.y, q.z, q.w])


def test_depth_and_semantics_match_known_geometry(make_sim, house_glbs) -> None:
    sim = make_sim(house_glbs["corridor"], size=SIZE)
    sim.set_agent_state([0.0, 0.0, 2.0], quaternion_coeffs_from_yaw(0.0))  # facing -z, the end wall
    obs = sim.get_observations_at()
    assert obs["rgb"].shape == (SIZE, SIZE, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (SIZE, SIZE, 1) and obs["depth"].dtype == np.float32
    assert obs["semantic"].shape == (SIZE, SIZE, 1) and obs["semantic"].dtype == np.int32
    depth = obs["depth"][..., 0] * 10.0  # stock config: normalised over [0, 10] m
    c = SIZE // 2
    wall_z = -CORRIDOR_HALF_LENGTH + WALL_THICKNESS / 2
    assert abs(depth[c, c] - (2.0 - wall_z)) < 0.05
    assert obs["semantic"][c, c, 0] == END_WALL_ID
    # A pixel right of centre at eye height sees the +x wall at z-depth x_wall / u (u = tan of the ray).
    col = 56
    u = (col + 0.5 - SIZE / 2) / (SIZE / 2)  # hfov 90: tan(45 deg) = 1
    x_wall = CORRIDOR_HALF_WIDTH - WALL_THICKNESS / 2
    assert abs(depth[c, col] - x_wall / u) < 0.05
    assert obs["semantic"][c, col, 0] == RIGHT_WALL_ID
    # Looking up the camera's centre row is above the horizon: ceiling (6) in the top row, floor (1) below.
    assert obs["semantic"][0, c, 0] == 6 and obs["semantic"][-1, c, 0] == 1
    # RGB carries signal: the wall differs from the floor.
    assert np.abs(obs["rgb"][c, c].astype(int) - obs["rgb"][-1, c].astype(int)).sum() > 30


def test_forward_into_wall_collides_and_stops_short(make_sim, house_glbs) -> None:
    sim = make_sim(house_glbs["corridor"], size=16, semantic=False)
    sim.set_agent_state([0.0, 0.0, -3.5], quaternion_coeffs_from_yaw(0.0))
    collided = []
    for _ in range(10):
        sim.step(1)
        collided.append(sim.previous_step_collided)
    z = float(sim.get_agent_state().position[2])
    stop = -CORRIDOR_HALF_LENGTH + WALL_THICKNESS / 2 + 0.1  # wall face + agent radius
    assert z == pytest.approx(stop, abs=1e-3)
    assert collided[:5] == [False] * 5 and collided[-1] is True
    # Sliding: heading 45 deg into the +x wall still progresses along -z.
    sim.set_agent_state([0.7, 0.0, 2.0], quaternion_coeffs_from_yaw(-math.pi / 4))
    p0 = sim.get_agent_state().position.copy()
    sim.step(1)
    sim.step(1)
    p1 = sim.get_agent_state().position
    assert sim.previous_step_collided
    assert p1[0] == pytest.approx(CORRIDOR_HALF_WIDTH - WALL_THICKNESS / 2 - 0.1, abs=1e-3)
    assert p1[2] < p0[2] - 0.3


def test_turns_and_forward_follow_the_conventions(make_sim, house_glbs) -> None:
    sim = make_sim(house_glbs["corridor"], size=16, semantic=False)
    sim.set_agent_state([0.0, 0.0, 0.0], quaternion_coeffs_from_yaw(0.3))
    for _ in range(6):
        sim.step(2)  # turn_left, 15 deg each
    assert _yaw(sim) == pytest.approx(0.3 + math.pi / 2, abs=1e-5)
    sim.step(3)
    assert _yaw(sim) == pytest.approx(0.3 + math.pi / 2 - math.radians(15), abs=1e-5)
    sim.set_agent_state([0.0, 0.0, 0.0], quaternion_coeffs_from_yaw(math.pi / 6))
    sim.step(1)
    p = sim.get_agent_state().position
    expected = local_to_world(np.array([0.0, -FORWARD_STEP_M]), np.zeros(2), math.pi / 6)
    assert np.allclose([p[0], p[2]], expected, atol=1e-5)
    assert not sim.previous_step_collided
    sim.step(0)
    sim.step(None)
    assert np.allclose(sim.get_agent_state().position, p)
    with pytest.raises(ValueError, match="unknown action"):
        sim.step(7)


def test_greedy_follower_reaches_goal(make_sim, house_glbs) -> None:
    from habitat_extensions.task.follower import GreedyFollower

    sim = make_sim(house_glbs["cm2_house_00001"], size=16, semantic=False)
    pf = sim.pathfinder
    pf.seed(5)
    for _ in range(100):
        a, b = pf.get_random_navigable_point(), pf.get_random_navigable_point()
        if 4.0 < sim.geodesic_distance(a, b) < 9.0:
            break
    sim.set_agent_state(a, quaternion_coeffs_from_yaw(1.0))
    follower = GreedyFollower(sim, goal_radius=0.25)
    for _ in range(250):
        action = follower.get_next_action(b)
        if action == 0:
            break
        sim.step(action)
    assert action == 0
    assert sim.geodesic_distance(sim.get_agent_state().position, b) <= 0.25 + 1e-6
    assert sim.make_greedy_follower(0, 0.25).next_action_along(b) == 0
    # habitat-sim's GreedyGeodesicFollower default: goal_radius = 0.75 forward steps.
    default = sim.make_greedy_follower()
    assert default.goal_radius == pytest.approx(0.75 * FORWARD_STEP_M)
    assert default.fix_thrashing and default.thrashing_threshold == 16


def test_greedy_follower_breaks_left_right_thrashing() -> None:
    from types import SimpleNamespace

    from habitat_extensions.task.follower import GreedyFollower

    class FlipSim:
        """The next path corner flips between the agent's left and right at every query: a turn oscillation."""

        def __init__(self) -> None:
            self.calls = 0

        def get_agent_state(self):
            return SimpleNamespace(position=np.zeros(3), rotation=quaternion_coeffs_from_yaw(0.0))

        def geodesic_distance(self, a, goals, episode=None):
            return 5.0

        def get_straight_shortest_path_points(self, a, b):
            self.calls += 1
            side = -1.0 if self.calls % 2 else 1.0
            return [np.zeros(3), np.array([side, 0.0, -1.0]), np.asarray(b)]

    goal = np.array([0.0, 0.0, -5.0])
    plain = GreedyFollower(FlipSim(), goal_radius=0.2)
    assert {plain.get_next_action(goal) for _ in range(40)} == {Action.TURN_LEFT, Action.TURN_RIGHT}
    fixed = GreedyFollower(FlipSim(), goal_radius=0.2, fix_thrashing=True, thrashing_threshold=6)
    actions = [fixed.get_next_action(goal) for _ in range(14)]
    assert actions[:5] == [Action.TURN_LEFT, Action.TURN_RIGHT] * 2 + [Action.TURN_LEFT]
    assert actions[5] == Action.MOVE_FORWARD and actions[11] == Action.MOVE_FORWARD  # then it restarts
    assert Action.MOVE_FORWARD not in actions[6:11]


def test_semantic_annotations_mimic_habitat_sim(make_sim, house_glbs) -> None:
    sim = make_sim(house_glbs["cm2_house_00002"], size=32)
    house = load_house(house_glbs["cm2_house_00002"])
    scene = sim.semantic_annotations()
    assert len(scene.objects) == len(house.objects) + 1
    for o in house.objects:
        so = scene.objects[o.object_id]
        assert int(so.id.split("_")[-1]) == o.object_id == so.semantic_id
        assert so.category.index() == o.mpcat40_id and so.category.name() == o.category
        assert np.allclose(so.aabb.center(), (np.array(o.bbox_min) + np.array(o.bbox_max)) / 2, atol=1e-5)
        assert np.allclose(so.aabb.sizes, np.array(o.bbox_max) - np.array(o.bbox_min), atol=1e-5)
    ids = np.unique(sim.get_observations_at()["semantic"])
    assert set(ids.tolist()) <= {o.object_id for o in house.objects} | {0}
    gt = sim.get_topdown_semantics(0.05)
    assert gt.ids.dtype == np.int16 and gt.ids.max() > 2


def test_unknown_scene_error_names_it(house_glbs) -> None:
    import habitat_extensions.embedded.simulator as simmod
    from habitat_extensions.embedded.scenes import find_embedded_scene_file

    cfg = make_habitat_config("data/scene_datasets/cm2_embedded/nope/nope.glb")
    with pytest.raises(FileNotFoundError, match=r"nope/nope\.glb"):
        simmod.EmbeddedSimulator(config=cfg.habitat.simulator)
    with pytest.raises(FileNotFoundError, match="missing_scene"):
        find_embedded_scene_file("missing_scene")


def test_reconfigure_switches_scenes_and_frees_gl_buffers(make_sim, house_glbs) -> None:
    from habitat.config import read_write

    sim = make_sim(house_glbs["cm2_house_00001"], size=16)
    sim.reset()
    cfg = sim.habitat_config
    names = ["cm2_house_00002", "corridor", "corridor_obstacle", "cm2_house_00001"]
    for k in range(7):
        with read_write(cfg):
            cfg.scene = str(house_glbs[names[k % 4]])
            cfg.agents.main_agent.is_set_start_state = True
            cfg.agents.main_agent.start_position = [0.0, 0.0, float(k) / 10]
            cfg.agents.main_agent.start_rotation = [0.0, 0.0, 0.0, 1.0]
        sim.reconfigure(cfg)
        sim.reset()
        assert sim._renderer.num_triangles == len(sim._scene.mesh["positions"]) // 3
        assert len(sim._scenes) <= sim._SCENE_CACHE_SIZE
    assert sim.house.scene_id == "corridor_obstacle"
    assert np.allclose(sim.get_agent_state().position, [0.0, 0.0, 0.6])


def _vln_dataset(sim, glb, n=2):
    from habitat.core.dataset import Dataset
    from habitat.tasks.nav.nav import NavigationGoal
    from habitat.tasks.vln.vln import InstructionData, VLNEpisode

    pf = sim.pathfinder
    pf.seed(11)
    eps = []
    while len(eps) < n:
        a, b = pf.get_random_navigable_point(), pf.get_random_navigable_point()
        if not 4.0 < sim.geodesic_distance(a, b) < 8.0:
            continue
        eps.append(
            VLNEpisode(
                episode_id=str(len(eps)),
                scene_id=str(glb),
                start_position=a.tolist(),
                start_rotation=[0.0, 0.0, 0.0, 1.0],
                goals=[NavigationGoal(position=b.tolist(), radius=3.0)],
                reference_path=[a.tolist(), b.tolist()],
                instruction=InstructionData(instruction_text="walk to the kitchen and stop"),
                trajectory_id=len(eps),
            )
        )
    ds = Dataset()
    ds.episodes = eps
    return ds


def test_habitat_env_vln_runs_with_measures(make_sim, house_glbs) -> None:
    import habitat

    from habitat_extensions.task.follower import GreedyFollower

    glb = house_glbs["cm2_house_00001"]
    ds = _vln_dataset(make_sim(glb, size=16, semantic=False), glb)
    cfg = make_habitat_config(
        str(glb),
        size=SIZE,
        extra=(
            "+habitat/task/measurements@habitat.task.measurements.top_down_map=top_down_map",
            # VLN-CE's success radius; habitat's Success measure defaults to 0.2 m.
            "habitat.task.measurements.success.success_distance=3.0",
        ),
    )
    with habitat.Env(cfg, ds) as env:
        obs = env.reset()
        assert obs["rgb"].shape == (SIZE, SIZE, 3) and obs["rgb"].dtype == np.uint8
        assert obs["depth"].shape == (SIZE, SIZE, 1) and obs["depth"].dtype == np.float32
        assert 0.0 <= obs["depth"].min() and obs["depth"].max() <= 1.0
        assert obs["semantic"].shape == (SIZE, SIZE, 1) and obs["semantic"].dtype == np.int32
        ep = env.current_episode
        sim = env.sim
        assert np.allclose(sim.get_agent_state().position, ep.start_position)
        goal = ep.goals[0].position
        m = env.get_metrics()
        assert m["distance_to_goal"] == pytest.approx(sim.geodesic_distance(ep.start_position, [goal]))
        follower = GreedyFollower(sim, goal_radius=0.5)
        for _ in range(200):
            action = follower.get_next_action(goal)
            obs = env.step(action)
            if action == 0:
                break
        m = env.get_metrics()
        assert env.episode_over
        assert m["distance_to_goal"] <= 0.5 + 1e-6
        assert m["success"] == 1.0
        assert 0.5 < m["spl"] <= 1.0
        assert m["top_down_map"]["map"].ndim == 2
        env.reset()
        ep = env.current_episode
        d0 = sim.geodesic_distance(ep.start_position, [ep.goals[0].position])
        assert env.get_metrics()["distance_to_goal"] == pytest.approx(d0) and d0 > 4.0
