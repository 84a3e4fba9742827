"""VLN-CE measures on constructed paths against hand-computed values (a fake simulator, habitat's own
DistanceToGoal / Success / SPL beside ours, driven through habitat's Measurements like habitat.Env does)."""

from __future__ import annotations

import itertools
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
from habitat.core.embodied_task import Measurements
from habitat.tasks.nav.nav import SPL, DistanceToGoal, Success
from omegaconf import OmegaConf

from habitat_extensions.task.measures import (
    NDTW,
    PCW,
    SDTW,
    NavigationError,
    NavigationErrorFallback,
    OracleNavigationError,
    OracleSuccess,
    PathLength,
    PCWSteps,
    SafeSPL,
    StepsTaken,
    dtw_distance,
    ndtw,
    pcw_fraction,
    spl,
)
from habitat_extensions.task.waypoints import sample_path_waypoints


class FakeSim:
    """get_agent_state().position from a scripted list; geodesic = Euclidean (or inf when unreachable)."""

    def __init__(self, unreachable: bool = False) -> None:
        self.position = np.zeros(3)
        self.unreachable = unreachable

    def get_agent_state(self):
        return SimpleNamespace(position=self.position.copy())

    def geodesic_distance(self, a, goals, episode=None):
        if self.unreachable:
            return math.inf
        return min(float(np.linalg.norm(np.asarray(a) - np.asarray(g))) for g in goals)


def make_episode(reference, goal, episode_id="7"):
    return SimpleNamespace(
        episode_id=episode_id,
        scene_id="s",
        goals=[SimpleNamespace(position=list(goal))],
        reference_path=[list(p) for p in reference],
    )


class Runner:
    """habitat.Env's measure protocol: reset_measures at the start, update_measures after each step."""

    def __init__(self, sim, gt_path="", extra=()):
        c = OmegaConf.create
        self.sim = sim
        measures = [
            DistanceToGoal(sim=sim, config=c({"distance_to": "POINT"})),
            Success(sim=sim, config=c({"success_distance": 3.0})),
            SPL(sim=sim, config=c({})),
            PathLength(sim=sim, config=c({})),
            StepsTaken(sim=sim, config=c({})),
            NavigationError(sim=sim, config=c({})),
            NavigationErrorFallback(sim=sim, config=c({})),
            OracleNavigationError(sim=sim, config=c({})),
            OracleSuccess(sim=sim, config=c({"success_distance": 3.0})),
            SafeSPL(sim=sim, config=c({})),
            NDTW(sim=sim, config=c({"gt_path": gt_path, "split": "val_seen", "success_distance": 3.0})),
            SDTW(sim=sim, config=c({})),
            PCW(sim=sim, config=c({"threshold": 1.92})),
            PCWSteps(sim=sim, config=c({})),
        ]
        self.task = SimpleNamespace(
            measurements=Measurements(measures), is_stop_called=False, add_perf_timing=lambda *a, **k: None
        )

    def run(self, episode, positions, actions=None, stop=True):
        self.sim.position = np.asarray(positions[0], dtype=np.float64)
        self.task.is_stop_called = False
        self.task.measurements.reset_measures(episode=episode, task=self.task)
        for i, p in enumerate(positions[1:]):
            self.sim.position = np.asarray(p, dtype=np.float64)
            last = i == len(positions) - 2
            self.task.is_stop_called = stop and last
            action = actions[i] if actions is not None else {"action": 0 if last else 1}
            self.task.measurements.update_measures(episode=episode, action=action, task=self.task)
        return self.task.measurements.get_metrics()


def brute_force_dtw(a, b):
    n, m = len(a), len(b)
    d = np.full((n + 1, m + 1), np.inf)
    d[0, 0] = 0.0
    for i, j in itertools.product(range(1, n + 1), range(1, m + 1)):
        cost = np.linalg.norm(np.asarray(a[i - 1]) - np.asarray(b[j - 1]))
        d[i, j] = cost + min(d[i - 1, j], d[i, j - 1], d[i - 1, j - 1])
    return d[n, m]


def test_exact_dtw_matches_the_textbook_recursion():
    rng = np.random.default_rng(0)
    for n, m in [(1, 1), (1, 5), (5, 1), (7, 4), (12, 15)]:
        a, b = rng.normal(size=(n, 3)), rng.normal(size=(m, 3))
        assert dtw_distance(a, b) == pytest.approx(brute_force_dtw(a, b), rel=1e-12)


def straight(n, step=1.0, offset=0.0):
    return np.array([[offset, 0.0, -step * i] for i in range(n)])


def test_ndtw_of_exact_and_parallel_paths():
    reference = straight(9)
    assert ndtw(reference, reference) == 1.0
    # A parallel path 0.5 m to the side: matched point by point, DTW = m * 0.5 -> nDTW = exp(-0.5 / 3).
    assert ndtw(straight(9, offset=0.5), reference) == pytest.approx(math.exp(-0.5 / 3.0), rel=1e-12)
    # A one-point reference (the start): every path point is matched to it, DTW = 0 + 1 + ... + 8 m, and the
    # normaliser is len(reference) * 3 m = 3 m.
    assert ndtw(reference, straight(9)[:1]) == pytest.approx(math.exp(-sum(range(9)) / 3.0))


def test_spl_formula_and_guards():
    assert spl(1.0, 8.0, 10.0) == pytest.approx(0.8)
    assert spl(1.0, 8.0, 6.0) == 1.0
    assert spl(0.0, 8.0, 8.0) == 0.0
    assert spl(1.0, 0.0, 0.0) == 0.0 and spl(1.0, math.inf, 3.0) == 0.0 and spl(1.0, math.nan, 3.0) == 0.0


def test_pcw_fraction_with_hand_made_waypoints():
    reference = np.array([[0, 0], [1, 0], [2, 0], [3, 0]], dtype=float)
    predicted = reference + np.array([[0, 0], [0, 1.9], [0, 1.95], [np.nan, 0]])
    assert pcw_fraction(predicted, reference) == 0.5  # 0 m and 1.9 m are within 1.92 m; 1.95 m and NaN not


def test_episode_metrics_on_a_constructed_path(tmp_path):
    reference = straight(9, step=0.9375)  # 7.5 m straight ahead, goal at z = -7.5
    goal = reference[-1]
    # The agent walks the first 5 m of the path, sidesteps 1 m, stays put once, then returns onto the line.
    positions = [*straight(6), [1.0, 0.0, -5.0], [1.0, 0.0, -5.0], [0.0, 0.0, -5.0]]
    # gt locations differ from reference_path on purpose: the measure must read the file.
    gt_locations = straight(9, step=0.9375, offset=0.25)
    gt = tmp_path / "val_seen_gt.json"
    gt.write_text(json.dumps({"7": {"locations": gt_locations.tolist(), "actions": [], "forward_steps": 0}}))
    k = 10
    good = sample_path_waypoints(reference, k)
    bad = good + np.array([5.0, 0.0, 0.0])
    actions = [{"action": 1, "action_args": {"predicted_waypoints": good}}] * 3
    actions += [{"action": 1, "action_args": {"predicted_waypoints": bad}}]
    actions += [{"action": 1}] * (len(positions) - 1 - 4)
    runner = Runner(FakeSim(), gt_path=str(tmp_path / "{split}_gt.json"))
    metrics = runner.run(make_episode(reference, goal), positions, actions, stop=True)
    assert metrics["path_length"] == pytest.approx(7.0)  # 5 + 1 + 0 + 1
    assert metrics["steps_taken"] == len(positions) - 1
    assert metrics["distance_to_goal"] == pytest.approx(2.5)
    assert metrics["navigation_error"] == pytest.approx(2.5)
    assert metrics["oracle_navigation_error"] == pytest.approx(2.5)
    assert metrics["oracle_success"] == 1.0 and metrics["success"] == 1.0
    assert metrics["navigation_error_fallback"] == 0.0  # reachable: NE is the geodesic
    assert metrics["safe_spl"] == pytest.approx(7.5 / max(7.5, 7.0)) == metrics["spl"]
    assert metrics["sdtw"] == pytest.approx(metrics["ndtw"])
    path = np.array([*straight(6), [1.0, 0.0, -5.0], [0.0, 0.0, -5.0]])  # the repeat is not a new location
    assert metrics["ndtw"] == pytest.approx(
        math.exp(-brute_force_dtw(path, gt_locations) / (9 * 3.0)), rel=1e-12
    )
    assert metrics["pcw"] == pytest.approx(
        3 / 4 * 1.0 + 1 / 4 * pcw_fraction(bad[:, [0, 2]], good[:, [0, 2]])
    )
    assert metrics["pcw_steps"] == 4


def test_oracle_success_without_success():
    reference = straight(9)  # goal at z = -8
    positions = [*straight(5), [0.0, 0.0, -5.1], [0.0, 0.0, -4.0], [0.0, 0.0, -3.0]]  # 2.9 m away, then back
    metrics = Runner(FakeSim()).run(make_episode(reference, reference[-1]), positions)
    assert metrics["oracle_success"] == 1.0 and metrics["success"] == 0.0 and metrics["sdtw"] == 0.0
    assert metrics["oracle_navigation_error"] == pytest.approx(2.9)
    assert metrics["navigation_error"] == pytest.approx(5.0) and metrics["safe_spl"] == 0.0


def test_success_spl_and_sdtw_when_stopping_at_the_goal():
    reference = straight(5)
    positions = [*straight(4), [0.5, 0.0, -4.0]]  # stop 0.5 m beside the goal after 3 + 1.118 m
    runner = Runner(FakeSim())
    metrics = runner.run(make_episode(reference, reference[-1]), positions)
    travelled = 3 + math.hypot(0.5, 1.0)
    assert metrics["success"] == 1.0
    assert metrics["safe_spl"] == pytest.approx(4.0 / travelled) == metrics["spl"]
    assert metrics["ndtw"] > 0.9 and metrics["sdtw"] == pytest.approx(metrics["ndtw"])
    assert metrics["pcw"] == 0.0 and metrics["pcw_steps"] == 0  # nothing reported: 0, not NaN


def test_never_moved_and_unreachable_episodes_stay_finite():
    reference = straight(3)
    # Never moved: STOP at once on the start.
    metrics = Runner(FakeSim()).run(make_episode(reference, reference[-1]), [reference[0], reference[0]])
    assert metrics["path_length"] == 0.0 and metrics["ndtw"] == pytest.approx(math.exp(-3 / 9))
    # Unreachable goal: habitat's distance_to_goal and SPL become inf / NaN, ours stay finite. NE falls back
    # to the straight-line distance (0 m: the agent stands on the goal, behind a "wall") and says so; oracle
    # success is geodesic like success, so standing behind the wall is no oracle success.
    metrics = Runner(FakeSim(unreachable=True)).run(make_episode(reference, reference[-1]), [*straight(3)])
    assert math.isinf(metrics["distance_to_goal"])
    assert metrics["navigation_error"] == pytest.approx(0.0) and metrics["navigation_error_fallback"] == 1.0
    assert metrics["oracle_success"] == 0.0 and metrics["success"] == 0.0
    assert metrics["safe_spl"] == 0.0
    for key in (
        "path_length",
        "navigation_error",
        "oracle_navigation_error",
        "safe_spl",
        "ndtw",
        "sdtw",
        "pcw",
    ):
        assert math.isfinite(metrics[key]), key


def test_oracle_success_is_geodesic_even_when_close_in_a_straight_line():
    class WallSim(FakeSim):
        """The goal is 2 m away in a straight line but 10 m around a wall."""

        def geodesic_distance(self, a, goals, episode=None):
            return super().geodesic_distance(a, goals) + 8.0

    reference = straight(3)
    metrics = Runner(WallSim()).run(make_episode(reference, reference[-1]), [*straight(1), [0.0, 0.0, -0.1]])
    assert metrics["oracle_success"] == 0.0 and metrics["success"] == 0.0
    assert metrics["oracle_navigation_error"] == pytest.approx(9.9)


def test_success_distance_follows_the_success_measure_through_the_task_config():
    root = OmegaConf.create(
        {
            "habitat": {
                "task": {
                    "measurements": {
                        "success": {"success_distance": 2.5},
                        "oracle_success": {
                            "success_distance": "${habitat.task.measurements.success.success_distance}"
                        },
                        "ndtw": {"success_distance": "${habitat.task.measurements.success.success_distance}"},
                    }
                }
            }
        }
    )
    task = SimpleNamespace(_config=root.habitat.task)
    # habitat's EmbodiedTask hands each measure a detached copy (OmegaConf.create), whose interpolation
    # cannot resolve on its own.
    detached = OmegaConf.create(root.habitat.task.measurements.oracle_success)
    oracle = OracleSuccess(sim=FakeSim(), config=detached, task=task, name="oracle_success")
    assert oracle._success_distance == 2.5
    nd = NDTW(
        sim=FakeSim(), config=OmegaConf.create(root.habitat.task.measurements.ndtw), task=task, name="ndtw"
    )
    assert nd._threshold == 2.5
    # Without a task (or a success measure) the VLN-CE default.
    assert OracleSuccess(sim=FakeSim(), config=detached)._success_distance == 3.0


def test_ndtw_appends_every_real_move_far_from_the_origin():
    sim = FakeSim()
    measure = NDTW(sim=sim, config=OmegaConf.create({"gt_path": ""}))
    episode = make_episode(straight(3, offset=100.0), [100.0, 0.0, -2.0])
    sim.position = np.array([100.0, 0.0, 0.0])
    measure.reset_metric(episode=episode)
    sim.position = np.array([100.0 + 1e-7, 0.0, 0.0])  # float noise: not a move
    measure.update_metric(episode=episode)
    assert len(measure._locations) == 1
    sim.position = np.array([100.0005, 0.0, 0.0])  # 0.5 mm: a move (np.allclose's rtol would hide it)
    measure.update_metric(episode=episode)
    assert len(measure._locations) == 2
