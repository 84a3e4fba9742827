"""habitat-sim's ``.navmesh`` files read without habitat-sim, and its ``try_step`` on them.

A ``.navmesh`` is what ``PathFinder.save_nav_mesh`` writes: habitat-sim's set header (``MSET``, version, tile
count, ``dtNavMeshParams``, then its ``NavMeshSettings`` from version 2), and per tile a (tile ref, size) header
and Detour's tile data (``DNAV`` version 7: ``dtMeshHeader``, vertices, polygons, links, detail meshes, detail
vertices and triangles, BV tree, off-mesh connections; each part 4-byte aligned). habitat-sim builds one tile.

:meth:`DetourNavMesh.try_step` is habitat-sim's ``PathFinder::tryStep`` (``src/esp/nav/PathFinder.cpp``) over
Detour's ``findNearestPoly``, ``moveAlongSurface`` and ``getPolyHeight`` (``DetourNavMeshQuery.cpp``), ported
step for step, so an agent moved by it ends where habitat-sim's ends on the same navmesh (to float32 rounding).
The embedded simulator moves on it when a scene has one (:mod:`habitat_extensions.embedded.scenes`).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from pathlib import Path
from typing import Optional, Union

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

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
_OFFMESH_TYPE = 1
# habitat-sim's projectToPoly search box (half extents, metres) and Detour's moveAlongSurface limits.
POLY_PICK_HALF_EXTENTS = (2.0, 4.0, 2.0)
_MAX_STACK = 48
_NODE_POOL = 64
_MAX_VISITED = 256
_NUDGE = 1e-4  # habitat-sim's nudge off an edge shared by two islands (0.1 mm)


class NavMeshFormatError(ValueError):
    """A file that is not a habitat-sim navmesh this reader understands; the message names the file."""


def _align4(n: int) -> int:
    return (n + 3) & ~3


def _seg_dist_sqr_2d(pt: np.ndarray, p: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    """Detour's dtDistancePtSegSqr2D on (x, z): squared distance from ``pt`` to segment pq, and its t."""
    pqx, pqz = q[0] - p[0], q[2] - p[2]
    dx, dz = pt[0] - p[0], pt[2] - p[2]
    d = pqx * pqx + pqz * pqz
    t = pqx * dx + pqz * dz
    if d > 0:
        t /= d
    t = min(max(t, 0.0), 1.0)
    dx, dz = p[0] + t * pqx - pt[0], p[2] + t * pqz - pt[2]
    return dx * dx + dz * dz, t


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


def _height_on_triangle(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> Optional[float]:
    """Detour's dtClosestHeightPointTriangle: the triangle's height under ``p`` (None outside it)."""
    v0, v1, v2 = c - a, b - a, p - a
    denom = v0[0] * v1[2] - v0[2] * v1[0]
    if abs(denom) < 1e-6:
        return None
    u = v1[2] * v2[0] - v1[0] * v2[2]
    v = v0[0] * v2[2] - v0[2] * v2[0]
    if denom < 0:
        denom, u, v = -denom, -u, -v
    if u >= 0.0 and v >= 0.0 and u + v <= denom:
        return float(a[1] + (v0[1] * u + v1[1] * v) / denom)
    return None


class DetourNavMesh:
    """One tile of a habitat-sim navmesh: polygons (indices into ``verts``), their neighbours, detail meshes.

    ``verts``: (V, 3) float64 world points; ``polys``: structured array (P,) of Detour's dtPoly;
    ``island``: (P,) connected-component id of each polygon (habitat-sim's island system).
    """

    def __init__(self, path: Path, data: bytes) -> None:
        """``data``: one tile's bytes (Detour's layout) read from ``path`` (named in errors)."""
        self.path = path
        if len(data) < _MESH_HEADER.size:
            raise NavMeshFormatError(f"{path}: tile data of {len(data)} bytes, shorter than its header")
        header = _MESH_HEADER.unpack_from(data, 0)
        magic, version = header[0], header[1]
        if magic != _TILE_MAGIC or version != _TILE_VERSION:
            raise NavMeshFormatError(
                f"{path}: tile data is not Detour's DNAV version {_TILE_VERSION} (magic {magic:#x}, version {version})"
            )
        (poly_count, vert_count, max_link, detail_mesh_count, detail_vert_count, detail_tri_count, bv_count,
         offmesh_count, _offmesh_base) = header[6:15]  # fmt: skip
        self.walkable_height, self.walkable_radius, self.walkable_climb = header[15:18]
        self._tile_bmin = np.array(header[18:21], dtype=np.float64)
        self._tile_bmax = np.array(header[21:24], dtype=np.float64)
        self._quant = float(header[24])
        off = _align4(_MESH_HEADER.size)
        self.verts = np.frombuffer(data, "<f4", vert_count * 3, off).reshape(-1, 3).astype(np.float64)
        off += _align4(vert_count * 12)
        self.polys = np.frombuffer(data, _POLY, poly_count, off).copy()
        off += _align4(poly_count * _POLY.itemsize)
        off += _align4(max_link * _LINK_SIZE)
        self.detail = np.frombuffer(data, _DETAIL, detail_mesh_count, off).copy()
        off += _align4(detail_mesh_count * _DETAIL.itemsize)
        self.detail_verts = (
            np.frombuffer(data, "<f4", detail_vert_count * 3, off).reshape(-1, 3).astype(np.float64)
        )
        off += _align4(detail_vert_count * 12)
        self.detail_tris = np.frombuffer(data, "u1", detail_tri_count * 4, off).reshape(-1, 4).copy()
        off += _align4(detail_tri_count * 4)
        self.bv_tree = np.frombuffer(data, _BV_NODE, bv_count, off).copy()
        off += _align4(bv_count * _BV_NODE.itemsize) + _align4(offmesh_count * _OFFMESH_SIZE)
        if off > len(data):
            raise NavMeshFormatError(f"{path}: tile data is {len(data)} bytes, its header describes {off}")
        self._poly_verts = [self.verts[p["verts"][: p["vert_count"]]] for p in self.polys]
        self._ground = (self.polys["area_and_type"] >> 6) != _OFFMESH_TYPE
        # Per polygon: its detail triangles' points (T, 3, 3), their vertex indices (T, 3) and edge flags.
        self._tris: list[tuple[np.ndarray, np.ndarray, list[int]]] = []
        for poly, det in zip(self.polys, self.detail):
            nv = int(poly["vert_count"])
            tris = self.detail_tris[det["tri_base"] : det["tri_base"] + det["tri_count"]]
            idx = tris[:, :3].astype(np.int64)
            own = self.verts[poly["verts"][:nv]]
            pts = np.array(
                [
                    [own[k] if k < nv else self.detail_verts[det["vert_base"] + k - nv] for k in tri]
                    for tri in idx
                ]
            ).reshape(-1, 3, 3)
            self._tris.append((pts, idx, [int(f) for f in tris[:, 3]]))
        # Bounds of each polygon's surface (its detail triangles include its own vertices).
        surfaces = [t[0].reshape(-1, 3) if len(t[0]) else v for t, v in zip(self._tris, self._poly_verts)]
        self._lo = np.array([pts.min(axis=0) for pts in surfaces])
        self._hi = np.array([pts.max(axis=0) for pts in surfaces])
        self._leaves = self.bv_tree[self.bv_tree["i"] >= 0]
        self.island = self._islands()

    @classmethod
    def load(cls, path: Union[str, Path]) -> DetourNavMesh:
        """Read habitat-sim's ``.navmesh`` at ``path`` (one tile, as habitat-sim builds them)."""
        path = Path(path)
        data = path.read_bytes()
        if len(data) < _SET_HEADER.size:
            raise NavMeshFormatError(f"{path}: {len(data)} bytes, too short for a navmesh")
        magic, version, num_tiles = _SET_HEADER.unpack_from(data, 0)[:3]
        if magic != _SET_MAGIC or version not in (1, 2):
            raise NavMeshFormatError(
                f"{path}: not a habitat-sim navmesh (magic {magic:#x}, version {version})"
            )
        if num_tiles != 1:
            raise NavMeshFormatError(f"{path}: {num_tiles} tiles; only single-tile navmeshes are read")
        # Version 2 stores NavMeshSettings next, whose size depends on the habitat-sim build: find the tile
        # by its magic, behind its (ref, size) header.
        start = _SET_HEADER.size
        at = (
            data.find(struct.pack("<i", _TILE_MAGIC), start + _TILE_HEADER.size)
            if version >= 2
            else start + 8
        )
        if at < 0:
            raise NavMeshFormatError(f"{path}: no Detour tile data in the file")
        _, size = _TILE_HEADER.unpack_from(data, at - _TILE_HEADER.size)
        if size <= 0 or at + size > len(data):
            raise NavMeshFormatError(f"{path}: the tile claims {size} bytes, the file has {len(data) - at}")
        try:
            return cls(path, data[at : at + size])
        except NavMeshFormatError:
            raise
        except (ValueError, IndexError) as e:  # counts that point past the data
            raise NavMeshFormatError(f"{path}: damaged tile data ({e})") from e

    # ------------------------------------------------------------------ Detour queries
    def _neighbour(self, poly: int, edge: int) -> Optional[int]:
        """The polygon across ``edge`` of ``poly``, or None (a wall; tile-border links lead nowhere in one tile)."""
        n = int(self.polys[poly]["neis"][edge])
        if n == 0 or n & _EXT_LINK:
            return None
        return n - 1

    def _islands(self) -> np.ndarray:
        """(P,) the connected component of each polygon over shared edges (habitat-sim's islands)."""
        neis = self.polys["neis"].astype(np.int64)
        inner = (neis > 0) & (neis & _EXT_LINK == 0)
        rows, cols = np.nonzero(inner)
        n = len(self.polys)
        graph = sparse.coo_matrix((np.ones(len(rows)), (rows, neis[rows, cols] - 1)), shape=(n, n))
        return csgraph.connected_components(graph, directed=False)[1]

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
                if boundary or (not only_boundary and idx[t, j] < idx[t, k]):
                    dist, u = _seg_dist_sqr_2d(pos, pts[t, j], pts[t, k])
                    if dist < best_d:
                        best_d, best = dist, pts[t, j] + (pts[t, k] - pts[t, j]) * u
                j = k
        return pos.copy() if best is None else best

    def poly_height(self, poly: int, pos: np.ndarray) -> Optional[float]:
        """Detour's getPolyHeight: the detail surface's height under ``pos``; None when ``pos`` is outside."""
        if not _point_in_polygon(pos, self._poly_verts[poly]):
            return None
        pts = self._tris[poly][0]
        for t in range(len(pts)):
            h = _height_on_triangle(pos, pts[t, 0], pts[t, 1], pts[t, 2])
            if h is not None:
                return h
        return float(self._closest_on_detail_edges(poly, pos, only_boundary=False)[1])

    def query_polygons(self, center: np.ndarray, half_extents: np.ndarray) -> np.ndarray:
        """Detour's queryPolygonsInTile: the ground polygons whose bounds meet the box, in its order: the BV
        tree's leaves on their quantised bounds (a leaf's box lies in its parents', so the tree walk meets
        exactly the leaves that overlap, in array order); every polygon's bounds when the tile has no tree."""
        qmin, qmax = center - half_extents, center + half_extents
        if len(self.bv_tree) == 0:
            hit = ((self._lo <= qmax) & (self._hi >= qmin)).all(axis=1) & self._ground
            return np.flatnonzero(hit)
        tmin, tmax, q = self._tile_bmin, self._tile_bmax, self._quant
        lo_f = (np.clip(qmin, tmin, tmax) - tmin).astype(np.float32)
        hi_f = (np.clip(qmax, tmin, tmax) - tmin).astype(np.float32)
        bmin = (q * lo_f).astype(np.int64) & 0xFFFE
        bmax = (q * hi_f + np.float32(1)).astype(np.int64) | 1
        leaves = self._leaves
        hit = ((bmin <= leaves["bmax"]) & (bmax >= leaves["bmin"])).all(axis=1)
        polys = leaves["i"][hit].astype(np.int64)
        return polys[self._ground[polys]]

    def find_nearest_poly(
        self, center: PointLike, half_extents: Sequence[float] = POLY_PICK_HALF_EXTENTS
    ) -> tuple[Optional[int], np.ndarray]:
        """Detour's findNearestPoly: (polygon, nearest point on it), or (None, nan) if none is in the box.

        Detour keeps the first polygon in query order with the smallest distance (height above it beyond the
        climb when over it, else straight-line). Candidates are scored nearest bound first and the scoring
        stops once no bound can beat the best: the same answer without scoring all of them."""
        c = np.asarray(center, dtype=np.float64)
        cands = self.query_polygons(c, np.asarray(half_extents, dtype=np.float64))
        if len(cands) == 0:
            return None, np.full(3, np.nan)
        lo, hi = self._lo[cands], self._hi[cands]
        gap = np.maximum(np.maximum(lo - c, c - hi), 0.0)
        over_box = (gap[:, 0] == 0) & (gap[:, 2] == 0)
        bound = np.where(
            over_box, np.maximum(gap[:, 1] - self.walkable_climb, 0.0) ** 2, (gap**2).sum(axis=1)
        )
        scored: list[tuple[float, int, np.ndarray]] = []
        best_d = np.inf
        for k in np.argsort(bound, kind="stable"):
            if bound[k] > best_d:
                break
            p = int(cands[k])
            h = self.poly_height(p, c)
            if h is not None:
                pt = np.array([c[0], h, c[2]])
                d = max(abs(c[1] - h) - self.walkable_climb, 0.0) ** 2
            else:
                pt = self._closest_on_detail_edges(p, c, only_boundary=True)
                d = float(((c - pt) ** 2).sum())
            scored.append((d, int(k), pt))
            best_d = min(best_d, d)
        d, k, pt = min((s for s in scored if s[0] == best_d), key=lambda s: s[1])
        return int(cands[k]), pt

    def move_along_surface(
        self, start_poly: int, start: np.ndarray, end: np.ndarray
    ) -> tuple[np.ndarray, list[int]]:
        """Detour's moveAlongSurface: where a move from ``start`` (on ``start_poly``) towards ``end`` ends on
        the surface, and the polygons from ``start_poly`` to the one it ends on. Its limits too: a pool of 64
        nodes (taken by every neighbour looked at) and a stack of 48."""
        parent: dict[int, Optional[int]] = {start_poly: None}  # the node pool: every polygon looked at
        closed = {start_poly}
        stack = [start_poly]
        best_pos, best_d, best_node = start.copy(), np.inf, None
        search_pos = (start + end) / 2
        rad_sqr = (float(np.linalg.norm(end - start)) / 2 + 0.001) ** 2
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
                vj, vi = verts[j], verts[i]
                if nei is None:
                    dist, t = _seg_dist_sqr_2d(end, vj, vi)
                    if dist < best_d:
                        best_pos, best_d, best_node = vj + (vi - vj) * t, dist, cur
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
        return best_pos, visited[::-1][:_MAX_VISITED]

    def try_step(self, start: PointLike, end: PointLike, allow_sliding: bool = True) -> np.ndarray:
        """habitat-sim's ``PathFinder::tryStep``: where an agent at ``start`` moving to ``end`` stops (float32)."""
        s = np.asarray(start, dtype=np.float32).astype(np.float64)
        e = np.asarray(end, dtype=np.float32).astype(np.float64)
        start_ref, path_start = self.find_nearest_poly(s)
        end_ref, _ = self.find_nearest_poly(e)
        if start_ref is None or end_ref is None or self.island[start_ref] != self.island[end_ref]:
            return s.astype(np.float32)
        end_point, polys = self.move_along_surface(start_ref, path_start, e)
        if not polys:
            return s.astype(np.float32)
        if not allow_sliding:
            end_point = self._first_wall_hit(polys, path_start, e, end_point)
        last = polys[-1]
        h = self.poly_height(last, end_point)
        if h is not None:
            end_point = np.array([end_point[0], h, end_point[2]])
        end_ref, _ = self.find_nearest_poly(end_point)
        if end_ref is None or self.island[end_ref] != self.island[start_ref]:
            centre = self._poly_verts[last].mean(axis=0)
            nudge = centre - end_point
            norm = float(np.linalg.norm(nudge))
            if norm > 0:
                end_point = end_point + _NUDGE * nudge / norm
        return end_point.astype(np.float32)

    def _first_wall_hit(
        self, polys: list[int], p: np.ndarray, e: np.ndarray, fallback: np.ndarray
    ) -> np.ndarray:
        """tryStepNoSliding: the wall crossing of the segment p -> e nearest ``e`` among the visited polygons."""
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
                if 0.0 <= s <= 1.0 and 0.0 <= t <= 1.0:
                    q = vj + (vi - vj) * s
                    d = (q[0] - e[0]) ** 2 + (q[2] - e[2]) ** 2
                    if d < best_d:
                        best, best_d = q, d
        return best


def _intersect_seg_seg_2d(
    ap: np.ndarray, aq: np.ndarray, bp: np.ndarray, bq: np.ndarray
) -> Optional[tuple[float, float]]:
    """Detour's dtIntersectSegSeg2D: parameters (s on a, t on b) of the crossing, None if parallel."""
    u = aq - ap
    v = bq - bp
    w = ap - bp
    d = u[0] * v[2] - u[2] * v[0]
    if abs(d) < 1e-6:
        return None
    s = (v[0] * w[2] - v[2] * w[0]) / d
    t = (u[0] * w[2] - u[2] * w[0]) / d
    return float(s), float(t)


__all__ = ["POLY_PICK_HALF_EXTENTS", "DetourNavMesh", "NavMeshFormatError"]
