"""Navigability grid, geodesic distances, shortest paths and collision for the embedded world.

The grid is computed from the exact box geometry: a 5 cm cell is navigable when its centre lies on a floor
and farther than the agent radius from every obstacle footprint (an obstacle is any box reaching into the band
between floor + ``max_climb`` and floor + agent height: lintels, ceilings and wall-mounted objects above the
agent do not block), so grown footprints have round corners as recast's eroded navmesh does. Only the largest
4-connected component is kept, as a navmesh without islands. Collision uses the same rounded footprints in
continuous coordinates, and a blocked move ends where Detour's ``moveAlongSurface`` ends it (the reachable free
point nearest the target), so a pose that motion can reach is navigable up to one cell. Given habitat-sim's
navmesh of the scene, motion is habitat-sim's own on it instead (:mod:`.navmesh`). :class:`GridPathfinder`
mirrors the method names of habitat-sim's ``PathFinder`` that habitat-lab uses.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any, NamedTuple, Optional, Union

import numpy as np
from scipy import ndimage

from habitat_extensions.conventions import DEFAULT_MAP, MAX_CLIMB_M
from habitat_extensions.embedded.worlds.model import House
from habitat_extensions.embedded.worlds.navmesh import DetourNavMesh
from habitat_extensions.semantics import MPCAT40_ID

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


# try_step's local solve (see NavGrid.slide): raster cell, search disc margin beyond Detour's half-move radius
# (two raster cells; wider ones, 0.03-0.1 m, let the agent round corners that Detour does not, and cost 1-2 %
# of blocked moves within 1 cm of habitat-sim's), and the clearance beyond the agent radius a free point needs
# (a stopped agent keeps twice that: 0.2 mm).
# "round": obstacles are the points within the agent radius of a box, and a blocked step ends where Detour's
# moveAlongSurface ends it (habitat-sim's motion). "square": boxes grown by the radius along x and z, and a
# blocked step slides along the face it hit: format-1 scenes, whose datasets' reference actions replay exactly
# only with it.
OBSTACLE_CORNERS = ("round", "square")
SLIDE_RASTER = 0.005
SLIDE_SEARCH_MARGIN = 0.01
_FREE_EPS = 1e-4


def _box_distances(boxes: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, M) Euclidean distance from each of N xz points to each (x0, z0, x1, z1) box (0 inside)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    dx = np.maximum(np.maximum(b[None, :, 0] - pts[:, :1], pts[:, :1] - b[None, :, 2]), 0.0)
    dz = np.maximum(np.maximum(b[None, :, 1] - pts[:, 1:], pts[:, 1:] - b[None, :, 3]), 0.0)
    return np.sqrt(dx**2 + dz**2)


def _nearest_on_boundary(box: np.ndarray, e: np.ndarray, near: np.ndarray, dist: float) -> np.ndarray:
    """The point nearest ``e`` on the part of the box's ``dist``-grown boundary (round corners) that the
    point ``near`` (outside the box) faces: a side's line, or a corner's circle."""
    x0, z0, x1, z1 = box
    out_x = near[0] < x0 or near[0] > x1
    out_z = near[1] < z0 or near[1] > z1
    if out_x and out_z:  # a corner's circle
        c = np.array([x0 if near[0] < x0 else x1, z0 if near[1] < z0 else z1])
        gap = e - c
        n = float(np.hypot(*gap))
        return c + gap * (dist / n) if n > 1e-12 else near.copy()
    if out_x:  # a side x = const
        return np.array([x0 - dist if near[0] < x0 else x1 + dist, min(max(e[1], z0), z1)])
    return np.array([min(max(e[0], x0), x1), z0 - dist if near[1] < z0 else z1 + dist])


def _boundaries_meet(a: np.ndarray, b: np.ndarray, dist: float) -> list[np.ndarray]:
    """The points at exactly ``dist`` from both boxes: where their grown boundaries (sides and round corners)
    cross."""
    lines_a = [(0, a[0] - dist), (0, a[2] + dist), (1, a[1] - dist), (1, a[3] + dist)]
    lines_b = [(0, b[0] - dist), (0, b[2] + dist), (1, b[1] - dist), (1, b[3] + dist)]
    corners_a = [np.array([x, z]) for x in (a[0], a[2]) for z in (a[1], a[3])]
    corners_b = [np.array([x, z]) for x in (b[0], b[2]) for z in (b[1], b[3])]
    out: list[np.ndarray] = []
    for axis_a, va in lines_a:
        for axis_b, vb in lines_b:
            if axis_a != axis_b:
                out.append(np.array([va, vb]) if axis_a == 0 else np.array([vb, va]))
    for lines, corners in ((lines_a, corners_b), (lines_b, corners_a)):
        for axis, v in lines:
            for c in corners:
                h2 = dist * dist - (v - c[axis]) ** 2
                if h2 >= 0.0:
                    for sign in (-1.0, 1.0):
                        q = c.copy()
                        q[axis] = v
                        q[1 - axis] += sign * math.sqrt(h2)
                        out.append(q)
    for ca in corners_a:
        for cb in corners_b:
            gap = cb - ca
            n = float(np.hypot(*gap))
            if 1e-12 < n <= 2 * dist:
                mid = ca + gap / 2
                h = math.sqrt(max(dist * dist - (n / 2) ** 2, 0.0))
                normal = np.array([-gap[1], gap[0]]) / n
                out.extend([mid + h * normal, mid - h * normal])
    return [q for q in out if abs(_box_distances(np.stack([a, b]), q)[0] - dist).max() < 1e-9]


class NavGrid:
    """Navigable cells of a house (rows along +z, columns along +x, from ``origin`` = (min x, min z)).

    An obstacle is its box's footprint grown by the agent radius with round corners (the set of points within
    the radius of the box), as recast erodes a navmesh: the agent is a disc, so it passes a box's corner
    closer than the radius along both axes at once. ``corners="square"`` (format-1 scenes) grows the box by
    the radius along x and z instead (see :data:`OBSTACLE_CORNERS`).
    """

    def __init__(
        self,
        floor_rects: np.ndarray,
        obstacle_rects: np.ndarray,
        floor_y: float,
        agent_radius: float = DEFAULT_AGENT_RADIUS,
        cell_size: float = CELL_SIZE,
        corners: str = "round",
    ) -> None:
        if corners not in OBSTACLE_CORNERS:
            raise ValueError(f"obstacle corners must be one of {OBSTACLE_CORNERS}, got {corners!r}")
        self.corners = corners
        self.cell_size = float(cell_size)
        self.floor_y = float(floor_y)
        self.agent_radius = float(agent_radius)
        r = self.agent_radius
        # (x0, z0, x1, z1) footprints; an obstacle is every point within ``r`` of one.
        self.boxes = np.asarray(obstacle_rects, dtype=np.float64).reshape(-1, 4)
        self.floor_rects = np.asarray(floor_rects, dtype=np.float64).reshape(-1, 4)
        b = self.boxes
        fr = self.floor_rects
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
        for x0, z0, x1, z1 in b:
            c0, c1 = _centre_range(x0 - r, x1 + r, self.origin[0], cell_size, ncols)
            r0, r1 = _centre_range(z0 - r, z1 + r, self.origin[1], cell_size, nrows)
            xs = self.origin[0] + (np.arange(c0, c1) + 0.5) * cell_size
            zs = self.origin[1] + (np.arange(r0, r1) + 0.5) * cell_size
            if corners == "square":
                blocked[r0:r1, c0:c1] = True
                continue
            dx = np.maximum(np.maximum(x0 - xs, xs - x1), 0.0)
            dz = np.maximum(np.maximum(z0 - zs, zs - z1), 0.0)
            blocked[r0:r1, c0:c1] |= dz[:, None] ** 2 + dx[None, :] ** 2 <= r * r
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
            boxes[is_floor][:, [0, 2, 3, 5]],
            boxes[obstacle][:, [0, 2, 3, 5]],
            fy,
            agent_radius,
            cell_size,
            house.obstacle_corners,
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
    def entry_times(self, a: np.ndarray, ds: np.ndarray) -> np.ndarray:
        """(K,) first time t in [0, 1) at which each segment a + t ds[k] enters an obstacle (inf if none).
        Obstacle parts that already contain ``a`` are ignored, so a point on a boundary can leave it."""
        ds = np.asarray(ds, dtype=np.float64).reshape(-1, 2)
        r = self.agent_radius
        px, pz = float(a[0]), float(a[1])
        ends = np.array([px, pz]) + ds
        lo = np.minimum(ends.min(axis=0, initial=np.inf), (px, pz)) - r
        hi = np.maximum(ends.max(axis=0, initial=-np.inf), (px, pz)) + r
        b = self.boxes
        b = b[(b[:, 0] <= hi[0]) & (b[:, 2] >= lo[0]) & (b[:, 1] <= hi[1]) & (b[:, 3] >= lo[1])]
        if len(b) == 0:
            return np.full(len(ds), np.inf)
        if self.corners == "square":
            return self._slab_entries(px, pz, ds, b + np.array([-r, -r, r, r]))[0]
        # The rounded footprint as parts: the box grown along x, grown along z, and a disc at each corner.
        rects = np.concatenate([b + np.array([-r, 0.0, r, 0.0]), b + np.array([0.0, -r, 0.0, r])])
        discs = np.concatenate([b[:, [0, 1]], b[:, [2, 1]], b[:, [0, 3]], b[:, [2, 3]]])
        t_slab = self._slab_entries(px, pz, ds, rects)[0]
        # Discs: |a + t d - c| = r, entering at the smaller root; discs containing a are ignored.
        rel = np.array([px, pz]) - discs  # (4M, 2)
        qa = (ds**2).sum(axis=1)[:, None]
        qb = ds @ rel.T  # half the linear coefficient
        qc = (rel**2).sum(axis=1)[None, :] - r * r
        disc = qb**2 - qa * qc
        with np.errstate(divide="ignore", invalid="ignore"):
            t_disc = (-qb - np.sqrt(np.maximum(disc, 0.0))) / qa
        disc_hit = (disc > 0.0) & (qc > 0.0) & (t_disc >= 0.0) & (t_disc < 1.0)
        t_disc = np.where(disc_hit, t_disc, np.inf).min(axis=1)
        return np.minimum(t_slab, t_disc)

    @staticmethod
    def _slab_entries(
        px: float, pz: float, ds: np.ndarray, rects: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(K,) first entry times in [0, 1) into the (x0, z0, x1, z1) rects (inf if none; rects containing the
        start ignored) and the axis of the face entered (0: x = const, 1: z = const)."""
        dx, dz = ds[:, :1], ds[:, 1:]
        with np.errstate(divide="ignore", invalid="ignore"):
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
        hit = (t_in < np.minimum(txf, tzf)) & (t_in >= 0.0) & (t_in < 1.0)
        t_hit = np.where(hit, t_in, np.inf)
        first = np.argmin(t_hit, axis=1) if t_hit.shape[1] else np.zeros(len(ds), dtype=np.int64)
        rows = np.arange(len(ds))
        axis = np.where(txn[rows, first] >= tzn[rows, first], 0, 1) if t_hit.shape[1] else first
        return t_hit.min(axis=1, initial=np.inf), axis

    def move(self, p: np.ndarray, e: np.ndarray, slide: bool) -> np.ndarray:
        """Where a move from xz ``p`` towards xz ``e`` ends, in this grid's motion (:data:`OBSTACLE_CORNERS`);
        without ``slide``, where it first meets an obstacle."""
        if self.corners == "square":
            return self.square_slide(p, e, slide)
        d = e - p
        t = float(self.entry_times(p, d[None])[0])
        if not math.isfinite(t):
            return e.copy()
        if slide:
            return self.slide(p, e)
        return p + d * max(t - _FREE_EPS / float(np.hypot(*d)), 0.0)

    def square_slide(self, p: np.ndarray, e: np.ndarray, slide: bool) -> np.ndarray:
        """The "square" motion: move until a grown box's face, then on along that face (up to 3 faces)."""
        r = self.agent_radius
        q = np.asarray(p, dtype=np.float64)[:2].copy()
        d = np.asarray(e, dtype=np.float64)[:2] - q
        grown = self.boxes + np.array([-r, -r, r, r])
        for _ in range(3 if slide else 1):
            n = float(np.hypot(*d))
            if n < 1e-9:
                break
            t, axis = self._slab_entries(float(q[0]), float(q[1]), d[None], grown)
            if not math.isfinite(float(t[0])):
                q = q + d
                break
            t_stop = max(float(t[0]) - _FREE_EPS / n, 0.0)
            q = q + d * t_stop
            if not slide:
                break
            d = d * (1.0 - t_stop)
            d[int(axis[0])] = 0.0  # keep the motion along the face that was hit
        return q

    def line_of_sight(self, a: np.ndarray, b: np.ndarray) -> bool:
        return bool(self.line_of_sight_many(a, np.asarray(b, dtype=np.float64)[None])[0])

    def line_of_sight_many(self, a: np.ndarray, bs: np.ndarray) -> np.ndarray:
        """(K,) whether the straight segment from ``a`` to each of the K points stays out of every obstacle."""
        bs = np.asarray(bs, dtype=np.float64).reshape(-1, 2)
        return ~np.isfinite(self.entry_times(a, bs - np.asarray(a, dtype=np.float64)[:2]))

    def clearance(self, points: np.ndarray, boxes: Optional[np.ndarray] = None) -> np.ndarray:
        """(N,) distance from each point to the nearest obstacle footprint (0 inside one; inf if none)."""
        d = _box_distances(self.boxes if boxes is None else boxes, points)
        return d.min(axis=1) if d.shape[1] else np.full(len(d), np.inf)

    def slide(self, p: np.ndarray, e: np.ndarray) -> np.ndarray:
        """Where a move from ``p`` towards the blocked target ``e`` ends: the free point nearest ``e`` among
        those reachable from ``p`` near the move, as Detour's ``moveAlongSurface`` (habitat-sim's try_step)
        answers. That is ``e`` itself when a way around a corner reaches it, else a point on the nearest wall
        or where two walls meet. As in habitat-sim, a slide round a corner may end a little farther from ``p``
        than ``e`` is (capping it at the step's length put 1.3 % more blocked moves off habitat-sim's).

        Solved on a local raster of :data:`SLIDE_RASTER` cells inside the search disc (Detour's: centred
        between ``p`` and ``e``, grown by :data:`SLIDE_SEARCH_MARGIN`), then refined onto the exact boundary.
        """
        r = self.agent_radius
        p = np.asarray(p, dtype=np.float64)[:2]
        e = np.asarray(e, dtype=np.float64)[:2]
        step = float(np.hypot(*(e - p)))
        centre = (p + e) / 2
        rho = step / 2 + SLIDE_SEARCH_MARGIN
        near = self.boxes[_box_distances(self.boxes, centre)[0] <= rho + r]
        floors = self.floor_rects[_box_distances(self.floor_rects, centre)[0] <= rho]
        k = math.ceil(rho / SLIDE_RASTER)
        offsets = np.arange(-k, k + 1) * SLIDE_RASTER
        gx, gz = np.meshgrid(centre[0] + offsets, centre[1] + offsets)  # rows along z
        pts = np.stack([gx.ravel(), gz.ravel()], axis=1)
        from_p = np.hypot(pts[:, 0] - p[0], pts[:, 1] - p[1])
        in_disc = (offsets[None, :] ** 2 + offsets[:, None] ** 2 <= rho * rho).ravel()

        def allowed(q: np.ndarray) -> np.ndarray:
            """Free: on a floor and clear of every obstacle."""
            on_floor = (_box_distances(floors, q) == 0.0).any(axis=1)
            return on_floor & (self.clearance(q, near) > r + _FREE_EPS)

        labels, _ = ndimage.label((in_disc & allowed(pts)).reshape(gx.shape))
        flat = labels.ravel()
        # p's raster cell: the free node nearest p (p lies within a cell of the raster's nodes).
        starts = np.flatnonzero((flat > 0) & (from_p <= 1.5 * SLIDE_RASTER))
        if len(starts) == 0:
            return p.copy()
        reach = np.flatnonzero(flat == flat[starts[np.argmin(from_p[starts])]])
        to_e = np.hypot(pts[reach, 0] - e[0], pts[reach, 1] - e[1])
        if float(to_e.min()) <= 1.5 * SLIDE_RASTER and allowed(e[None])[0]:
            return e.copy()
        q0 = pts[reach[int(np.argmin(to_e))]]
        # Refine onto the exact boundary next to q0: the point nearest e on one obstacle's boundary, or a
        # point where two boundaries meet (a concave corner); exact, so an agent pinned in a corner stays put.
        dist = r + 2 * _FREE_EPS
        touching = near[_box_distances(near, q0)[0] <= r + 2 * SLIDE_RASTER]
        candidates = [_nearest_on_boundary(box, e, q0, dist) for box in touching]
        for a in range(len(touching)):
            for b in range(a + 1, len(touching)):
                candidates.extend(_boundaries_meet(touching[a], touching[b], dist))
        if not candidates:
            return q0
        cand = np.asarray(candidates).reshape(-1, 2)
        cand = cand[(np.hypot(cand[:, 0] - q0[0], cand[:, 1] - q0[1]) <= 2 * SLIDE_RASTER) & allowed(cand)]
        if len(cand) == 0:
            return q0
        return cand[int(np.argmin(np.hypot(cand[:, 0] - e[0], cand[:, 1] - e[1])))]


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

    def __init__(
        self, grid: NavGrid, seed: Optional[int] = None, navmesh: Optional[DetourNavMesh] = None
    ) -> None:
        """``navmesh``: habitat-sim's navmesh of the scene; when given, ``try_step`` moves on it exactly as
        habitat-sim does (geodesics, sampling and navigability stay the grid's)."""
        self.grid = grid
        self.navmesh = navmesh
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

    def geodesic_field(self, goal: PointLike) -> np.ndarray:
        """Geodesic distance (metres) from the centre of every grid cell to ``goal``: an array of the grid's
        shape, inf off the navigable cells (one fast-marching solve, cached like :meth:`geodesic_distance`'s)."""
        g3 = np.asarray(goal, dtype=np.float64)
        return self._field(np.array([self._snap_xz(g3[0], g3[2])]))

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
        if self.navmesh is not None:
            return self.navmesh.try_step(start, end, allow_sliding=slide)
        s = np.asarray(start, dtype=np.float64)
        p, e = s[[0, 2]], np.asarray(end, dtype=np.float64)[[0, 2]]
        d = e - p
        n = float(np.hypot(*d))
        q = p if n < 1e-9 else self.grid.move(p, e, slide)
        return np.array([q[0], s[1], q[1]], dtype=np.float32)
