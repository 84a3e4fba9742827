"""The planner's cheap per-step computations are exact: the same cells, fields and actions as the distance
transform + two full FMM fields they replace, on random cluttered egocentric maps."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from cm2_habitat.planner import (
    UNREACHABLE,
    FMMPlanner,
    PlannerConfig,
    connected_component,
    distance_field,
    inflate_obstacles,
)
from habitat_extensions.conventions import DEFAULT_MAP


class FullFieldPlanner(FMMPlanner):
    """The planner as it was: inflation by the distance transform, reachability and the goal's field by full
    FMM fields."""

    def traversable(self, occupied: np.ndarray) -> np.ndarray:
        radius = self.config.obstacle_inflation_m / self.geometry.cell_size
        free = ~(ndimage.distance_transform_edt(~occupied) <= radius) if occupied.any() else ~occupied
        c, r = self.geometry.center, max(1, int(np.ceil(radius)))
        free[c - r : c + r + 1, c - r : c + r + 1] = True
        return free

    def _reachable(self, traversable: np.ndarray) -> np.ndarray:
        c = self.geometry.center
        return distance_field(traversable, (c + 0.5, c + 0.5)) < UNREACHABLE / 2

    def _goal_field(self, traversable, reachable, goal, ends) -> np.ndarray:
        return distance_field(traversable, tuple(goal))


def _cluttered(rng: np.random.Generator, size: int) -> np.ndarray:
    """Blobs and a few long walls with gaps (so that some goals need detours longer than the band)."""
    occupied = ndimage.binary_dilation(rng.random((size, size)) < 0.004, iterations=int(rng.integers(1, 5)))
    for _ in range(int(rng.integers(0, 4))):
        at = int(rng.integers(10, size - 10))
        gap = int(rng.integers(0, size - 12))
        line = np.ones(size, dtype=bool)
        line[gap : gap + 10] = False
        if rng.random() < 0.5:
            occupied[at, :] |= line
        else:
            occupied[:, at] |= line
    return occupied


@pytest.mark.parametrize("radius", [0.0, 2.5, 3.0, 4.2])
def test_disk_dilation_equals_the_distance_transform_threshold(radius: float) -> None:
    rng = np.random.default_rng(int(radius * 10))
    for _ in range(10):
        occupied = rng.random((64, 80)) < 0.03
        expected = ndimage.distance_transform_edt(~occupied) <= radius if radius > 0 else occupied
        np.testing.assert_array_equal(inflate_obstacles(occupied, radius), expected)


def test_connected_component_is_what_the_fmm_front_reaches() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        traversable = ~_cluttered(rng, 96)
        traversable[48, 48] = True
        reached = distance_field(traversable, (48.5, 48.5)) < UNREACHABLE / 2
        np.testing.assert_array_equal(connected_component(traversable, (48, 48)), reached)


def test_narrow_band_field_equals_the_full_field_inside_the_band() -> None:
    rng = np.random.default_rng(4)
    for _ in range(10):
        traversable = ~_cluttered(rng, 96)
        goal = (float(rng.integers(10, 86)) + 0.5, float(rng.integers(10, 86)) + 0.5)
        traversable[int(goal[0]), int(goal[1])] = True
        full, band = distance_field(traversable, goal), distance_field(traversable, goal, narrow=25.0)
        inside = band < UNREACHABLE / 2
        assert 0 < inside.sum() < (full < UNREACHABLE / 2).sum()
        np.testing.assert_array_equal(band[inside], full[inside])


def test_fast_planner_chooses_the_same_actions_as_full_fields() -> None:
    rng = np.random.default_rng(0)
    config = PlannerConfig()
    fast, full = FMMPlanner(config, DEFAULT_MAP), FullFieldPlanner(config, DEFAULT_MAP)
    size, actions = DEFAULT_MAP.size, []
    for _ in range(60):
        occupied = _cluttered(rng, size)
        goals = [tuple(rng.uniform(0, size, 2)) for _ in range(int(rng.integers(1, 4)))]
        previous = [None, 1, 2, 3][int(rng.integers(0, 4))]
        got = fast.act_on_path(occupied, goals, previous)
        assert got == full.act_on_path(occupied, goals, previous)
        actions.append(got[0])
    assert len(set(actions)) >= 3  # forward and both turns were exercised
