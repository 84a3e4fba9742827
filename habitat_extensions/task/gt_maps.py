"""Ground-truth top-down scene maps (CM2-GT inputs and the map-prediction targets) and their egocentric crops.

A :class:`SceneMap` is a world-aligned grid of one floor: ``mpcat40[row, col]`` covers world
x = origin_x + (col + 0.5) * cell, z = origin_z + (row + 0.5) * cell (cell centres). Two layers derive from it:
``semantic`` (CM2's 27 classes, semantics.mpcat40_to_cm2) and ``occupancy`` (void where nothing is known or
outside the house, free where the floor class -- floor / stairs -- is on top, occupied where walls or objects).

Sources:
- the embedded simulator: its exact geometry, ``sim.get_topdown_semantics(cell_size, max_height)``;
- habitat-sim (``Sim-v0``, MP3D): ``pathfinder.get_topdown_view`` at the floor height, grown back by the
  navmesh's agent radius, for the floor (cell centres = its sample points), one cell of ``wall`` into the void
  around it, and over everything the footprints (OBB where given, else AABB) of ``semantic_scene.objects``
  that start below the obstacle band's top (walls first, then by the height of their top, so higher objects
  stay on top; floors and ceilings skipped).
  Built once per (scene, scene-file fingerprint, cell size, floor) and cached on disk (``cache_dir``, atomic
  ``.npz`` writes; an unreadable cache file is rebuilt with a warning) and in memory.
"""

from __future__ import annotations

import functools
import hashlib
import io
import itertools
import json
import logging
import math
import re
import zipfile
from pathlib import Path
from typing import Any, Optional

import numpy as np

from habitat_extensions.conventions import MapGeometry, Occupancy, local_to_world, quaternion_from_coeffs
from habitat_extensions.semantics import CM2_CLASS_ID, MPCAT40_ID, mpcat40_to_cm2
from habitat_extensions.task.mapping import HeightBands
from habitat_extensions.utils import atomic_write_bytes

# Floor heights are rounded to this for cache keys: one key per storey (agents on a floor share its height).
_FLOOR_KEY_RESOLUTION_M = 0.1
_SKIP_MPCAT40 = {0, MPCAT40_ID["floor"], MPCAT40_ID["ceiling"]}
# Painted before the other objects (which stand in front of them, seen from above).
_STRUCTURE_MPCAT40 = {MPCAT40_ID["wall"], MPCAT40_ID["window"], MPCAT40_ID["column"]}
# Bump when build_from_habitat_sim changes what it makes: habitat-sim maps cached by an older one are rebuilt.
HABITAT_SIM_MAP_VERSION = 2

logger = logging.getLogger(__name__)


class SceneMap:
    """One floor's top-down map (see the module docstring)."""

    def __init__(self, mpcat40: np.ndarray, origin_xz: np.ndarray, cell_size: float) -> None:
        self.mpcat40 = np.asarray(mpcat40).astype(np.int16)
        self.origin_xz = np.asarray(origin_xz, dtype=np.float64).reshape(2)
        self.cell_size = float(cell_size)
        self.semantic = mpcat40_to_cm2(self.mpcat40)
        free = self.semantic == CM2_CLASS_ID["free-space"]
        self.occupancy = np.full(self.semantic.shape, int(Occupancy.VOID), dtype=np.uint8)
        self.occupancy[(self.semantic != 0) & ~free] = int(Occupancy.OCCUPIED)
        self.occupancy[free] = int(Occupancy.FREE)

    def layer(self, name: str) -> np.ndarray:
        if name not in ("semantic", "occupancy"):
            raise ValueError(f"unknown layer {name!r} (semantic or occupancy)")
        return getattr(self, name)

    def world_to_cell(self, xz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World (x, z) (..., 2) -> integer (row, col) (may lie outside the grid)."""
        xz = np.asarray(xz, dtype=np.float64)
        col = np.floor((xz[..., 0] - self.origin_xz[0]) / self.cell_size).astype(np.int64)
        row = np.floor((xz[..., 1] - self.origin_xz[1]) / self.cell_size).astype(np.int64)
        return row, col

    def egocentric_crop(self, pose: np.ndarray, geometry: MapGeometry, layer: str = "semantic") -> np.ndarray:
        """(S, S) uint8 crop of ``layer`` at the world pose [x, z, yaw], agent at the centre facing up.

        Nearest-neighbour sampling at the egocentric cell centres; outside the scene map is void (0). The crop
        cells must be the scene map's (``geometry.cell_size`` is used for the egocentric grid).
        """
        return self.egocentric_crops(pose, geometry, (layer,))[0]

    def egocentric_crops(
        self, pose: np.ndarray, geometry: MapGeometry, layers: tuple[str, ...]
    ) -> list[np.ndarray]:
        """:meth:`egocentric_crop` of several layers at one pose (the sampled cells are computed once)."""
        s = geometry.size
        world = local_to_world(_egocentric_cell_centres(geometry), np.asarray(pose[:2]), float(pose[2]))
        r, c = self.world_to_cell(world)
        inside = (r >= 0) & (r < self.semantic.shape[0]) & (c >= 0) & (c < self.semantic.shape[1])
        r, c = r[inside], c[inside]
        crops = []
        for layer in layers:
            out = np.zeros((s, s), dtype=np.uint8)
            out[inside] = self.layer(layer)[r, c]
            crops.append(out)
        return crops

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez_compressed(buf, mpcat40=self.mpcat40, origin_xz=self.origin_xz, cell_size=self.cell_size)
        return buf.getvalue()

    @classmethod
    def from_file(cls, path: Path) -> SceneMap:
        """Load a :meth:`to_bytes` file; a missing array or a wrong shape is a ValueError naming the file."""
        with np.load(path) as data:
            mpcat40, origin, cell = data["mpcat40"], data["origin_xz"], data["cell_size"]
        if mpcat40.ndim != 2 or np.size(origin) != 2 or np.size(cell) != 1:
            raise ValueError(
                f"{path}: not a scene map (mpcat40 {mpcat40.shape}, origin_xz {np.shape(origin)}, "
                f"cell_size {np.shape(cell)})"
            )
        return cls(mpcat40, origin, float(cell))


@functools.lru_cache(maxsize=8)
def _egocentric_cell_centres(geometry: MapGeometry) -> np.ndarray:
    """Agent-local (x, z) metres (S, S, 2) of the egocentric map's cell centres (read-only, shared)."""
    centres = np.arange(geometry.size) + 0.5
    rows, cols = np.meshgrid(centres, centres, indexing="ij")
    x, z = geometry.cell_to_local(rows, cols)
    grid = np.stack([x, z], axis=-1)
    grid.flags.writeable = False
    return grid


def _category_index(obj: Any) -> int:
    category = getattr(obj, "category", None)
    if category is None:
        return 0
    index = int(category.index())
    return index if 0 <= index <= 40 else 0


def _aabb(obj: Any) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """(centre (3,), sizes (3,)) of a habitat-sim semantic object's axis-aligned box."""
    box = getattr(obj, "aabb", None)
    if box is None:
        return None
    centre = np.asarray(box.center() if callable(box.center) else box.center, dtype=np.float64)
    sizes = getattr(box, "sizes", None)
    if sizes is None:
        sizes = box.size
    sizes = np.asarray(sizes() if callable(sizes) else sizes, dtype=np.float64)
    return centre, sizes


def _value(v: Any) -> Any:
    return v() if callable(v) else v


def _object_box(obj: Any) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """(centre (3,), sizes (3,)) of an object's extent: the bounds of its OBB's corners where it has one (for
    ``.house`` scenes habitat-sim's ``aabb``, and ``obb.to_aabb()``, span from the origin to the box), else its
    AABB."""
    corners = _obb_corners(obj)
    if corners is None:
        return _aabb(obj)
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    return (lo + hi) / 2, hi - lo


def _obb_corners(obj: Any) -> Optional[np.ndarray]:
    """(8, 3) world corners of habitat-sim's ``obj.obb`` (``center``, ``half_extents``, ``rotation`` as
    [x, y, z, w]), or None without one."""
    obb = getattr(obj, "obb", None)
    half = getattr(obb, "half_extents", None) if obb is not None else None
    rotation = getattr(obb, "rotation", None) if obb is not None else None
    if half is None or rotation is None:
        return None
    import quaternion as npq

    rot = npq.as_rotation_matrix(quaternion_from_coeffs(_value(rotation)))
    c = np.asarray(_value(obb.center), dtype=np.float64).reshape(3)
    h = np.asarray(_value(half), dtype=np.float64).reshape(3)
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
    return c + (signs * h) @ rot.T


def _footprint_corners(obj: Any, centre: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """Ground-plane (x, z) corners of an object: its oriented box (habitat-sim ``obj.obb``) projected to the
    floor when it has one, else its AABB (``centre``, ``sizes``)."""
    corners = _obb_corners(obj)
    if corners is not None:
        return corners[:, [0, 2]]
    lo, hi = centre - sizes / 2, centre + sizes / 2
    return np.array([[lo[0], lo[2]], [hi[0], lo[2]], [hi[0], hi[2]], [lo[0], hi[2]]])


# Cell centres this close outside a footprint still count as inside: habitat-sim keeps boxes in float32, and
# box faces often lie exactly on cell centres (the embedded houses' 5 mm grid against 2.5 cm offsets).
_RASTER_TOLERANCE_M = 1e-5


def _rasterise(corners_xz: np.ndarray, origin: np.ndarray, cell: float, shape: tuple[int, int]) -> np.ndarray:
    """Boolean (rows, cols) mask of the cells whose centres lie in the convex hull of ``corners_xz`` (its
    boundary included, within :data:`_RASTER_TOLERANCE_M`)."""
    mask = np.zeros(shape, dtype=bool)
    tol = _RASTER_TOLERANCE_M / cell
    lo, hi = corners_xz.min(axis=0), corners_xz.max(axis=0)
    c0 = max(0, math.ceil((lo[0] - origin[0]) / cell - 0.5 - tol))
    c1 = min(shape[1], math.floor((hi[0] - origin[0]) / cell - 0.5 + tol) + 1)
    r0 = max(0, math.ceil((lo[1] - origin[1]) / cell - 0.5 - tol))
    r1 = min(shape[0], math.floor((hi[1] - origin[1]) / cell - 0.5 + tol) + 1)
    if c1 <= c0 or r1 <= r0:
        return mask
    xs = origin[0] + (np.arange(c0, c1) + 0.5) * cell
    zs = origin[1] + (np.arange(r0, r1) + 0.5) * cell
    pts = np.stack(np.meshgrid(xs, zs), axis=-1).reshape(-1, 2)
    try:
        from scipy.spatial import ConvexHull, QhullError

        equations = ConvexHull(corners_xz).equations  # inside: normal . p + offset <= 0
    except (ImportError, QhullError, ValueError):
        inside = np.ones(len(pts), dtype=bool)  # a degenerate (flat) footprint: its bounding rectangle
    else:
        inside = np.all(pts @ equations[:, :2].T + equations[:, 2] <= _RASTER_TOLERANCE_M, axis=1)
    mask[r0:r1, c0:c1] = inside.reshape(r1 - r0, c1 - c0)
    return mask


def build_from_habitat_sim(sim: Any, floor_height: float, cell_size: float, bands: HeightBands) -> SceneMap:
    """A :class:`SceneMap` from habitat-sim's pathfinder and semantic annotations, as seen from above.

    ``get_topdown_view`` pixel (h, w) is the navigability of the point (min_x + w * mpp, min_z + h * mpp) (its
    corner rule); sampled at half the cell size, every other sample is a cell centre of a grid whose corner is
    the navmesh's lower bound. The floor is the navigable area grown back by the navmesh's agent radius (recast erodes the
    walkable floor by it). Over it, every annotated object whose box starts below the obstacle band's top is
    painted on its footprint (OBB where given, else AABB): walls, windows and columns first, then the others by
    the height of their top, so what is higher stays on top (a cushion on a sofa, a tv on a cabinet), as the
    embedded simulator's exact map does. Walls (whose one box spans their doorways) and objects known only by
    an AABB (too large when rotated) are painted off the floor only. Where no annotation closes the floor off, one cell of wall does.
    """
    from scipy import ndimage

    lower, _ = (np.asarray(v, dtype=np.float64) for v in sim.pathfinder.get_bounds())
    # get_topdown_view: rows follow z, columns x, sampled at the navmesh's lower bound + k * mpp. Sampled at half
    # the cell size, its odd samples are the centres of cells whose corner is that bound: the grid of cells starts
    # at the bound itself (for the embedded houses that is also the exact map's grid, so thin objects -- doors,
    # pictures -- fall on the same cells), with a margin for the walls beyond.
    fine = np.asarray(sim.pathfinder.get_topdown_view(cell_size / 2, floor_height), dtype=bool)
    margin = 2
    navigable = np.pad(fine[1::2, 1::2], margin)
    nrows, ncols = navigable.shape
    origin = np.array([lower[0], lower[2]]) - margin * cell_size
    radius = (
        float(getattr(getattr(sim.pathfinder, "nav_mesh_settings", None), "agent_radius", 0.0)) / cell_size
    )
    floor = navigable
    if radius > 0:
        k = math.ceil(radius)
        rows, cols = np.mgrid[-k : k + 1, -k : k + 1]
        floor = ndimage.binary_dilation(navigable, structure=(rows**2 + cols**2) <= (radius + 0.5) ** 2)
    ids = np.where(floor, MPCAT40_ID["floor"], 0).astype(np.int16)
    # One cell of wall closes the floor off where no annotation does (the annotated walls cover it elsewhere).
    near = ndimage.binary_dilation(floor, structure=np.ones((3, 3), bool)) & ~floor
    ids[near] = MPCAT40_ID["wall"]
    band_hi = floor_height + bands.obstacle_max
    footprints = []
    for obj in getattr(sim.semantic_annotations(), "objects", []) or []:
        if obj is None:
            continue
        index = _category_index(obj)
        box = _object_box(obj)
        if index in _SKIP_MPCAT40 or box is None:
            continue
        centre, sizes = box
        bottom, top = centre[1] - sizes[1] / 2, centre[1] + sizes[1] / 2
        if bottom >= band_hi or top < floor_height - _FLOOR_KEY_RESOLUTION_M:
            continue  # above the obstacle band (lintels, lamps), or another storey below
        mask = _rasterise(_footprint_corners(obj, centre, sizes), origin, cell_size, (nrows, ncols))
        # A wall's box spans its doorways (one box per annotated object), and a rotated object's AABB (where
        # there is no OBB) reaches past it: neither covers the floor. Other objects stand on it.
        if index in _STRUCTURE_MPCAT40 or _obb_corners(obj) is None:
            mask &= ~floor
        if mask.any():
            footprints.append((index not in _STRUCTURE_MPCAT40, top, index, mask))
    for _, _, index, mask in sorted(footprints, key=lambda f: (f[0], f[1])):
        ids[mask] = index
    return SceneMap(ids, origin, cell_size)


def build_scene_map(sim: Any, floor_height: float, cell_size: float, bands: HeightBands) -> SceneMap:
    """The embedded simulator's exact map when it has one, else habitat-sim's annotations."""
    exact = getattr(sim, "get_topdown_semantics", None)
    if exact is not None:
        top = exact(cell_size=cell_size, max_height=bands.obstacle_max)
        return SceneMap(top.ids, top.origin_xz, top.cell_size)
    return build_from_habitat_sim(sim, floor_height, cell_size, bands)


# Files beside a habitat-sim scene whose change changes its map (navmesh, MP3D's semantic .house).
_SCENE_SIBLING_SUFFIXES = (".navmesh", ".house")


def scene_fingerprint(sim: Any, scene_id: str) -> str:
    """What identifies the scene's *content* for the disk cache (same name, new content -> new key).

    The embedded simulator: a hash of the loaded house (the JSON beside its .glb). Otherwise, when
    ``scene_id`` is a file: a hash of the JSON beside it if any, and size + mtime of the scene file, its
    navmesh and its .house annotations. "" when nothing is known (the key is then the scene id alone).
    """
    house = getattr(sim, "house", None)
    if house is not None and hasattr(house, "to_json"):
        text = json.dumps(house.to_json(), sort_keys=True)
        return "house:" + hashlib.sha1(text.encode()).hexdigest()
    path = Path(scene_id)
    parts = []
    beside = path.with_suffix(".json")
    if beside.is_file():
        parts.append("json:" + hashlib.sha1(beside.read_bytes()).hexdigest())
    for p in (path, *(path.with_suffix(x) for x in _SCENE_SIBLING_SUFFIXES)):
        if p.is_file():
            st = p.stat()
            parts.append(f"{p.suffix}:{st.st_size}:{st.st_mtime_ns}")
    return "|".join(parts)


def _cache_name(
    scene_id: str, cell_size: float, floor_key: float, bands: HeightBands, fingerprint: str = ""
) -> str:
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(scene_id).stem or "scene")
    digest = hashlib.sha1(f"{scene_id}|{bands}|{fingerprint}".encode()).hexdigest()[:10]
    return f"{stem}_{digest}_{round(cell_size * 1000)}mm_floor{floor_key:+.1f}.npz"


# What a damaged, truncated or foreign cache file raises on loading.
_CACHE_READ_ERRORS = (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile)


class SceneMapProvider:
    """Scene maps by (scene id, cell size, floor): memory, then ``cache_dir``, then built (and written).

    Floors are keyed per 0.1 m of the agent's floor height, so an agent on a staircase meets a new key every
    0.1 m (each built once, then read from ``cache_dir``); memory keeps enough of them for a 3 m storey to be
    walked up and down again without reading any back."""

    memory_maps = 32  # 31 keys of a 3 m staircase, at roughly 1-3 MB each for an MP3D floor at 5 cm

    def __init__(
        self, cache_dir: Optional[str], cell_size: float, bands: Optional[HeightBands] = None
    ) -> None:
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self.cell_size = float(cell_size)
        self.bands = bands if bands is not None else HeightBands()
        self._memory: dict[tuple[str, float], SceneMap] = {}

    def get(self, sim: Any, scene_id: str, floor_height: float) -> SceneMap:
        floor_key = round(floor_height / _FLOOR_KEY_RESOLUTION_M) * _FLOOR_KEY_RESOLUTION_M
        key = (scene_id, floor_key)
        if key in self._memory:
            return self._memory[key]
        path = None
        scene_map = None
        if self.cache_dir is not None:
            fingerprint = scene_fingerprint(sim, scene_id)
            if getattr(sim, "get_topdown_semantics", None) is None:
                fingerprint += f"|habitat-sim map {HABITAT_SIM_MAP_VERSION}"
            path = self.cache_dir / _cache_name(scene_id, self.cell_size, floor_key, self.bands, fingerprint)
            if path.is_file():
                try:
                    scene_map = SceneMap.from_file(path)
                except _CACHE_READ_ERRORS as err:
                    logger.warning(
                        "gt_maps: ignoring unreadable cache file %s (%s: %s); rebuilding it",
                        path, type(err).__name__, err,
                    )  # fmt: skip
                else:
                    if not math.isclose(scene_map.cell_size, self.cell_size):
                        logger.warning(
                            "gt_maps: cache file %s has cell size %s, not %s; rebuilding it",
                            path, scene_map.cell_size, self.cell_size,
                        )  # fmt: skip
                        scene_map = None
            if scene_map is not None:
                self._remember(key, scene_map)
                return scene_map
        scene_map = build_scene_map(sim, floor_height, self.cell_size, self.bands)
        if path is not None:
            atomic_write_bytes(path, scene_map.to_bytes())
        self._remember(key, scene_map)
        return scene_map

    def _remember(self, key: tuple[str, float], scene_map: SceneMap) -> None:
        if len(self._memory) >= self.memory_maps:  # the oldest goes: a worker visits few scenes and storeys
            self._memory.pop(next(iter(self._memory)))
        self._memory[key] = scene_map


__all__ = [
    "SceneMap",
    "SceneMapProvider",
    "build_from_habitat_sim",
    "build_scene_map",
    "scene_fingerprint",
]
