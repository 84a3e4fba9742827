"""habitat-sim's ``.navmesh`` files read without habitat-sim, and its ``try_step`` on them.

A ``.navmesh`` is what ``PathFinder.save_nav_mesh`` writes: habitat-sim's set header (``MSET``, version, tile
count, ``dtNavMeshParams``, then its ``NavMeshSettings`` from version 2), and per tile a (tile ref, size) header
and Detour's tile data (``DNAV`` version 7: ``dtMeshHeader``, vertices, polygons, links, detail meshes, detail
vertices and triangles, BV tree, off-mesh connections; each part 4-byte aligned). habitat-sim builds one tile.

:meth:`DetourNavMesh.try_step` is habitat-sim's ``PathFinder::tryStep`` (``src/esp/nav/PathFinder.cpp``) over
Detour's ``findNearestPoly``, ``moveAlongSurface`` and ``getPolyHeight`` (``DetourNavMeshQuery.cpp``), ported
with habitat-sim's query filter (walkable polygons only; those of under 1e-5 m^2 disabled at load) and island
system, so an agent moved by it ends where habitat-sim's ends on the same navmesh (to float32 rounding).
The embedded simulator moves on it when a scene has one (:mod:`habitat_extensions.embedded.scenes`).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from pathlib import Path
from typing import Optional, Union

import numpy as np

PointLike = Union[Sequence[float], np.ndarray]

_SET_MAGIC = ord("M") << 24 | ord("S") << 16 | ord("E") << 8 | ord("T")
_TILE_MAGIC = ord("D") << 24 | ord("N") << 16 | ord("A") << 8 | ord("V")
_TILE_VERSION = 7
_SET_HEADER = struct.Struct("<3i3f2f2i")  # magic, version, numTiles, dtNavMeshParams
_TILE_HEADER = struct.Struct("<Ii")  # dtTileRef (32-bit refs: habitat-sim does not define DT_POLYREF64), size
_MESH_HEADER = struct.Struct("<6I9i3f3f3ff")
_VERTS_PER_POLYGON = 6
_POLY = np.dtype(
    [
        ("first_link", "<u4"),
        ("verts", "<u2", (_VERTS_PER_POLYGON,)),
        ("neis", "<u2", (_VERTS_PER_POLYGON,)),
        ("flags", "<u2"),
        ("vert_count", "u1"),
        ("area_and_type", "u1"),
    ]
)
_DETAIL = np.dtype(
    [("vert_base", "<u4"), ("tri_base", "<u4"), ("vert_count", "u1"), ("tri_count", "u1")], align=True
)
_LINK_SIZE = 12  # dtLink: ref, next, edge, side, bmin, bmax
_BV_NODE = np.dtype([("bmin", "<u2", (3,)), ("bmax", "<u2", (3,)), ("i", "<i4")])
_OFFMESH_SIZE = 36  # dtOffMeshConnection: pos[6], rad, poly, flags, side, userId
_EXT_LINK = 0x8000
_POLYFLAGS_WALK = 0x01  # habitat-sim's filter includes only these; it disables zero-area polygons at load
_MIN_POLY_AREA = 1e-5
# habitat-sim's projectToPoly search box (half extents, metres) and Detour's moveAlongSurface limits.
POLY_PICK_HALF_EXTENTS = (2.0, 4.0, 2.0)
_MAX_STACK = 48
_NODE_POOL = 64
_NUDGE = np.float32(1e-4)  # habitat-sim's nudge off an edge shared by two islands (0.1 mm)


class NavMeshFormatError(ValueError):
    """A file that is not a habitat-sim navmesh this reader understands; the message names the file."""


# Detour computes in float32, and ties between candidate points are decided there (a slide into a corner
# may find two wall points equally near in float32 and keep the first): so does this port. Every point is a
# float32 array and every constant a float32 scalar (numpy 1.x would widen float32 with a Python float).
_F0, _F1, _HALF, _TWO = np.float32(0), np.float32(1), np.float32(0.5), np.float32(2)
_EPS = np.float32(1e-6)
_SEARCH_MARGIN = np.float32(0.001)


def _align4(n: int) -> int:
    return (n + 3) & ~3


def _f32(p: PointLike) -> np.ndarray:
    return np.asarray(p, dtype=np.float32)


def _seg_dist_sqr_2d(pt: np.ndarray, p: np.ndarray, q: np.ndarray) -> tuple[np.float32, np.float32]:
    """Detour's dtDistancePtSegSqr2D on (x, z): squared distance from ``pt`` to segment pq, and its t."""
    pqx, pqz = q[0] - p[0], q[2] - p[2]
    dx, dz = pt[0] - p[0], pt[2] - p[2]
    d = pqx * pqx + pqz * pqz
    t = pqx * dx + pqz * dz
    if d > 0:
        t = t / d
    t = min(max(t, _F0), _F1)
    dx, dz = p[0] + t * pqx - pt[0], p[2] + t * pqz - pt[2]
    return dx * dx + dz * dz, t


def _lerp(a: np.ndarray, b: np.ndarray, t: np.float32) -> np.ndarray:
    """Detour's dtVlerp."""
    return a + (b - a) * t


def _point_in_polygon(pt: np.ndarray, verts: np.ndarray) -> bool:
    """Detour's dtPointInPolygon (pnpoly on x, z)."""
    inside = False
    n = len(verts)
    j = n - 1
    for i in range(n):
        vi, vj = verts[i], verts[j]
        if (vi[2] > pt[2]) != (vj[2] > pt[2]) and pt[0] < (vj[0] - vi[0]) * (pt[2] - vi[2]) / (
            vj[2] - vi[2]
        ) + vi[0]:
            inside = not inside
        j = i
    return inside


def _height_on_triangle(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> Optional[np.float32]:
    """Detour's dtClosestHeightPointTriangle: the triangle's height under ``p`` (None outside it)."""
    v0, v1, v2 = c - a, b - a, p - a
    denom = v0[0] * v1[2] - v0[2] * v1[0]
    if abs(denom) < _EPS:
        return None
    u = v1[2] * v2[0] - v1[0] * v2[2]
    v = v0[0] * v2[2] - v0[2] * v2[0]
    if denom < 0:
        denom, u, v = -denom, -u, -v
    if u >= 0 and v >= 0 and u + v <= denom:
        return a[1] + (v0[1] * u + v1[1] * v) / denom
    return None


class DetourNavMesh:
    """One tile of a habitat-sim navmesh: polygons (indices into ``verts``), their neighbours, detail meshes.

    ``verts``: (V, 3) float32 world points; ``polys``: structured array (P,) of Detour's dtPoly;
    ``passable``: (P,) whether habitat-sim's query filter lets a query use each polygon;
    ``island``: (P,) each polygon's island in habitat-sim's numbering.
    """

    def __init__(self, path: Path, data: bytes) -> None:
        """``data``: one tile's bytes (Detour's layout) read from ``path`` (named in every error)."""
        self.path = path
        if len(data) < _MESH_HEADER.size:
            raise NavMeshFormatError(f"{path}: tile data of {len(data)} bytes, shorter than its header")
        header = _MESH_HEADER.unpack_from(data, 0)
        magic, version = header[0], header[1]
        if magic != _TILE_MAGIC or version != _TILE_VERSION:
            raise NavMeshFormatError(
                f"{path}: tile data is not Detour's DNAV version {_TILE_VERSION} (magic {magic:#x}, version {version})"
            )
        counts = header[6:14]
        (poly_count, vert_count, max_link, detail_mesh_count, detail_vert_count, detail_tri_count, bv_count,
         offmesh_count) = counts  # fmt: skip
        if min(counts) < 0:
            raise NavMeshFormatError(f"{path}: negative counts in the tile header {counts}")
        if offmesh_count or detail_mesh_count != poly_count:
            raise NavMeshFormatError(
                f"{path}: {offmesh_count} off-mesh connections, {detail_mesh_count} detail meshes for "
                f"{poly_count} polygons: not a navmesh habitat-sim builds"
            )
        # header[14] is offMeshBase.
        self.walkable_height, self.walkable_radius, self.walkable_climb = (
            np.float32(v) for v in header[15:18]
        )
        self._tile_bmin = np.array(header[18:21], dtype=np.float32)
        self._tile_bmax = np.array(header[21:24], dtype=np.float32)
        self._quant = np.float32(header[24])
        sections = {}
        off = _align4(_MESH_HEADER.size)
        for name, dtype, count in (
            ("verts", np.dtype("<f4"), vert_count * 3),
            ("polys", _POLY, poly_count),
            ("links", np.dtype("u1"), max_link * _LINK_SIZE),
            ("detail", _DETAIL, detail_mesh_count),
            ("detail_verts", np.dtype("<f4"), detail_vert_count * 3),
            ("detail_tris", np.dtype("u1"), detail_tri_count * 4),
            ("bv_tree", _BV_NODE, bv_count),
        ):
            if off + dtype.itemsize * count > len(data):
                raise NavMeshFormatError(f"{path}: tile data of {len(data)} bytes ends inside its {name}")
            sections[name] = np.frombuffer(data, dtype, count, off).copy()
            off += _align4(dtype.itemsize * count)
        self.verts = sections["verts"].reshape(-1, 3)
        self.polys = sections["polys"]
        self.detail = sections["detail"]
        self.detail_verts = sections["detail_verts"].reshape(-1, 3)
        self.detail_tris = sections["detail_tris"].reshape(-1, 4)
        self.bv_tree = sections["bv_tree"]
        self._check_indices()
        self._poly_verts = [self.verts[p["verts"][: p["vert_count"]]] for p in self.polys]
        # Per polygon: its detail triangles' points (T, 3, 3), their vertex indices (T, 3) and edge flags.
        self._tris: list[tuple[np.ndarray, np.ndarray, list[int]]] = []
        for poly, det in zip(self.polys, self.detail):
            nv = int(poly["vert_count"])
            idx = self.detail_tris[det["tri_base"] : det["tri_base"] + det["tri_count"]]
            own = self.verts[poly["verts"][:nv]]
            pts = np.array(
                [
                    [own[k] if k < nv else self.detail_verts[det["vert_base"] + k - nv] for k in t[:3]]
                    for t in idx
                ]
            ).reshape(-1, 3, 3)
            self._tris.append((pts, idx[:, :3].astype(np.int64), [int(f) for f in idx[:, 3]]))
        self._lo = np.array([v.min(axis=0) for v in self._poly_verts])  # vertex bounds (no BV tree)
        self._hi = np.array([v.max(axis=0) for v in self._poly_verts])
        self._leaves = self.bv_tree[self.bv_tree["i"] >= 0]
        # Scoring bounds of findNearestPoly: the detail surface's (it may lie above or below the vertices).
        surfaces = [t[0].reshape(-1, 3) if len(t[0]) else v for t, v in zip(self._tris, self._poly_verts)]
        self._surface_lo = np.array([pts.min(axis=0) for pts in surfaces])
        self._surface_hi = np.array([pts.max(axis=0) for pts in surfaces])
        # habitat-sim at load: islands over the walkable polygons, then zero-area polygons disabled.
        self.passable = (self.polys["flags"] & _POLYFLAGS_WALK) != 0
        self.island = self._islands()
        self.passable &= np.array([self._area(p) >= _MIN_POLY_AREA for p in range(poly_count)], dtype=bool)

    def _check_indices(self) -> None:
        """Every index in the tile points inside it (a damaged file would fail later, far from its cause)."""
        polys, n_poly = self.polys, len(self.polys)
        nv = polys["vert_count"].astype(np.int64)
        if len(nv) and (nv.min() < 3 or nv.max() > _VERTS_PER_POLYGON):
            raise NavMeshFormatError(
                f"{self.path}: a polygon with {nv.min()}-{nv.max()} vertices (3-6 expected)"
            )
        used = np.arange(_VERTS_PER_POLYGON)[None, :] < nv[:, None]
        if (polys["verts"][used] >= len(self.verts)).any():
            raise NavMeshFormatError(
                f"{self.path}: a polygon's vertex index is past the {len(self.verts)} vertices"
            )
        neis = polys["neis"][used].astype(np.int64)
        inner = neis[(neis & _EXT_LINK) == 0]
        if (inner > n_poly).any():
            raise NavMeshFormatError(
                f"{self.path}: a polygon's neighbour index is past the {n_poly} polygons"
            )
        det = self.detail
        if (det["tri_base"].astype(np.int64) + det["tri_count"] > len(self.detail_tris)).any():
            raise NavMeshFormatError(f"{self.path}: a detail mesh's triangles run past the detail triangles")
        for p, d in enumerate(det):
            tris = self.detail_tris[d["tri_base"] : d["tri_base"] + d["tri_count"], :3].astype(np.int64)
            if (tris >= nv[p] + d["vert_count"]).any() or d["vert_base"] + d["vert_count"] > len(
                self.detail_verts
            ):
                raise NavMeshFormatError(
                    f"{self.path}: polygon {p}'s detail triangles point past its vertices"
                )
        if (self.bv_tree["i"] >= n_poly).any():
            raise NavMeshFormatError(
                f"{self.path}: a BV tree leaf names a polygon past the {n_poly} polygons"
            )

    @classmethod
    def load(cls, path: Union[str, Path]) -> DetourNavMesh:
        """Read habitat-sim's ``.navmesh`` at ``path`` (one tile, as habitat-sim builds them)."""
        path = Path(path)
        data = path.read_bytes()
        if len(data) < _SET_HEADER.size + _TILE_HEADER.size:
            raise NavMeshFormatError(f"{path}: {len(data)} bytes, too short for a navmesh")
        magic, version, num_tiles = _SET_HEADER.unpack_from(data, 0)[:3]
        if magic != _SET_MAGIC or version not in (1, 2):
            raise NavMeshFormatError(
                f"{path}: not a habitat-sim navmesh (magic {magic:#x}, version {version})"
            )
        if num_tiles != 1:
            raise NavMeshFormatError(f"{path}: {num_tiles} tiles; only single-tile navmeshes are read")
        # Version 2 stores NavMeshSettings next, whose size depends on the habitat-sim build: the tile is the
        # magic behind a (ref != 0, size) header whose data runs to the end of the file (the one tile).
        at = _SET_HEADER.size + _TILE_HEADER.size
        if version >= 2:
            at = data.find(struct.pack("<i", _TILE_MAGIC), at)
            while at >= 0:
                ref, size = _TILE_HEADER.unpack_from(data, at - _TILE_HEADER.size)
                if ref != 0 and at + size == len(data):
                    break
                at = data.find(struct.pack("<i", _TILE_MAGIC), at + 1)
            if at < 0:
                raise NavMeshFormatError(f"{path}: no Detour tile data running to the end of the file")
        ref, size = _TILE_HEADER.unpack_from(data, at - _TILE_HEADER.size)
        if ref == 0 or size <= 0 or at + size > len(data):
            raise NavMeshFormatError(f"{path}: the tile claims {size} bytes, the file has {len(data) - at}")
        return cls(path, data[at : at + size])

    # ------------------------------------------------------------------ habitat-sim at load
    def _neighbour(self, poly: int, edge: int) -> Optional[int]:
        """The polygon across ``edge`` of ``poly`` (passable or not), or None: a wall (tile-border links lead
        nowhere in one tile)."""
        n = int(self.polys[poly]["neis"][edge])
        if n == 0 or n & _EXT_LINK:
            return None
        return n - 1

    def _islands(self) -> np.ndarray:
        """habitat-sim's IslandSystem: seeds in polygon order (a seed is taken passable or not), each island
        grown over passable neighbours not yet in one."""
        island = np.full(len(self.polys), -1, dtype=np.int64)
        count = 0
        for seed in range(len(self.polys)):
            if island[seed] >= 0:
                continue
            island[seed] = count
            stack = [seed]
            while stack:
                p = stack.pop()
                for e in range(int(self.polys[p]["vert_count"])):
                    q = self._neighbour(p, e)
                    if q is not None and island[q] < 0 and self.passable[q]:
                        island[q] = count
                        stack.append(q)
            count += 1
        return island

    def _area(self, poly: int) -> float:
        """habitat-sim's polyArea: the detail triangles' area (float32, as it compares with 1e-5)."""
        pts = self._tris[poly][0].astype(np.float32)
        if len(pts) == 0:
            return 0.0
        cross = np.cross(pts[:, 1] - pts[:, 0], pts[:, 2] - pts[:, 1])
        return float((np.float32(0.5) * np.linalg.norm(cross, axis=1)).sum(dtype=np.float32))

    # ------------------------------------------------------------------ Detour queries
    def _closest_on_detail_edges(self, poly: int, pos: np.ndarray, only_boundary: bool) -> np.ndarray:
        """Detour's closestPointOnDetailEdges: the point of the polygon's detail edges nearest ``pos`` (x, z)."""
        best, best_d = None, np.inf
        pts, idx, flags = self._tris[poly]
        for t in range(len(flags)):
            if only_boundary and flags[t] & 0b010101 == 0:
                continue
            j = 2
            for k in range(3):
                boundary = (flags[t] >> (j * 2)) & 1
                # An inner edge is met twice: once from each side, kept from the side where j's index is larger.
                if boundary or (not only_boundary and idx[t, j] > idx[t, k]):
                    dist, u = _seg_dist_sqr_2d(pos, pts[t, j], pts[t, k])
                    if dist < best_d:
                        best_d, best = dist, _lerp(pts[t, j], pts[t, k], u)
                j = k
        return pos.copy() if best is None else best

    def poly_height(self, poly: int, pos: np.ndarray) -> Optional[np.float32]:
        """Detour's getPolyHeight: the detail surface's height under ``pos``; None when ``pos`` is outside."""
        if not _point_in_polygon(pos, self._poly_verts[poly]):
            return None
        pts = self._tris[poly][0]
        for t in range(len(pts)):
            h = _height_on_triangle(pos, pts[t, 0], pts[t, 1], pts[t, 2])
            if h is not None:
                return h
        return self._closest_on_detail_edges(poly, pos, only_boundary=False)[1]

    def query_polygons(self, center: np.ndarray, half_extents: np.ndarray) -> np.ndarray:
        """Detour's queryPolygonsInTile with habitat-sim's filter: the passable polygons whose bounds meet the
        box, in its order. With a BV tree (habitat-sim always builds one), its leaves on their quantised bounds
        in array order: a leaf's box lies in its parents', so the tree walk meets exactly those."""
        qmin = np.asarray(center, dtype=np.float32) - np.asarray(half_extents, dtype=np.float32)
        qmax = np.asarray(center, dtype=np.float32) + np.asarray(half_extents, dtype=np.float32)
        if len(self.bv_tree) == 0:
            hit = ((self._lo <= qmax) & (self._hi >= qmin)).all(axis=1) & self.passable
            return np.flatnonzero(hit)
        tmin, tmax, q = self._tile_bmin, self._tile_bmax, self._quant
        bmin = (q * (np.clip(qmin, tmin, tmax) - tmin)).astype(np.int64) & 0xFFFE
        bmax = (q * (np.clip(qmax, tmin, tmax) - tmin) + np.float32(1)).astype(np.int64) | 1
        leaves = self._leaves
        hit = ((bmin <= leaves["bmax"]) & (bmax >= leaves["bmin"])).all(axis=1)
        polys = leaves["i"][hit].astype(np.int64)
        return polys[self.passable[polys]]

    def find_nearest_poly(
        self, center: PointLike, half_extents: Sequence[float] = POLY_PICK_HALF_EXTENTS
    ) -> tuple[Optional[int], np.ndarray]:
        """Detour's findNearestPoly: (polygon, nearest point on it), or (None, nan) if none is in the box.

        Detour keeps the first polygon in query order with the smallest distance (height above it beyond the
        climb when over it, else straight-line). Candidates are scored nearest bound first and the scoring
        stops once no bound can beat the best: the same answer without scoring all of them."""
        c = _f32(center)
        cands = self.query_polygons(c, _f32(half_extents))
        if len(cands) == 0:
            return None, np.full(3, np.nan, dtype=np.float32)
        # Lower bounds in float64, shrunk by far more than float32 rounding: pruning never skips a winner.
        lo, hi, c64 = self._surface_lo[cands], self._surface_hi[cands], c.astype(np.float64)
        gap = np.maximum(np.maximum(lo - c64, c64 - hi), 0.0)
        over_box = (gap[:, 0] == 0) & (gap[:, 2] == 0)
        bound = np.where(
            over_box, np.maximum(gap[:, 1] - float(self.walkable_climb), 0.0) ** 2, (gap**2).sum(axis=1)
        )
        bound = bound * (1 - 1e-4) - 1e-9
        scored: list[tuple[np.float32, int, np.ndarray]] = []
        best_d = np.inf
        for k in np.argsort(bound, kind="stable"):
            if bound[k] > best_d:
                break
            p = int(cands[k])
            h = self.poly_height(p, c)
            if h is not None:
                pt = np.array([c[0], h, c[2]], dtype=np.float32)
                d = abs(c[1] - h) - self.walkable_climb
                d = d * d if d > 0 else _F0
            else:
                pt = self._closest_on_detail_edges(p, c, only_boundary=True)
                diff = c - pt
                d = diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2]
            scored.append((d, int(k), pt))
            best_d = min(best_d, float(d))
        d, k, pt = min((s for s in scored if s[0] == best_d), key=lambda s: s[1])
        return int(cands[k]), pt

    def move_along_surface(
        self, start_poly: int, start: np.ndarray, end: np.ndarray
    ) -> tuple[np.ndarray, list[int]]:
        """Detour's moveAlongSurface: where a move from ``start`` (on ``start_poly``) towards ``end`` ends on
        the surface, and the polygons from ``start_poly`` to the one it ends on. An edge to a polygon the filter
        refuses is a wall. Its limits too: a pool of 64 nodes (taken by every passable neighbour looked at) and a
        stack of 48."""
        parent: dict[int, Optional[int]] = {start_poly: None}  # the node pool: every polygon looked at
        closed = {start_poly}
        stack = [start_poly]
        best_pos, best_d, best_node = start.copy(), np.float32(np.inf), None
        search_pos = _lerp(start, end, _HALF)
        delta = end - start
        radius = (
            np.sqrt(delta[0] * delta[0] + delta[1] * delta[1] + delta[2] * delta[2]) / _TWO + _SEARCH_MARGIN
        )
        rad_sqr = radius * radius
        while stack:
            cur = stack.pop(0)
            verts = self._poly_verts[cur]
            if _point_in_polygon(end, verts):
                best_node, best_pos = cur, end.copy()
                break
            n = len(verts)
            j = n - 1
            for i in range(n):
                nei = self._neighbour(cur, j)
                if nei is not None and not self.passable[nei]:
                    nei = None
                vj, vi = verts[j], verts[i]
                if nei is None:
                    dist, t = _seg_dist_sqr_2d(end, vj, vi)
                    if dist < best_d:
                        best_pos, best_d, best_node = _lerp(vj, vi, t), dist, cur
                elif nei in parent or len(parent) < _NODE_POOL:
                    parent.setdefault(nei, None)
                    if (
                        nei not in closed
                        and _seg_dist_sqr_2d(search_pos, vj, vi)[0] <= rad_sqr
                        and len(stack) < _MAX_STACK
                    ):
                        parent[nei] = cur
                        closed.add(nei)
                        stack.append(nei)
                j = i
        visited: list[int] = []
        node = best_node
        while node is not None:
            visited.append(node)
            node = parent[node]
        return best_pos, visited[::-1]

    def try_step(self, start: PointLike, end: PointLike, allow_sliding: bool = True) -> np.ndarray:
        """habitat-sim's ``PathFinder::tryStep``: where an agent at ``start`` moving to ``end`` stops (float32)."""
        s, e = _f32(start).copy(), _f32(end)
        start_ref, path_start = self.find_nearest_poly(s)
        end_ref, _ = self.find_nearest_poly(e)
        if start_ref is None or end_ref is None or self.island[start_ref] != self.island[end_ref]:
            return s
        end_point, polys = self.move_along_surface(start_ref, path_start, e)
        if not polys:
            return s
        if not allow_sliding:
            end_point = self._first_wall_hit(polys, path_start, e, end_point)
        last = polys[-1]
        h = self.poly_height(last, end_point)
        if h is not None:
            end_point = np.array([end_point[0], h, end_point[2]], dtype=np.float32)
        end_ref, _ = self.find_nearest_poly(end_point)
        if end_ref is None or self.island[end_ref] != self.island[start_ref]:
            # On an edge shared with another island: nudged 0.1 mm towards the polygon's centre (habitat-sim
            # divides by a zero length when the point is the centre; such a point is left where it is).
            centre = self._poly_verts[last].sum(axis=0) / np.float32(len(self._poly_verts[last]))
            nudge = centre - end_point
            norm = np.sqrt(nudge[0] * nudge[0] + nudge[1] * nudge[1] + nudge[2] * nudge[2])
            if norm > 0:
                end_point = end_point + _NUDGE * (nudge / norm)
        return end_point

    def _first_wall_hit(
        self, polys: list[int], p: np.ndarray, e: np.ndarray, fallback: np.ndarray
    ) -> np.ndarray:
        """tryStepNoSliding: the wall crossing of the segment p -> e nearest ``e`` among the visited polygons
        (an edge is a wall only where it has no neighbour at all, as habitat-sim checks it)."""
        best, best_d = fallback, np.inf
        for poly in polys:
            verts = self._poly_verts[poly]
            n = len(verts)
            for j in range(n):
                if self._neighbour(poly, j) is not None:
                    continue
                vj, vi = verts[j], verts[(j + 1) % n]
                hit = _intersect_seg_seg_2d(vj, vi, p, e)
                if hit is None:
                    continue
                s, t = hit
                if 0 <= s <= 1 and 0 <= t <= 1:
                    q = _lerp(vj, vi, s)
                    d = (q[0] - e[0]) * (q[0] - e[0]) + (q[2] - e[2]) * (q[2] - e[2])
                    if d < best_d:
                        best, best_d = q, d
        return best


def _intersect_seg_seg_2d(
    ap: np.ndarray, aq: np.ndarray, bp: np.ndarray, bq: np.ndarray
) -> Optional[tuple[np.float32, np.float32]]:
    """Detour's dtIntersectSegSeg2D: parameters (s on a, t on b) of the crossing, None if parallel."""
    u = aq - ap
    v = bq - bp
    w = ap - bp
    d = u[0] * v[2] - u[2] * v[0]
    if abs(d) < _EPS:
        return None
    return (v[0] * w[2] - v[2] * w[0]) / d, (u[0] * w[2] - u[2] * w[0]) / d


__all__ = ["POLY_PICK_HALF_EXTENTS", "DetourNavMesh", "NavMeshFormatError"]
