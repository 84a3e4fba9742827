"""Weight-free local planner on an egocentric occupancy map: an FMM distance field from the short-term goal.

The map follows ``habitat_extensions.conventions``: the agent stands at the centre (row H/2, col W/2) facing up
(decreasing row); its left is decreasing column. ``skfmm.distance`` gives the geodesic distance to the goal over
the non-occupied cells (obstacles inflated by the agent radius); the action is the one that descends it with the
VLN-CE action set (0.25 m forward, 15 degree turns).

Per step this is exact and cheap (measured on 2 cores: 31 -> ~6 ms per step with 192 x 192 maps): obstacles are
inflated by a disk dilation (the same cells as the distance transform's threshold), the agent's reachable cells
are its 4-connected component (the cells the FMM front reaches), and the goal's field is computed in a narrow band
that reaches the cells the descent reads (FMM accepts cells in order of distance, so values inside the band are the
full field's), falling back to the full field when one of those cells is reachable but outside the band.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import skfmm
from scipy import ndimage

from habitat_extensions.conventions import DEFAULT_MAP, FORWARD_STEP_M, TURN_ANGLE_DEG, Action, MapGeometry

UNREACHABLE = 1e9


@dataclass
class PlannerConfig:
    obstacle_inflation_m: float = 0.15
    goal_radius_m: float = 0.3
    lookahead_cells: float = 10.0


def _disk(radius_cells: float) -> np.ndarray:
    r = math.floor(radius_cells)
    rows, cols = np.mgrid[-r : r + 1, -r : r + 1]
    return (rows**2 + cols**2 <= radius_cells**2).astype(np.uint8)


def inflate_obstacles(occupied: np.ndarray, radius_cells: float) -> np.ndarray:
    """Occupied cells grown by ``radius_cells`` (Euclidean), bool (H, W): the cells within that distance of an
    occupied one (a dilation by the disk of offsets, ~25x cheaper than the distance transform it equals)."""
    if radius_cells <= 0 or not occupied.any():
        return occupied.astype(bool)
    grown = cv2.dilate(
        occupied.astype(np.uint8), _disk(radius_cells), borderType=cv2.BORDER_CONSTANT, borderValue=0
    )
    return grown.astype(bool)


def connected_component(traversable: np.ndarray, cell: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: the traversable cells 4-connected to ``cell`` (itself traversable), i.e. those a distance
    field from ``cell`` reaches (FMM's front moves between 4-neighbours)."""
    labels, _ = ndimage.label(traversable)
    return labels == labels[cell]


def distance_field(traversable: np.ndarray, goal_rc: tuple[float, float], narrow: float = 0.0) -> np.ndarray:
    """Geodesic distance (cells) from every traversable cell to the goal; UNREACHABLE elsewhere.

    A goal inside an obstacle is moved to the nearest traversable cell first. ``narrow`` > 0: only the cells
    closer than that (their values are the full field's); the others are UNREACHABLE too.
    """
    traversable = traversable.astype(bool)
    h, w = traversable.shape
    gr = int(np.clip(math.floor(goal_rc[0]), 0, h - 1))
    gc = int(np.clip(math.floor(goal_rc[1]), 0, w - 1))
    if not traversable[gr, gc]:
        if not traversable.any():
            return np.full((h, w), UNREACHABLE)
        _, (rows, cols) = ndimage.distance_transform_edt(~traversable, return_indices=True)
        gr, gc = int(rows[gr, gc]), int(cols[gr, gc])
    phi = np.ones((h, w))
    phi[gr, gc] = -1.0
    try:
        field = skfmm.distance(np.ma.MaskedArray(phi, ~traversable), dx=1.0, narrow=narrow)
    except ValueError:
        # skfmm finds no zero level set when the goal cell has no traversable 4-neighbour: only it is reachable.
        out = np.full((h, w), UNREACHABLE)
        out[gr, gc] = 0.0
        return out
    out = np.ma.filled(field, UNREACHABLE).astype(np.float64)
    out[out < 0] = 0.0  # the goal cell itself (zero level sits half a cell away)
    return out


def undoes_last_turn(action: int, previous_action: int | None) -> bool:
    """Whether ``action`` turns back the way ``previous_action`` just turned (left after right or vice versa)."""
    turns = {int(Action.TURN_LEFT), int(Action.TURN_RIGHT)}
    return previous_action is not None and {int(action), int(previous_action)} == turns


def _segment_free(traversable: np.ndarray, start: np.ndarray, end: np.ndarray) -> bool:
    n = math.ceil(np.abs(end - start).max()) * 2 + 1
    pts = np.floor(start[None] + np.linspace(0.0, 1.0, n)[:, None] * (end - start)[None]).astype(int)
    h, w = traversable.shape
    if (pts < 0).any() or (pts[:, 0] >= h).any() or (pts[:, 1] >= w).any():
        return False
    return bool(traversable[pts[:, 0], pts[:, 1]].all())


class FMMPlanner:
    """Chooses MOVE_FORWARD / TURN_LEFT / TURN_RIGHT towards a goal on an egocentric map (no STOP: the controller
    decides when to stop)."""

    def __init__(self, config: PlannerConfig | None = None, geometry: MapGeometry = DEFAULT_MAP) -> None:
        self.config = config or PlannerConfig()
        self.geometry = geometry
        self.step_cells = FORWARD_STEP_M / geometry.cell_size
        self.half_turn = math.radians(TURN_ANGLE_DEG) / 2.0
        turns = round(360.0 / TURN_ANGLE_DEG)
        self.headings = (np.arange(turns) - turns // 2) * math.radians(TURN_ANGLE_DEG)  # 0 = straight ahead

    def traversable(self, occupied: np.ndarray) -> np.ndarray:
        """Non-occupied cells after inflation; the agent's own footprint is always traversable."""
        radius = self.config.obstacle_inflation_m / self.geometry.cell_size
        free = ~inflate_obstacles(occupied, radius)
        c = self.geometry.center
        r = max(1, math.ceil(radius))
        free[c - r : c + r + 1, c - r : c + r + 1] = True
        return free

    def _reachable(self, traversable: np.ndarray) -> np.ndarray:
        """(H, W) bool: the cells the agent (map centre, always traversable) can reach on ``traversable``."""
        c = self.geometry.center
        return connected_component(traversable, (c, c))

    @staticmethod
    def _nearest_reachable(reachable: np.ndarray, goal_rc: np.ndarray) -> np.ndarray:
        row, col = math.floor(goal_rc[0]), math.floor(goal_rc[1])
        h, w = reachable.shape
        if 0 <= row < h and 0 <= col < w and reachable[row, col]:
            return goal_rc
        rows, cols = np.nonzero(reachable)
        nearest = np.argmin((rows + 0.5 - goal_rc[0]) ** 2 + (cols + 0.5 - goal_rc[1]) ** 2)
        return np.array([rows[nearest] + 0.5, cols[nearest] + 0.5])

    def reachable_goal(self, traversable: np.ndarray, goal_rc: np.ndarray) -> np.ndarray:
        """``goal_rc`` if the agent can reach it on ``traversable``, else the reachable cell (centre) nearest to it.

        Predicted waypoints are coarse (0.4 m heatmap cells) and may fall inside furniture or behind a gap
        narrower than the agent; heading for the nearest reachable place keeps the agent moving along the path.
        """
        return self._nearest_reachable(self._reachable(traversable), goal_rc)

    def act(
        self, occupied: np.ndarray, goal_rc: tuple[float, float], previous_action: int | None = None
    ) -> int | None:
        """The action towards ``goal_rc`` (continuous map (row, col)); None when the goal is already reached, or
        is unreachable and the agent already stands as close to it as it can get.

        ``previous_action`` (this agent's last action) stops left-right dithering: a turn that would undo the
        last one becomes a step forward where that is free, else the last turn again.
        """
        return self.act_on_path(occupied, [goal_rc], previous_action)[0]

    def act_on_path(
        self,
        occupied: np.ndarray,
        goals_rc: Sequence[tuple[float, float]],
        previous_action: int | None = None,
    ) -> tuple[int | None, int]:
        """:meth:`act` towards the first of ``goals_rc`` not yet reached (nor as close as the map allows), and
        its index; (None, last index) when every one is. The obstacle map and the agent's reachable cells are
        built once for all of them."""
        centre = np.array([self.geometry.size / 2.0, self.geometry.size / 2.0])

        def reached(goal: np.ndarray) -> bool:
            return np.linalg.norm(goal - centre) * self.geometry.cell_size <= self.config.goal_radius_m

        traversable = reachable = None
        for index, goal_rc in enumerate(goals_rc):
            goal = np.asarray(goal_rc, dtype=np.float64)
            if reached(goal):
                continue
            if traversable is None:
                traversable = self.traversable(occupied)
                reachable = self._reachable(traversable)
            goal = self._nearest_reachable(reachable, goal)
            if reached(goal):
                continue
            return self._descend(traversable, reachable, goal, previous_action), index
        return None, len(goals_rc) - 1

    def _goal_field(
        self, traversable: np.ndarray, reachable: np.ndarray, goal: np.ndarray, ends: np.ndarray
    ) -> np.ndarray:
        """The goal's distance field, exact at every cell the bilinear lookup of ``ends`` reads: first in a band
        around the goal that covers the agent's neighbourhood, the full field when a reachable cell read lies
        outside it (a detour longer than the band)."""
        centre = np.array([self.geometry.size / 2.0, self.geometry.size / 2.0])
        # The cells read lie within ``reach`` of the agent: in open space (geodesic = straight line) they are
        # all closer to the goal than this band.
        reach = float(np.abs(ends - centre[None]).max()) + 2.0
        band = float(np.linalg.norm(goal - centre)) + 2.0 * reach
        field = distance_field(traversable, tuple(goal), narrow=band)
        base = np.floor(ends - 0.5).astype(int)
        h, w = field.shape
        for dr, dc in ((0, 0), (0, 1), (1, 0), (1, 1)):
            rows, cols = base[:, 0] + dr, base[:, 1] + dc
            inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
            rows, cols = rows[inside], cols[inside]
            if (reachable[rows, cols] & (field[rows, cols] >= UNREACHABLE / 2)).any():
                return distance_field(traversable, tuple(goal))
        return field

    def _descend(
        self,
        traversable: np.ndarray,
        reachable: np.ndarray,
        goal: np.ndarray,
        previous_action: int | None,
    ) -> int:
        """The action that descends the goal's distance field on ``traversable`` (goal reachable, not reached;
        ``reachable``: the agent's cells, which hold the goal)."""
        centre = np.array([self.geometry.size / 2.0, self.geometry.size / 2.0])
        # Candidate headings theta (counter-clockwise from "up", i.e. positive = to the agent's left): only those
        # whole turns reach, scored by the field bilinearly interpolated a little beyond one step (a 5-cell
        # circle alone quantises badly). A finer heading would be unreachable with 15-degree turns: the agent
        # would turn towards it, see it on the other side and turn back, forever.
        thetas = self.headings
        radius = max(self.step_cells, self.config.lookahead_cells)
        ends = centre[None] + radius * np.stack([-np.cos(thetas), -np.sin(thetas)], axis=1)
        field = self._goal_field(traversable, reachable, goal, ends)
        # map_coordinates indexes cell centres at integers: shift by half a cell.
        values = ndimage.map_coordinates(field, (ends - 0.5).T, order=1, mode="constant", cval=UNREACHABLE)
        # Directions whose next step would cross an obstacle are not candidates (else turn-back-and-forth at
        # the corner of an inflated obstacle).
        steps = centre[None] + self.step_cells * np.stack([-np.cos(thetas), -np.sin(thetas)], axis=1)
        blocked = np.array([not _segment_free(traversable, centre, end) for end in steps])
        values[blocked] = UNREACHABLE
        if values.min() >= UNREACHABLE / 2:
            # Goal unreachable on this map: head straight for it.
            d = goal - centre
            theta = math.atan2(-d[1], -d[0])
        else:
            # Among near-best directions prefer the one closest to the current heading (fewer turns).
            near = np.flatnonzero(values <= values.min() + 0.02 * radius)
            theta = float(thetas[near[np.argmin(np.abs(thetas[near]))]])
        forward_free = _segment_free(traversable, centre, centre + self.step_cells * np.array([-1.0, 0.0]))
        if abs(theta) <= self.half_turn + 1e-6:
            if forward_free:
                return int(Action.MOVE_FORWARD)
            # Blocked straight ahead although the field descends there (discretisation): turn off the obstacle.
            left = values[np.argmin(np.abs(thetas - 2 * self.half_turn))]
            right = values[np.argmin(np.abs(thetas + 2 * self.half_turn))]
            theta = 1.0 if left <= right else -1.0
        action = int(Action.TURN_LEFT if theta > 0 else Action.TURN_RIGHT)
        if undoes_last_turn(action, previous_action):
            # Two neighbouring headings each prefer the other (their scores differ by the map's rasterisation
            # under rotation, or a step is free from one and not the other): turning back would loop forever.
            return int(Action.MOVE_FORWARD) if forward_free else int(previous_action)
        return action
