"""habitat-sim's semantic scene API over an embedded house: levels, regions (rooms) and objects with their
categories and bounding boxes, indexed by the instance ids of the semantic camera."""

from __future__ import annotations

from collections.abc import Sequence
from types import SimpleNamespace
from typing import Any

import numpy as np

from habitat_extensions.embedded.worlds.model import House
from habitat_extensions.semantics import MPCAT40_NAMES


class _Vec(np.ndarray):
    """A vector that can also be called: ``aabb.center`` (old habitat-sim) and ``aabb.center()`` (magnum)."""

    def __call__(self) -> np.ndarray:
        return np.asarray(self)


def _vec(v: Any) -> _Vec:
    return np.asarray(v, dtype=np.float32).view(_Vec)


class SemanticCategory:
    def __init__(self, index: int, name: str) -> None:
        self._index, self._name = index, name

    def index(self, mapping: str = "") -> int:
        return self._index

    def name(self, mapping: str = "") -> str:
        return self._name


class AABB:
    def __init__(self, lo: Sequence[float], hi: Sequence[float]) -> None:
        lo_a, hi_a = np.asarray(lo, dtype=np.float32), np.asarray(hi, dtype=np.float32)
        self.min, self.max = _vec(lo_a), _vec(hi_a)
        self.center = _vec((lo_a + hi_a) / 2)
        self.sizes = _vec(hi_a - lo_a)

    def size(self) -> np.ndarray:
        return np.asarray(self.sizes)


class SemanticRegion:
    def __init__(self, rid: str, name: str, lo: Sequence[float], hi: Sequence[float]) -> None:
        self.id = rid
        self.category = SemanticCategory(-1, name)
        self.aabb = AABB(lo, hi)
        self.objects: list[SemanticObject] = []
        self.level: Any = None


class SemanticObject:
    """habitat-sim ``SemanticObject``: ``id`` "level_region_instance", ``semantic_id`` (int), category, aabb."""

    def __init__(
        self, oid: str, semantic_id: int, category: SemanticCategory, aabb: AABB, region: Any
    ) -> None:
        self.id = oid
        self.semantic_id = semantic_id
        self.category = category
        self.aabb = aabb
        self.obb = aabb
        self.region = region


class SemanticScene:
    """``objects[i]`` is the instance with id i (index 0: void), as semantic observations index it."""

    def __init__(self, house: House) -> None:
        self.categories = [SemanticCategory(i, n) for i, n in enumerate(MPCAT40_NAMES)]
        lo, hi = house.bounds()
        self.aabb = AABB(lo, hi)
        self.regions = []
        region_of: dict[str, SemanticRegion] = {}
        for k, room in enumerate(house.rooms):
            reg = SemanticRegion(
                f"0_{k}",
                room.room_type,
                (room.min_xz[0], house.floor_y, room.min_xz[1]),
                (room.max_xz[0], house.floor_y + house.wall_height, room.max_xz[1]),
            )
            self.regions.append(reg)
            region_of[room.name] = reg
        n = max((o.object_id for o in house.objects), default=0)
        void = SemanticObject("0_0_0", 0, self.categories[0], AABB((0, 0, 0), (0, 0, 0)), None)
        self.objects: list[SemanticObject] = [void] * (n + 1)
        for o in house.objects:
            reg = region_of.get(o.room)
            rk = reg.id.split("_")[1] if reg is not None else "0"
            so = SemanticObject(
                f"0_{rk}_{o.object_id}",
                o.object_id,
                SemanticCategory(o.mpcat40_id, o.category),
                AABB(o.bbox_min, o.bbox_max),
                reg,
            )
            self.objects[o.object_id] = so
            if reg is not None:
                reg.objects.append(so)
        level = SimpleNamespace(id="0", aabb=self.aabb, regions=self.regions, objects=self.objects)
        for reg in self.regions:
            reg.level = level
        self.levels = [level]
