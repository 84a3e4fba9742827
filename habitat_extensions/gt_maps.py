"""Ground-truth top-down scene maps (CM2-GT inputs and the map-prediction targets) and their egocentric crops.

A :class:`SceneMap` is a world-aligned grid of one floor: ``mpcat40[row, col]`` covers world
x = origin_x + (col + 0.5) * cell, z = origin_z + (row + 0.5) * cell (cell centres). Two layers derive from it:
``semantic`` (CM2's 27 classes, semantics.mpcat40_to_cm2) and ``occupancy`` (void where nothing is known or
outside the house, free where the floor class -- floor / stairs -- is on top, occupied where walls or objects).

Sources:
- the embedded simulator: its exact geometry, ``sim.get_topdown_semantics(cell_size, max_height)``;
- habitat-sim (``Sim-v0``, MP3D): ``pathfinder.get_topdown_view`` at the floor height for the floor, painted
  over with the axis-aligned footprints of ``semantic_scene.objects`` whose box meets the obstacle height band
  (largest first, so small objects stay on top; floors and ceilings skipped) and a one-wall-thick ring of
  ``wall`` around the navigable area where no object is annotated. Built once per (scene, cell size, floor)
  and cached on disk (``cache_dir``, atomic ``.npz`` writes) and in memory.
"""

from __future__ import annotations

import hashlib
import io
import math
import re
from pathlib import Path
from typing import Any, Optional

import numpy as np

from habitat_extensions.conventions import MapGeometry, Occupancy, local_to_world
from habitat_extensions.mapping import HeightBands
from habitat_extensions.semantics import CM2_CLASS_ID, MPCAT40_ID, mpcat40_to_cm2

# Floor heights are rounded to this for cache keys: one key per storey (agents on a floor share its height).
_FLOOR_KEY_RESOLUTION_M = 0.1
# Thickness of the wall ring painted around habitat-sim's navigable area where annotations leave a gap.
WALL_RING_M = 0.25
_SKIP_MPCAT40 = {0, MPCAT40_ID["floor"], MPCAT40_ID["ceiling"]}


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
        s = geometry.size
        centres = np.arange(s) + 0.5
        rows, cols = np.meshgrid(centres, centres, indexing="ij")
        x, z = geometry.cell_to_local(rows, cols)
        world = local_to_world(np.stack([x, z], axis=-1), np.asarray(pose[:2]), float(pose[2]))
        r, c = self.world_to_cell(world)
        grid = self.layer(layer)
        inside = (r >= 0) & (r < grid.shape[0]) & (c >= 0) & (c < grid.shape[1])
        out = np.zeros((s, s), dtype=np.uint8)
        out[inside] = grid[r[inside], c[inside]]
        return out

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez_compressed(buf, mpcat40=self.mpcat40, origin_xz=self.origin_xz, cell_size=self.cell_size)
        return buf.getvalue()

    @classmethod
    def from_file(cls, path: Path) -> SceneMap:
        with np.load(path) as data:
            return cls(data["mpcat40"], data["origin_xz"], float(data["cell_size"]))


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


def build_from_habitat_sim(sim: Any, floor_height: float, cell_size: float, bands: HeightBands) -> SceneMap:
    """A :class:`SceneMap` from habitat-sim's pathfinder and semantic annotations (see the module docstring)."""
    lower, upper = (np.asarray(v, dtype=np.float64) for v in sim.pathfinder.get_bounds())
    navigable = np.asarray(sim.pathfinder.get_topdown_view(cell_size, floor_height), dtype=bool)
    # get_topdown_view: rows follow z, columns x, from the navmesh's lower bound.
    nrows, ncols = navigable.shape
    origin = np.array([lower[0], lower[2]])
    ids = np.where(navigable, MPCAT40_ID["floor"], 0).astype(np.int16)
    # The ring of walls: non-navigable cells within WALL_RING_M of navigable ones.
    from scipy import ndimage

    ring = max(1, math.ceil(WALL_RING_M / cell_size))
    near = ndimage.binary_dilation(navigable, structure=np.ones((3, 3), bool), iterations=ring) & ~navigable
    ids[near] = MPCAT40_ID["wall"]
    band_lo, band_hi = floor_height + bands.obstacle_min, floor_height + bands.obstacle_max
    boxes = []
    for obj in getattr(sim.semantic_annotations(), "objects", []) or []:
        if obj is None:
            continue
        index = _category_index(obj)
        box = _aabb(obj)
        if index in _SKIP_MPCAT40 or box is None:
            continue
        centre, sizes = box
        if centre[1] + sizes[1] / 2 < band_lo or centre[1] - sizes[1] / 2 > band_hi:
            continue  # another storey, or entirely below / above the obstacle band
        boxes.append((sizes[0] * sizes[2], index, centre, sizes))
    for _, index, centre, sizes in sorted(boxes, key=lambda b: -b[0]):
        c0 = max(0, math.floor((centre[0] - sizes[0] / 2 - origin[0]) / cell_size + 0.5))
        c1 = min(ncols, math.floor((centre[0] + sizes[0] / 2 - origin[0]) / cell_size + 0.5))
        r0 = max(0, math.floor((centre[2] - sizes[2] / 2 - origin[1]) / cell_size + 0.5))
        r1 = min(nrows, math.floor((centre[2] + sizes[2] / 2 - origin[1]) / cell_size + 0.5))
        if c1 > c0 and r1 > r0:
            ids[r0:r1, c0:c1] = index
    del upper
    return SceneMap(ids, origin, cell_size)


def build_scene_map(sim: Any, floor_height: float, cell_size: float, bands: HeightBands) -> SceneMap:
    """The embedded simulator's exact map when it has one, else habitat-sim's annotations."""
    exact = getattr(sim, "get_topdown_semantics", None)
    if exact is not None:
        top = exact(cell_size=cell_size, max_height=bands.obstacle_max)
        return SceneMap(top.ids, top.origin_xz, top.cell_size)
    return build_from_habitat_sim(sim, floor_height, cell_size, bands)


def _cache_name(scene_id: str, cell_size: float, floor_key: float, bands: HeightBands) -> str:
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(scene_id).stem or "scene")
    digest = hashlib.sha1(f"{scene_id}|{bands}".encode()).hexdigest()[:10]
    return f"{stem}_{digest}_{round(cell_size * 1000)}mm_floor{floor_key:+.1f}.npz"


class SceneMapProvider:
    """Scene maps by (scene id, cell size, floor): memory, then ``cache_dir``, then built (and written)."""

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
        if self.cache_dir is not None:
            path = self.cache_dir / _cache_name(scene_id, self.cell_size, floor_key, self.bands)
            if path.is_file():
                self._memory[key] = SceneMap.from_file(path)
                return self._memory[key]
        scene_map = build_scene_map(sim, floor_height, self.cell_size, self.bands)
        if path is not None:
            from habitat_extensions.datasets.io import atomic_write_bytes

            atomic_write_bytes(path, scene_map.to_bytes())
        if len(self._memory) >= 8:  # a worker visits few scenes; bound the memory anyway
            self._memory.pop(next(iter(self._memory)))
        self._memory[key] = scene_map
        return scene_map


__all__ = ["WALL_RING_M", "SceneMap", "SceneMapProvider", "build_from_habitat_sim", "build_scene_map"]
