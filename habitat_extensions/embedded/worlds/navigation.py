"""Navigability grid, geodesic distances, shortest paths and collision for the embedded world.

The grid is computed from the exact box geometry: a 5 cm cell is navigable when its centre lies on a floor
and outside every obstacle footprint grown by the agent radius (an obstacle is any box reaching into the band
between floor + ``max_climb`` and floor + agent height: lintels, ceilings and wall-mounted objects above the
agent do not block). Only the largest 4-connected component is kept, as a navmesh without islands.
Collision uses the same grown footprints in continuous coordinates (slab tests), so a pose that motion can
reach is navigable up to one cell. :class:`GridPathfinder` mirrors the method names of habitat-sim's
``PathFinder`` that habitat-lab uses.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple, Optional, Union

import numpy as np
from scipy import ndimage

from habitat_extensions.conventions import DEFAULT_MAP, MAX_CLIMB_M
from habitat_extensions.semantics import MPCAT40_ID

if TYPE_CHECKING:
    from habitat_extensions.embedded.worlds.model import House

# habitat-lab's default AgentConfig (radius 0.1 m, height 1.5 m, as VLN-CE uses).
DEFAULT_AGENT_RADIUS = 0.1
DEFAULT_AGENT_HEIGHT = 1.5
# Boxes whose top is below floor + this do not block (door sills, rugs); the floor itself never blocks.
# habitat's agent max_climb (conventions.MAX_CLIMB_M, 0.2 m); the simulator passes its agent config's value.
DEFAULT_MAX_CLIMB = MAX_CLIMB_M
# The grid's cells are the egocentric map's (5 cm).
CELL_SIZE = DEFAULT_MAP.cell_size
_NON_OBSTACLE = frozenset({MPCAT40_ID["floor"], MPCAT40_ID["ceiling"]})
_STRUCTURE_PRIORITY = frozenset({MPCAT40_ID["wall"], MPCAT40_ID["window"], MPCAT40_ID["column"]})

PointLike = Union[Sequence[float], np.ndarray]


def _centre_range(lo: float, hi: float, origin: float, cs: float, n: int) -> tuple[int, int]:
    """Index range [i0, i1) of cells whose centres lie in [lo, hi]."""
    i0 = max(math.ceil((lo - origin) / cs - 0.5 - 1e-9), 0)
    i1 = min(math.floor((hi - origin) / cs - 0.5 + 1e-9) + 1, n)
    return i0, i1


class NavGrid:
    """Navigable cells of a house (rows along +z, columns along +x, from ``origin`` = (min x, min z))."""

    def __init__(
        self,
        floor_rects: np.ndarray,
        obstacle_rects: np.ndarray,
        floor_y: float,
        agent_radius: float = DEFAULT_AGENT_RADIUS,
        cell_size: float = CELL_SIZE,
    ) -> None:
        self.cell_size = float(cell_size)
        self.floor_y = float(floor_y)
        self.agent_radius = float(agent_radius)
        r = self.agent_radius
        # Obstacles grown by the radius (a square agent footprint: the same test as the collision code).
        self.rects = np.asarray(obstacle_rects, dtype=np.float64).reshape(-1, 4) + np.array([-r, -r, r, r])
        fr = np.asarray(floor_rects, dtype=np.float64).reshape(-1, 4)
        pad = 0.3
        self.origin = np.array([fr[:, 0].min() - pad, fr[:, 1].min() - pad])
        ncols = math.ceil((fr[:, 2].max() + pad - self.origin[0]) / cell_size)
        nrows = math.ceil((fr[:, 3].max() + pad - self.origin[1]) / cell_size)
        self.shape = (nrows, ncols)
        floor = np.zeros(self.shape, dtype=bool)
        for x0, z0, x1, z1 in fr:
            c0, c1 = _centre_range(x0, x1, self.origin[0], cell_size, ncols)
            r0, r1 = _centre_range(z0, z1, self.origin[1], cell_size, nrows)
            floor[r0:r1, c0:c1] = True
        blocked = np.zeros(self.shape, dtype=bool)
        for x0, z0, x1, z1 in self.rects:
            c0, c1 = _centre_range(x0, x1, self.origin[0], cell_size, ncols)
            r0, r1 = _centre_range(z0, z1, self.origin[1], cell_size, nrows)
            blocked[r0:r1, c0:c1] = True
        self.free = floor & ~blocked
        labels, n = ndimage.label(self.free)
        if n == 0:
            self.nav = self.free.copy()
        else:
            sizes = np.bincount(labels.ravel())
            sizes[0] = 0
            self.nav = labels == int(np.argmax(sizes))

    @classmethod
    def from_house(
        cls,
        house: House,
        agent_radius: float = DEFAULT_AGENT_RADIUS,
        agent_height: float = DEFAULT_AGENT_HEIGHT,
        cell_size: float = CELL_SIZE,
        max_climb: float = DEFAULT_MAX_CLIMB,
    ) -> NavGrid:
        boxes, _, cats = house.box_array()
        fy = house.floor_y
        is_floor = cats == MPCAT40_ID["floor"]
        obstacle = (
            ~np.isin(cats, list(_NON_OBSTACLE))
            & (boxes[:, 4] > fy + max_climb)
            & (boxes[:, 1] < fy + agent_height)
        )
        return cls(
            boxes[is_floor][:, [0, 2, 3, 5]], boxes[obstacle][:, [0, 2, 3, 5]], fy, agent_radius, cell_size
        )

    # ------------------------------------------------------------------ coordinates
    def cell_of(self, x: float, z: float) -> tuple[int, int]:
        return (
            math.floor((z - self.origin[1]) / self.cell_size),
            math.floor((x - self.origin[0]) / self.cell_size),
        )

    def centre_of(self, row: int, col: int) -> tuple[float, float]:
        return (self.origin[0] + (col + 0.5) * self.cell_size, self.origin[1] + (row + 0.5) * self.cell_size)

    def in_grid(self, row: int, col: int) -> bool:
        return 0 <= row < self.shape[0] and 0 <= col < self.shape[1]

    def is_navigable_xz(self, x: float, z: float) -> bool:
        r, c = self.cell_of(x, z)
        return self.in_grid(r, c) and bool(self.nav[r, c])

    def room_coverage(self, x0: float, z0: float, x1: float, z1: float) -> tuple[int, int]:
        """(free cells, cells of the main component) whose centres lie in the rectangle."""
        c0, c1 = _centre_range(x0, x1, self.origin[0], self.cell_size, self.shape[1])
        r0, r1 = _centre_range(z0, z1, self.origin[1], self.cell_size, self.shape[0])
        return int(self.free[r0:r1, c0:c1].sum()), int(self.nav[r0:r1, c0:c1].sum())

    # ------------------------------------------------------------------ continuous geometry
    def segment_hits(self, p: np.ndarray, d: np.ndarray) -> tuple[float, int]:
        """First entry time t in [0, 1) of the segment p + t d into a grown obstacle (1.0 if none) and the
        axis of the face hit (0: an x = const face, 1: a z = const face). Rects containing p are ignored."""
        rects = self.rects
        if len(rects) == 0:
            return 1.0, -1
        px, pz = float(p[0]), float(p[1])
        dx, dz = float(d[0]), float(d[1])
        with np.errstate(divide="ignore", invalid="ignore"):
            if abs(dx) > 1e-12:
                tx1, tx2 = (rects[:, 0] - px) / dx, (rects[:, 2] - px) / dx
                txn, txf = np.minimum(tx1, tx2), np.maximum(tx1, tx2)
            else:
                inside = (rects[:, 0] < px) & (px < rects[:, 2])
                txn = np.where(inside, -np.inf, np.inf)
                txf = np.where(inside, np.inf, -np.inf)
            if abs(dz) > 1e-12:
                tz1, tz2 = (rects[:, 1] - pz) / dz, (rects[:, 3] - pz) / dz
                tzn, tzf = np.minimum(tz1, tz2), np.maximum(tz1, tz2)
            else:
                inside = (rects[:, 1] < pz) & (pz < rects[:, 3])
                tzn = np.where(inside, -np.inf, np.inf)
                tzf = np.where(inside, np.inf, -np.inf)
        t_in = np.maximum(txn, tzn)
        t_out = np.minimum(txf, tzf)
        hit = (t_in < t_out) & (t_in >= 0.0) & (t_in < 1.0)
        if not hit.any():
            return 1.0, -1
        k = int(np.argmin(np.where(hit, t_in, np.inf)))
        return float(t_in[k]), 0 if txn[k] >= tzn[k] else 1

    def line_of_sight(self, a: np.ndarray, b: np.ndarray) -> bool:
        return self.segment_hits(a, np.asarray(b) - np.asarray(a))[0] >= 1.0

    def line_of_sight_many(self, a: np.ndarray, bs: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`line_of_sight` from one point to K points: (K,) bool."""
        bs = np.asarray(bs, dtype=np.float64).reshape(-1, 2)
        rects = self.rects
        if len(rects) == 0:
            return np.ones(len(bs), dtype=bool)
        px, pz = float(a[0]), float(a[1])
        d = bs - np.array([px, pz])
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = d[:, :1]
            dz = d[:, 1:]
            tx1, tx2 = (rects[None, :, 0] - px) / dx, (rects[None, :, 2] - px) / dx
            tz1, tz2 = (rects[None, :, 1] - pz) / dz, (rects[None, :, 3] - pz) / dz
            txn, txf = np.minimum(tx1, tx2), np.maximum(tx1, tx2)
            tzn, tzf = np.minimum(tz1, tz2), np.maximum(tz1, tz2)
            ix = (rects[None, :, 0] < px) & (px < rects[None, :, 2])
            iz = (rects[None, :, 1] < pz) & (pz < rects[None, :, 3])
            zx = np.abs(dx) <= 1e-12
            zz = np.abs(dz) <= 1e-12
            txn = np.where(zx, np.where(ix, -np.inf, np.inf), txn)
            txf = np.where(zx, np.where(ix, np.inf, -np.inf), txf)
            tzn = np.where(zz, np.where(iz, -np.inf, np.inf), tzn)
            tzf = np.where(zz, np.where(iz, np.inf, -np.inf), tzf)
        t_in = np.maximum(txn, tzn)
        t_out = np.minimum(txf, tzf)
        hit = (t_in < t_out) & (t_in >= 0.0) & (t_in < 1.0)
        return ~hit.any(axis=1)


class SemanticTopdown(NamedTuple):
    """Top-down mpcat40 id map: ``ids[row, col]`` covers x = origin_x + col*cell, z = origin_z + row*cell."""

    ids: np.ndarray
    origin_xz: np.ndarray
    cell_size: float


def semantic_topdown(house: House, cell_size: float = CELL_SIZE, max_height: float = 2.0) -> SemanticTopdown:
    """The exact ground-truth map seen from above: objects over walls over floor, void (0) outside.

    Ceilings and whatever lies entirely above floor + ``max_height`` (door lintels) are ignored, so doorways
    stay open. Among objects the one with the higher top wins (a cushion on a sofa, a tv on a cabinet).
    """
    boxes, _, cats = house.box_array()
    fy = house.floor_y
    keep = (cats != MPCAT40_ID["ceiling"]) & (boxes[:, 1] < fy + max_height)
    boxes, cats = boxes[keep], cats[keep]
    lo = boxes[:, [0, 2]].min(axis=0)
    hi = boxes[:, [3, 5]].max(axis=0)
    ncols = math.ceil((hi[0] - lo[0]) / cell_size)
    nrows = math.ceil((hi[1] - lo[1]) / cell_size)
    ids = np.zeros((nrows, ncols), dtype=np.int16)
    is_floor = cats == MPCAT40_ID["floor"]
    is_struct = np.isin(cats, list(_STRUCTURE_PRIORITY))
    others = np.flatnonzero(~is_floor & ~is_struct)
    order = [
        *np.flatnonzero(is_floor),
        *np.flatnonzero(is_struct),
        *others[np.argsort(boxes[others, 4], kind="stable")],
    ]
    for k in order:
        x0, _, z0, x1, _, z1 = boxes[k]
        c0, c1 = _centre_range(x0, x1, lo[0], cell_size, ncols)
        r0, r1 = _centre_range(z0, z1, lo[1], cell_size, nrows)
        ids[r0:r1, c0:c1] = cats[k]
    return SemanticTopdown(ids, lo.astype(np.float64), float(cell_size))


class GridPathfinder:
    """habitat-sim ``PathFinder`` look-alike over a :class:`NavGrid` (method names as habitat-lab uses them)."""

    _FIELD_CACHE_SIZE = 32

    def __init__(self, grid: NavGrid, seed: Optional[int] = None) -> None:
        self.grid = grid
        self._rng = np.random.default_rng(seed)
        self._fields: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._nearest: Optional[np.ndarray] = None
        self._edt: Optional[np.ndarray] = None
        rows, cols = np.nonzero(grid.nav)
        self._nav_cells = np.stack([rows, cols], axis=1)
        if len(self._nav_cells) == 0:
            raise ValueError("the navigable grid is empty")
        cs = grid.cell_size
        lo = grid.origin + np.array([cols.min(), rows.min()]) * cs
        hi = grid.origin + np.array([cols.max() + 1, rows.max() + 1]) * cs
        self._bounds = (
            np.array([lo[0], grid.floor_y, lo[1]], dtype=np.float32),
            np.array([hi[0], grid.floor_y, hi[1]], dtype=np.float32),
        )
        xs = grid.origin[0] + (np.arange(grid.shape[1]) + 0.5) * cs
        zs = grid.origin[1] + (np.arange(grid.shape[0]) + 0.5) * cs
        self._xs, self._zs = xs, zs

    @classmethod
    def from_house(cls, house: House, **kwargs: Any) -> GridPathfinder:
        seed = kwargs.pop("seed", None)
        return cls(NavGrid.from_house(house, **kwargs), seed=seed)

    # ------------------------------------------------------------------ habitat-sim PathFinder API
    @property
    def is_loaded(self) -> bool:
        return True

    @property
    def navigable_area(self) -> float:
        return float(self.grid.nav.sum()) * self.grid.cell_size**2

    def seed(self, new_seed: int) -> None:
        self._rng = np.random.default_rng(new_seed)

    def get_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min3, max3) of the navigable area."""
        return self._bounds[0].copy(), self._bounds[1].copy()

    def is_navigable(self, point: PointLike, max_y_delta: float = 0.5) -> bool:
        p = np.asarray(point, dtype=np.float64)
        if abs(p[1] - self.grid.floor_y) > max_y_delta:
            return False
        return self.grid.is_navigable_xz(p[0], p[2])

    def snap_point(self, point: PointLike) -> np.ndarray:
        """The point itself (at floor height) if navigable, else the nearest navigable cell centre."""
        p = np.asarray(point, dtype=np.float64)
        x, z = self._snap_xz(p[0], p[2])
        return np.array([x, self.grid.floor_y, z], dtype=np.float32)

    def get_random_navigable_point(self, max_tries: int = 10, island_index: int = -1) -> np.ndarray:
        r, c = self._nav_cells[int(self._rng.integers(len(self._nav_cells)))]
        x, z = self.grid.centre_of(int(r), int(c))
        return np.array([x, self.grid.floor_y, z], dtype=np.float32)

    def get_topdown_view(self, meters_per_pixel: float, height: float, eps: float = 0.5) -> np.ndarray:
        """Boolean navigability image over :meth:`get_bounds`: rows along +z, columns along +x.

        habitat-sim's ``PathFinder::getTopDownView`` rule: ``int(span / meters_per_pixel)`` pixels per axis
        (truncated) and pixel (h, w) is the navigability of the *corner* point (min_x + w * mpp, min_z + h * mpp),
        not of a pixel centre. A point exactly on a grid-cell boundary (up to float32 noise of the bounds)
        counts in the cell above it.
        """
        lo, hi = self._bounds
        mpp32 = np.float32(meters_per_pixel)  # habitat-sim divides float spans by a float
        w = int(np.float32(hi[0] - lo[0]) / mpp32)
        h = int(np.float32(hi[2] - lo[2]) / mpp32)
        if abs(height - self.grid.floor_y) > max(eps, 0.5):
            return np.zeros((h, w), dtype=bool)
        xs = float(lo[0]) + np.arange(w) * meters_per_pixel
        zs = float(lo[2]) + np.arange(h) * meters_per_pixel
        cs = self.grid.cell_size
        cols = np.floor((xs - self.grid.origin[0]) / cs + 1e-4).astype(np.int64)
        rows = np.floor((zs - self.grid.origin[1]) / cs + 1e-4).astype(np.int64)
        ok_c = (cols >= 0) & (cols < self.grid.shape[1])
        ok_r = (rows >= 0) & (rows < self.grid.shape[0])
        out = self.grid.nav[np.clip(rows, 0, self.grid.shape[0] - 1)][
            :, np.clip(cols, 0, self.grid.shape[1] - 1)
        ]
        return out & ok_r[:, None] & ok_c[None, :]

    def distance_to_closest_obstacle(self, pt: PointLike, max_search_radius: float = 2.0) -> float:
        if self._edt is None:
            self._edt = ndimage.distance_transform_edt(self.grid.nav) * self.grid.cell_size
        p = np.asarray(pt, dtype=np.float64)
        r, c = self.grid.cell_of(p[0], p[2])
        if not self.grid.in_grid(r, c):
            return 0.0
        return float(min(self._edt[r, c], max_search_radius))

    def try_step(self, start: PointLike, end: PointLike) -> np.ndarray:
        """Move from ``start`` towards ``end``, sliding along obstacles (as a navmesh ``tryMove`` does)."""
        return self._step(start, end, slide=True)

    def try_step_no_sliding(self, start: PointLike, end: PointLike) -> np.ndarray:
        return self._step(start, end, slide=False)

    def geodesic_distance(self, a: PointLike, b: Union[PointLike, Sequence[PointLike]]) -> float:
        """Shortest navigable path length from ``a`` to the nearest of ``b`` (one point or a list); inf if none."""
        goals = self._as_goal_list(b)
        a3 = np.asarray(a, dtype=np.float64)
        ax, az = self._snap_xz(a3[0], a3[2])
        pa = np.array([ax, az])
        gxz = np.array([self._snap_xz(g[0], g[2]) for g in goals])
        euclid = np.hypot(gxz[:, 0] - ax, gxz[:, 1] - az)
        vis = self.grid.line_of_sight_many(pa, gxz)
        best = float(euclid[vis].min()) if vis.any() else math.inf
        if vis.all():
            return best
        field = self._field(gxz)
        return min(best, self._field_value(field, ax, az))

    def find_path(self, a: Any, b: Optional[PointLike] = None) -> Any:
        """Straight shortest path points [a, ..., b] (string-pulled); [] if unreachable.

        Also accepts a habitat-sim-like path object (``requested_start`` + ``requested_end`` or
        ``requested_ends``): fills its ``points`` and ``geodesic_distance`` and returns whether a path exists.
        """
        if b is None and hasattr(a, "requested_start"):
            ends = getattr(a, "requested_ends", None)
            ends = [a.requested_end] if ends is None else list(ends)
            start = np.asarray(a.requested_start, dtype=np.float64)
            gd = [self.geodesic_distance(start, e) for e in ends]
            k = int(np.argmin(gd))
            a.points = self._path(start, np.asarray(ends[k], dtype=np.float64))
            a.geodesic_distance = gd[k]
            return bool(a.points)
        return self._path(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))

    # ------------------------------------------------------------------ internals
    def _as_goal_list(self, b: Any) -> list[np.ndarray]:
        arr = np.asarray(b, dtype=np.float64)
        if arr.ndim == 1:
            return [arr]
        return list(arr.reshape(-1, 3))

    def _snap_xz(self, x: float, z: float) -> tuple[float, float]:
        g = self.grid
        r, c = g.cell_of(x, z)
        if g.in_grid(r, c) and g.nav[r, c]:
            return float(x), float(z)
        if self._nearest is None:
            _, idx = ndimage.distance_transform_edt(~g.nav, return_indices=True)
            self._nearest = idx.astype(np.int32)
        rr = min(max(r, 0), g.shape[0] - 1)
        cc = min(max(c, 0), g.shape[1] - 1)
        nr, nc = self._nearest[:, rr, cc]
        return g.centre_of(int(nr), int(nc))

    def _field(self, gxz: np.ndarray) -> np.ndarray:
        """Geodesic distance field (metres, inf off the grid) to the goal set, cached (LRU)."""
        import skfmm

        key = tuple(np.round(gxz, 3).ravel().tolist())
        hit = self._fields.get(key)
        if hit is not None:
            self._fields.move_to_end(key)
            return hit
        g = self.grid
        cs = g.cell_size
        # Zero level = a circle of one cell around each goal: skfmm interpolates it sub-cell exactly.
        radius = cs
        phi = np.full(g.shape, np.inf)
        for gx, gz in gxz:
            phi = np.minimum(phi, np.hypot(self._xs[None, :] - gx, self._zs[:, None] - gz))
        phi -= radius
        d = skfmm.distance(np.ma.MaskedArray(phi, mask=~g.nav), dx=cs)
        field = np.ma.filled(d, np.inf).astype(np.float32) + np.float32(radius)
        field[~g.nav] = np.inf
        self._fields[key] = field
        if len(self._fields) > self._FIELD_CACHE_SIZE:
            self._fields.popitem(last=False)
        return field

    def _field_value(self, field: np.ndarray, x: float, z: float) -> float:
        g = self.grid
        r, c = g.cell_of(x, z)
        best = math.inf
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if g.in_grid(rr, cc) and math.isfinite(field[rr, cc]):
                    cx, cz = g.centre_of(rr, cc)
                    best = min(best, float(field[rr, cc]) + math.hypot(x - cx, z - cz))
        return best

    def _path(self, a3: np.ndarray, b3: np.ndarray) -> list[np.ndarray]:
        g = self.grid
        fy = g.floor_y
        ax, az = self._snap_xz(a3[0], a3[2])
        bx, bz = self._snap_xz(b3[0], b3[2])
        pa, pb = np.array([ax, az]), np.array([bx, bz])

        def p3(p: np.ndarray) -> np.ndarray:
            return np.array([p[0], fy, p[1]], dtype=np.float32)

        if g.line_of_sight(pa, pb):
            return [p3(pa), p3(pb)]
        field = self._field(pb[None, :])
        r, c = g.cell_of(ax, az)
        if not g.in_grid(r, c) or not math.isfinite(field[r, c]):
            return []
        cells = [(r, c)]
        goal_r, goal_c = g.cell_of(bx, bz)
        for _ in range(g.shape[0] * g.shape[1]):
            if (r, c) == (goal_r, goal_c):
                break
            best, nxt = field[r, c], None
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    rr, cc = r + dr, c + dc
                    if (dr or dc) and g.in_grid(rr, cc) and field[rr, cc] < best:
                        best, nxt = field[rr, cc], (rr, cc)
            if nxt is None:
                break
            r, c = nxt
            cells.append(nxt)
        pts = np.array([pa] + [g.centre_of(rr, cc) for rr, cc in cells[1:]] + [pb])
        out = [pa]
        i = 0
        while i < len(pts) - 1:
            vis = g.line_of_sight_many(pts[i], pts[i + 1 :])
            # Furthest point of the visible prefix (the first blocked one ends it).
            blocked = np.flatnonzero(~vis)
            j = i + (int(blocked[0]) if len(blocked) else len(vis))
            j = max(j, i + 1)
            out.append(pts[j])
            i = j
        return [p3(p) for p in out]

    def _step(self, start: PointLike, end: PointLike, slide: bool) -> np.ndarray:
        s = np.asarray(start, dtype=np.float64)
        e = np.asarray(end, dtype=np.float64)
        p = s[[0, 2]].copy()
        d = e[[0, 2]] - p
        eps = 1e-4
        for _ in range(3 if slide else 1):
            n = float(np.hypot(*d))
            if n < 1e-9:
                break
            t, axis = self.grid.segment_hits(p, d)
            if t >= 1.0:
                p = p + d
                break
            t_stop = max(t - eps / n, 0.0)
            p = p + d * t_stop
            if not slide:
                break
            d = d * (1.0 - t_stop)
            d[axis] = 0.0  # keep the motion along the face that was hit
        return np.array([p[0], s[1], p[1]], dtype=np.float32)
