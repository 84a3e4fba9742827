"""Procedural single-floor houses of MP3D room types and object categories (seeded, deterministic).

A footprint is split recursively into rectangular rooms; adjacent rooms are joined by doorways along a
random spanning tree of the room graph (plus a few loops); walls, floors, ceilings, doors, windows and
furniture are axis-aligned boxes. Every box belongs to one :class:`SceneObject` carrying its mpcat40 id, so
every rendered face belongs to exactly one instance (as in MP3D's semantic meshes). Furniture is placed by
room type against walls or free-standing, never in front of doorways; an object that cuts the navigable
grid apart is dropped.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from habitat_extensions.semantics import MPCAT40_ID, MPCAT40_NAMES
from habitat_extensions.utils import atomic_write_bytes

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Box = tuple[Vec3, Vec3]

WALL_THICKNESS = 0.12
DOOR_HEIGHT = 2.1
WINDOW_SILL = 0.9
WINDOW_TOP = 2.1
MIN_DOOR_WIDTH = 0.9
FLOOR_THICKNESS = 0.05
# Snap every layout coordinate to this grid (centimetre-exact json, stable adjacency tests).
_SNAP = 0.05
_EPS = 1e-6
STRUCTURE_CATEGORIES = frozenset({"wall", "floor", "ceiling", "door", "window"})


@dataclass
class Room:
    """An axis-aligned rectangular room (MP3D region); bounds are the wall centre lines."""

    name: str
    room_type: str
    min_xz: Vec2
    max_xz: Vec2

    def contains(self, x: float, z: float) -> bool:
        return self.min_xz[0] <= x <= self.max_xz[0] and self.min_xz[1] <= z <= self.max_xz[1]

    @property
    def area(self) -> float:
        return (self.max_xz[0] - self.min_xz[0]) * (self.max_xz[1] - self.min_xz[1])


@dataclass
class SceneObject:
    """One semantic instance (MP3D object): a union of boxes with one mpcat40 category.

    ``boxes`` (added field) lists the boxes the instance is made of; it defaults to ``[bbox]``.
    """

    object_id: int
    name: str
    category: str
    mpcat40_id: int
    room: str
    bbox_min: Vec3
    bbox_max: Vec3
    boxes: list[Box] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.bbox_min = tuple(float(v) for v in self.bbox_min)  # type: ignore[assignment]
        self.bbox_max = tuple(float(v) for v in self.bbox_max)  # type: ignore[assignment]
        if not self.boxes:
            self.boxes = [(self.bbox_min, self.bbox_max)]
        else:
            self.boxes = [(tuple(map(float, lo)), tuple(map(float, hi))) for lo, hi in self.boxes]  # type: ignore[misc]


@dataclass
class Doorway:
    """An opening joining two rooms; ``center_xz`` lies on the wall centre line."""

    rooms: tuple[str, str]
    center_xz: Vec2
    width: float


@dataclass
class House:
    """A generated (or loaded) house: rooms, semantic objects (structure included) and doorways."""

    scene_id: str
    seed: int
    rooms: list[Room]
    objects: list[SceneObject]
    doorways: list[Doorway]
    wall_height: float
    floor_y: float = 0.0

    def room_at(self, x: float, z: float) -> Optional[Room]:
        """The room whose rectangle contains (x, z) (the first one on a shared wall line), else None."""
        for room in self.rooms:
            if room.contains(x, z):
                return room
        return None

    def objects_near(self, x: float, z: float, radius: float) -> list[SceneObject]:
        """Objects whose bbox footprint comes within ``radius`` metres of (x, z)."""
        out = []
        for obj in self.objects:
            dx = max(obj.bbox_min[0] - x, 0.0, x - obj.bbox_max[0])
            dz = max(obj.bbox_min[2] - z, 0.0, z - obj.bbox_max[2])
            if dx * dx + dz * dz <= radius * radius:
                out.append(obj)
        return out

    def object_by_id(self, object_id: int) -> SceneObject:
        for obj in self.objects:
            if obj.object_id == object_id:
                return obj
        raise KeyError(f"no object with instance id {object_id} in {self.scene_id}")

    def box_array(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All boxes as (N, 6) [min3, max3] float64, with their instance ids and mpcat40 ids (N,)."""
        boxes, ids, cats = [], [], []
        for obj in self.objects:
            for lo, hi in obj.boxes:
                boxes.append((*lo, *hi))
                ids.append(obj.object_id)
                cats.append(obj.mpcat40_id)
        return (
            np.asarray(boxes, dtype=np.float64).reshape(-1, 6),
            np.asarray(ids, dtype=np.int64),
            np.asarray(cats, dtype=np.int64),
        )

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds of all geometry (min3, max3)."""
        b, _, _ = self.box_array()
        return b[:, :3].min(axis=0), b[:, 3:].max(axis=0)

    def semantic_topdown(self, cell_size: float = 0.05, max_height: float = 2.0) -> Any:
        """Exact top-down map of mpcat40 ids (see :func:`navigation.semantic_topdown`)."""
        from habitat_extensions.embedded.worlds.navigation import semantic_topdown

        return semantic_topdown(self, cell_size=cell_size, max_height=max_height)

    def to_json(self) -> dict:
        return {
            "format": "cm2_embedded_house/1",
            "scene_id": self.scene_id,
            "seed": self.seed,
            "wall_height": self.wall_height,
            "floor_y": self.floor_y,
            "rooms": [
                {"name": r.name, "room_type": r.room_type, "min_xz": list(r.min_xz), "max_xz": list(r.max_xz)}
                for r in self.rooms
            ],
            "objects": [
                {
                    "object_id": o.object_id,
                    "name": o.name,
                    "category": o.category,
                    "mpcat40_id": o.mpcat40_id,
                    "room": o.room,
                    "bbox_min": list(o.bbox_min),
                    "bbox_max": list(o.bbox_max),
                    "boxes": [[list(lo), list(hi)] for lo, hi in o.boxes],
                }
                for o in self.objects
            ],
            "doorways": [
                {"rooms": list(d.rooms), "center_xz": list(d.center_xz), "width": d.width}
                for d in self.doorways
            ],
        }

    @staticmethod
    def from_json(d: dict) -> House:
        return House(
            scene_id=str(d["scene_id"]),
            seed=int(d["seed"]),
            rooms=[
                Room(r["name"], r["room_type"], tuple(r["min_xz"]), tuple(r["max_xz"]))  # type: ignore[arg-type]
                for r in d["rooms"]
            ],
            objects=[
                SceneObject(
                    object_id=int(o["object_id"]),
                    name=o["name"],
                    category=o["category"],
                    mpcat40_id=int(o["mpcat40_id"]),
                    room=o["room"],
                    bbox_min=tuple(o["bbox_min"]),  # type: ignore[arg-type]
                    bbox_max=tuple(o["bbox_max"]),  # type: ignore[arg-type]
                    boxes=[(tuple(lo), tuple(hi)) for lo, hi in o.get("boxes", [])],  # type: ignore[misc]
                )
                for o in d["objects"]
            ],
            doorways=[
                Doorway(tuple(w["rooms"]), tuple(w["center_xz"]), float(w["width"]))  # type: ignore[arg-type]
                for w in d["doorways"]
            ],
            wall_height=float(d["wall_height"]),
            floor_y=float(d.get("floor_y", 0.0)),
        )


# ----------------------------------------------------------------------------------------------- layout


def _snap(v: float) -> float:
    return round(round(v / _SNAP) * _SNAP, 4)


Rect = tuple[float, float, float, float]  # x0, z0, x1, z1


def _split_footprint(width: float, depth: float, n_rooms: int, rng: np.random.Generator) -> list[Rect]:
    """Recursive rectangle splitting; a hallway strip is carved first in larger houses."""
    min_side = 2.0
    rects: list[Rect] = [(0.0, 0.0, width, depth)]
    if n_rooms >= 6:
        # A corridor across the longer side, joining many rooms (as real floor plans do).
        hw = _snap(rng.uniform(1.3, 1.6))
        if width >= depth:
            c = _snap(rng.uniform(0.4, 0.6) * depth)
            rects = [
                (0.0, 0.0, width, c - hw / 2),
                (0.0, c - hw / 2, width, c + hw / 2),
                (0.0, c + hw / 2, width, depth),
            ]
        else:
            c = _snap(rng.uniform(0.4, 0.6) * width)
            rects = [
                (0.0, 0.0, c - hw / 2, depth),
                (c - hw / 2, 0.0, c + hw / 2, depth),
                (c + hw / 2, 0.0, width, depth),
            ]
        rects = [tuple(_snap(v) for v in r) for r in rects]  # type: ignore[misc]
    hallway = rects[1] if len(rects) == 3 else None
    while len(rects) < n_rooms:
        candidates = [
            r for r in rects if r is not hallway and max(r[2] - r[0], r[3] - r[1]) >= 2 * min_side + 0.1
        ]
        if not candidates:
            break
        areas = np.array([(r[2] - r[0]) * (r[3] - r[1]) for r in candidates])
        r = candidates[int(rng.choice(len(candidates), p=areas / areas.sum()))]
        rects.remove(r)
        x0, z0, x1, z1 = r
        along_x = (x1 - x0) >= (z1 - z0)
        lo, hi = (x0, x1) if along_x else (z0, z1)
        cut = _snap(lo + rng.uniform(0.3, 0.7) * (hi - lo))
        cut = min(max(cut, lo + min_side), hi - min_side)
        if along_x:
            rects += [(x0, z0, cut, z1), (cut, z0, x1, z1)]
        else:
            rects += [(x0, z0, x1, cut), (x0, cut, x1, z1)]
    return rects


def _shared_segment(a: Rect, b: Rect) -> Optional[tuple[str, float, float, float]]:
    """(axis, line coordinate, lo, hi) of the wall shared by two rects; axis 'x' = line x=const."""
    for ax, (ia0, ia1, ib0, ib1, ja0, ja1, jb0, jb1) in (
        ("x", (a[2], a[0], b[0], b[2], a[1], a[3], b[1], b[3])),
        ("z", (a[3], a[1], b[1], b[3], a[0], a[2], b[0], b[2])),
    ):
        for line in ({ia0} & {ib0}) | ({ia1} & {ib1}):
            lo, hi = max(ja0, jb0), min(ja1, jb1)
            if hi - lo > _EPS:
                return ax, line, lo, hi
    return None


_PRIVATE = frozenset({"bathroom", "closet", "laundry room", "toilet"})


def _assign_room_types(rects: list[Rect], rng: np.random.Generator, has_hallway: bool) -> list[str]:
    n = len(rects)
    types = [""] * n
    order = sorted(range(n), key=lambda i: -(rects[i][2] - rects[i][0]) * (rects[i][3] - rects[i][1]))
    if has_hallway:
        types[1] = "hallway"
    big = ["living room", "kitchen", "bedroom", "dining room", "bedroom", "office", "family room", "bedroom"]
    small = ["bathroom", "closet", "laundry room", "bathroom", "closet"]
    bi = si = 0
    for i in order:
        if types[i]:
            continue
        w, d = rects[i][2] - rects[i][0], rects[i][3] - rects[i][1]
        area = w * d
        if min(w, d) < 1.8 and max(w, d) / max(min(w, d), 1e-6) > 2.2 and "hallway" not in types:
            types[i] = "hallway"
        elif area < 6.0 and si < len(small):
            types[i], si = small[si], si + 1
        elif bi < len(big):
            types[i], bi = big[bi], bi + 1
        else:
            types[i] = str(rng.choice(["bedroom", "office", "family room"]))
    if "bathroom" not in types:
        # Every home has one: take the smallest room that is not the only living area.
        cands = [i for i in reversed(order) if types[i] not in ("hallway", "living room", "kitchen")]
        if cands:
            types[cands[0]] = "bathroom"
    return types


# -------------------------------------------------------------------------------------------- furniture

# category, width range (along the wall), depth range, height range, placement, probability, count range.
# Placements: wall (back to a wall), corner, center, mounted (on a wall at a height), on:<category>
# (on top of the last placed object of that category), around:<category> (chairs around a table),
# front:<category> (a chair in front of a desk).
_Recipe = tuple[str, Vec2, Vec2, Vec2, str, float, tuple[int, int]]
_RECIPES: dict[str, list[_Recipe]] = {
    "bedroom": [
        ("bed", (1.4, 1.8), (1.9, 2.1), (0.5, 0.6), "wall", 1.0, (1, 1)),
        ("cushion", (0.5, 0.6), (0.3, 0.4), (0.12, 0.18), "on:bed", 1.0, (1, 2)),
        ("chest_of_drawers", (0.8, 1.2), (0.4, 0.5), (0.8, 1.0), "wall", 0.9, (1, 1)),
        ("cabinet", (0.9, 1.3), (0.55, 0.6), (1.9, 2.1), "wall", 0.6, (1, 1)),
        ("picture", (0.5, 0.9), (0.03, 0.03), (0.4, 0.7), "mounted", 0.8, (1, 2)),
        ("plant", (0.35, 0.5), (0.35, 0.5), (0.6, 1.2), "corner", 0.4, (1, 1)),
        ("chair", (0.45, 0.5), (0.45, 0.5), (0.85, 0.95), "wall", 0.3, (1, 1)),
    ],
    "bathroom": [
        ("toilet", (0.38, 0.42), (0.6, 0.7), (0.72, 0.8), "wall", 1.0, (1, 1)),
        ("sink", (0.5, 0.7), (0.42, 0.5), (0.82, 0.88), "wall", 1.0, (1, 1)),
        ("bathtub", (1.5, 1.7), (0.7, 0.8), (0.5, 0.6), "wall", 0.5, (1, 1)),
        ("shower", (0.8, 0.95), (0.8, 0.95), (1.9, 2.1), "corner", 0.6, (1, 1)),
        ("towel", (0.4, 0.6), (0.05, 0.05), (0.5, 0.7), "mounted", 0.9, (1, 2)),
        ("mirror", (0.5, 0.8), (0.03, 0.03), (0.6, 0.8), "mounted", 0.6, (1, 1)),
    ],
    "kitchen": [
        ("counter", (1.6, 2.8), (0.6, 0.65), (0.88, 0.92), "wall", 1.0, (1, 2)),
        ("appliances", (0.7, 0.8), (0.65, 0.75), (1.7, 1.9), "wall", 1.0, (1, 1)),
        ("appliances", (0.6, 0.6), (0.6, 0.6), (0.85, 0.9), "wall", 0.6, (1, 1)),
        ("cabinet", (0.8, 1.2), (0.35, 0.45), (0.85, 0.95), "wall", 0.4, (1, 1)),
        ("table", (1.0, 1.3), (0.7, 0.85), (0.73, 0.77), "center", 0.4, (1, 1)),
        ("chair", (0.42, 0.48), (0.42, 0.48), (0.85, 0.95), "around:table", 1.0, (2, 2)),
        ("stool", (0.35, 0.4), (0.35, 0.4), (0.6, 0.75), "wall", 0.3, (1, 2)),
        ("plant", (0.3, 0.4), (0.3, 0.4), (0.4, 0.8), "corner", 0.3, (1, 1)),
    ],
    "living room": [
        ("sofa", (1.8, 2.4), (0.85, 0.95), (0.8, 0.9), "wall", 1.0, (1, 1)),
        ("cushion", (0.4, 0.5), (0.15, 0.2), (0.4, 0.45), "on:sofa", 1.0, (2, 3)),
        ("table", (0.9, 1.2), (0.5, 0.65), (0.4, 0.48), "center", 0.9, (1, 1)),
        ("cabinet", (1.2, 1.6), (0.4, 0.5), (0.45, 0.55), "wall", 0.9, (1, 1)),
        ("tv_monitor", (0.9, 1.2), (0.08, 0.1), (0.55, 0.7), "on:cabinet", 1.0, (1, 1)),
        ("fireplace", (1.2, 1.6), (0.4, 0.5), (1.0, 1.2), "wall", 0.3, (1, 1)),
        ("chair", (0.75, 0.85), (0.75, 0.85), (0.85, 0.95), "wall", 0.5, (1, 2)),
        ("plant", (0.4, 0.6), (0.4, 0.6), (0.8, 1.5), "corner", 0.7, (1, 2)),
        ("picture", (0.6, 1.2), (0.03, 0.03), (0.5, 0.8), "mounted", 0.9, (1, 2)),
    ],
    "family room": [
        ("sofa", (1.8, 2.2), (0.85, 0.95), (0.8, 0.9), "wall", 1.0, (1, 1)),
        ("cushion", (0.4, 0.5), (0.15, 0.2), (0.4, 0.45), "on:sofa", 1.0, (1, 2)),
        ("cabinet", (1.0, 1.4), (0.4, 0.5), (0.45, 0.55), "wall", 0.8, (1, 1)),
        ("tv_monitor", (0.8, 1.1), (0.08, 0.1), (0.5, 0.65), "on:cabinet", 1.0, (1, 1)),
        ("seating", (0.6, 0.8), (0.6, 0.8), (0.45, 0.6), "center", 0.6, (1, 1)),
        ("gym_equipment", (1.6, 1.9), (0.6, 0.8), (1.1, 1.4), "wall", 0.3, (1, 1)),
        ("plant", (0.4, 0.6), (0.4, 0.6), (0.8, 1.4), "corner", 0.5, (1, 1)),
        ("picture", (0.6, 1.0), (0.03, 0.03), (0.5, 0.8), "mounted", 0.7, (1, 1)),
    ],
    "dining room": [
        ("table", (1.4, 1.8), (0.85, 1.0), (0.73, 0.77), "center", 1.0, (1, 1)),
        ("chair", (0.42, 0.48), (0.42, 0.48), (0.85, 0.95), "around:table", 1.0, (4, 6)),
        ("cabinet", (1.0, 1.6), (0.4, 0.5), (0.85, 0.95), "wall", 0.7, (1, 1)),
        ("picture", (0.6, 1.0), (0.03, 0.03), (0.5, 0.8), "mounted", 0.8, (1, 2)),
        ("plant", (0.35, 0.5), (0.35, 0.5), (0.6, 1.2), "corner", 0.5, (1, 1)),
    ],
    "office": [
        ("table", (1.1, 1.5), (0.6, 0.7), (0.73, 0.77), "wall", 1.0, (1, 1)),
        ("chair", (0.5, 0.55), (0.5, 0.55), (0.9, 1.05), "front:table", 1.0, (1, 1)),
        ("tv_monitor", (0.5, 0.6), (0.05, 0.08), (0.32, 0.4), "on:table", 0.7, (1, 1)),
        ("shelving", (0.8, 1.0), (0.3, 0.4), (1.7, 2.0), "wall", 0.8, (1, 2)),
        ("cabinet", (0.45, 0.55), (0.5, 0.6), (0.6, 0.75), "wall", 0.5, (1, 1)),
        ("plant", (0.3, 0.45), (0.3, 0.45), (0.6, 1.2), "corner", 0.4, (1, 1)),
        ("picture", (0.5, 0.8), (0.03, 0.03), (0.4, 0.6), "mounted", 0.6, (1, 1)),
    ],
    "hallway": [
        ("picture", (0.5, 0.9), (0.03, 0.03), (0.4, 0.7), "mounted", 0.8, (1, 2)),
        ("plant", (0.3, 0.4), (0.3, 0.4), (0.6, 1.0), "corner", 0.3, (1, 1)),
        ("cabinet", (0.8, 1.0), (0.3, 0.35), (0.8, 0.9), "wall", 0.3, (1, 1)),
    ],
    "closet": [
        ("shelving", (0.8, 1.0), (0.35, 0.45), (1.8, 2.1), "wall", 1.0, (1, 1)),
        ("clothes", (0.8, 1.2), (0.45, 0.55), (1.0, 1.4), "wall", 0.7, (1, 1)),
    ],
    "laundry room": [
        ("appliances", (0.6, 0.6), (0.6, 0.65), (0.85, 0.9), "wall", 1.0, (1, 2)),
        ("sink", (0.5, 0.6), (0.45, 0.5), (0.85, 0.9), "wall", 0.5, (1, 1)),
        ("cabinet", (0.6, 1.0), (0.35, 0.45), (0.85, 1.9), "wall", 0.6, (1, 1)),
        ("towel", (0.4, 0.5), (0.05, 0.05), (0.5, 0.6), "mounted", 0.5, (1, 1)),
    ],
}


def _overlap3(a: Box, b: Box, margin: float = 0.0) -> bool:
    return all(a[0][k] < b[1][k] + margin and b[0][k] < a[1][k] + margin for k in range(3))


def _overlap2(a: Rect, b: Rect) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


class _Builder:
    """Accumulates SceneObjects with consecutive instance ids (1, 2, ...)."""

    def __init__(self) -> None:
        self.objects: list[SceneObject] = []
        self._count: dict[str, int] = {}

    def add(self, category: str, room: str, boxes: list[Box]) -> SceneObject:
        lo = tuple(min(b[0][k] for b in boxes) for k in range(3))
        hi = tuple(max(b[1][k] for b in boxes) for k in range(3))
        k = self._count.get(category, 0)
        self._count[category] = k + 1
        obj = SceneObject(
            object_id=len(self.objects) + 1,
            name=f"{category}_{k}",
            category=category,
            mpcat40_id=MPCAT40_ID[category],
            room=room,
            bbox_min=lo,  # type: ignore[arg-type]
            bbox_max=hi,  # type: ignore[arg-type]
            boxes=[(tuple(round(v, 4) for v in b[0]), tuple(round(v, 4) for v in b[1])) for b in boxes],  # type: ignore[misc]
        )
        self.objects.append(obj)
        return obj


def _furniture_boxes(category: str, lo: Vec3, hi: Vec3) -> list[Box]:
    """A few boxes for tables and chairs (legs / a back); one box otherwise."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    if category == "table" and y1 - y0 > 0.3:
        t, leg = 0.04, 0.05
        boxes: list[Box] = [((x0, y1 - t, z0), (x1, y1, z1))]
        for lx, lz in ((x0, z0), (x1 - leg, z0), (x0, z1 - leg), (x1 - leg, z1 - leg)):
            boxes.append(((lx, y0, lz), (lx + leg, y1 - t, lz + leg)))
        return boxes
    if category == "chair":
        seat = y0 + 0.45
        # Back along the side with the larger coordinate on the shorter axis is arbitrary; use +z / +x side.
        if x1 - x0 >= z1 - z0:
            back: Box = ((x0, seat, z1 - 0.06), (x1, y1, z1))
        else:
            back = ((x1 - 0.06, seat, z0), (x1, y1, z1))
        return [((x0, y0, z0), (x1, seat, z1)), back]
    return [(lo, hi)]


class _Placer:
    """Places furniture of one room by recipe, avoiding doorway zones and other objects."""

    def __init__(self, house_rects: dict[str, Rect], keepout: list[Rect], window_zones: list[Box]) -> None:
        self.rects = house_rects
        self.keepout = keepout
        self.window_zones = window_zones
        self.placed: list[tuple[str, str, Box]] = []  # room, category, bbox

    def _free(self, box: Box, mounted: bool) -> bool:
        foot = (box[0][0], box[0][2], box[1][0], box[1][2])
        if not mounted and any(_overlap2(foot, k) for k in self.keepout):
            return False
        if mounted and any(_overlap3(box, w, 0.05) for w in self.window_zones):
            return False
        if mounted and any(_overlap2(foot, k) for k in self.keepout):
            return False
        return not any(_overlap3(box, b, 0.03) for _, _, b in self.placed)

    def try_place(
        self, rng: np.random.Generator, room: str, category: str, w: float, d: float, h: float, how: str
    ) -> Optional[Box]:
        x0, z0, x1, z1 = self.rects[room]
        half = WALL_THICKNESS / 2 + 0.01
        ix0, iz0, ix1, iz1 = x0 + half, z0 + half, x1 - half, z1 - half
        for _ in range(30):
            box: Optional[Box] = None
            mounted = how == "mounted"
            if how in ("wall", "mounted", "corner"):
                side = int(rng.integers(4))  # 0: -z wall, 1: +z wall, 2: -x wall, 3: +x wall
                along_lo, along_hi = (ix0, ix1) if side < 2 else (iz0, iz1)
                if along_hi - along_lo < w + 0.02:
                    continue
                if how == "corner":
                    a = along_lo if rng.random() < 0.5 else along_hi - w
                else:
                    a = rng.uniform(along_lo, along_hi - w)
                y0 = rng.uniform(1.2, 1.5) if mounted else 0.0
                if mounted and category == "towel":
                    y0 = rng.uniform(0.8, 1.0)
                y1 = y0 + h
                if side == 0:
                    box = ((a, y0, iz0), (a + w, y1, iz0 + d))
                elif side == 1:
                    box = ((a, y0, iz1 - d), (a + w, y1, iz1))
                elif side == 2:
                    box = ((ix0, y0, a), (ix0 + d, y1, a + w))
                else:
                    box = ((ix1 - d, y0, a), (ix1, y1, a + w))
            elif how == "center":
                m = 0.7
                if ix1 - ix0 < w + 2 * m or iz1 - iz0 < d + 2 * m:
                    return None
                cx = rng.uniform(ix0 + m + w / 2, ix1 - m - w / 2)
                cz = rng.uniform(iz0 + m + d / 2, iz1 - m - d / 2)
                box = ((cx - w / 2, 0.0, cz - d / 2), (cx + w / 2, h, cz + d / 2))
            elif how.startswith(("on:", "around:", "front:")):
                kind, parent_cat = how.split(":")
                parents = [b for r, c, b in self.placed if r == room and c == parent_cat]
                if not parents:
                    return None
                (px0, _, pz0), (px1, py1, pz1) = parents[-1]
                if kind == "on":
                    if px1 - px0 < w or pz1 - pz0 < d:
                        w, d = min(w, px1 - px0), min(d, pz1 - pz0)
                    cx = rng.uniform(px0 + w / 2, px1 - w / 2)
                    cz = rng.uniform(pz0 + d / 2, pz1 - d / 2)
                    box = ((cx - w / 2, py1, cz - d / 2), (cx + w / 2, py1 + h, cz + d / 2))
                    # Sitting on its parent: no overlap test against it.
                    return box
                long_x = px1 - px0 >= pz1 - pz0
                if kind == "around":
                    s = int(rng.integers(2))
                    if long_x:
                        cx = rng.uniform(px0 + w / 2, px1 - w / 2)
                        cz = pz0 - 0.05 - d / 2 if s == 0 else pz1 + 0.05 + d / 2
                    else:
                        cz = rng.uniform(pz0 + w / 2, pz1 - w / 2)
                        cx = px0 - 0.05 - d / 2 if s == 0 else px1 + 0.05 + d / 2
                else:  # front of a desk: on the side facing the room centre
                    rcx, rcz = (x0 + x1) / 2, (z0 + z1) / 2
                    if long_x:
                        cx = (px0 + px1) / 2
                        cz = pz0 - 0.1 - d / 2 if rcz < (pz0 + pz1) / 2 else pz1 + 0.1 + d / 2
                    else:
                        cz = (pz0 + pz1) / 2
                        cx = px0 - 0.1 - d / 2 if rcx < (px0 + px1) / 2 else px1 + 0.1 + d / 2
                box = ((cx - w / 2, 0.0, cz - d / 2), (cx + w / 2, h, cz + d / 2))
                if not (ix0 <= box[0][0] and box[1][0] <= ix1 and iz0 <= box[0][2] and box[1][2] <= iz1):
                    continue
            if box is not None and self._free(box, mounted):
                return box
        return None


# ------------------------------------------------------------------------------------------- generation


def generate_house(
    seed: int, scene_id: Optional[str] = None, min_rooms: int = 4, max_rooms: int = 10
) -> House:
    """A deterministic procedural house for ``seed`` (same seed and arguments -> identical json)."""
    if not 1 <= min_rooms <= max_rooms:
        raise ValueError(f"need 1 <= min_rooms <= max_rooms, got {min_rooms}, {max_rooms}")
    scene_id = scene_id or f"cm2_house_{seed:05d}"
    for attempt in range(50):
        rng = np.random.default_rng([int(seed), attempt])
        house = _try_generate(rng, seed, scene_id, min_rooms, max_rooms)
        if house is not None:
            return house
    raise RuntimeError(f"could not generate a connected house for seed {seed}")


def _try_generate(
    rng: np.random.Generator, seed: int, scene_id: str, min_rooms: int, max_rooms: int
) -> Optional[House]:
    n_target = int(rng.integers(min_rooms, max_rooms + 1))
    area = n_target * rng.uniform(9.0, 15.0)
    aspect = rng.uniform(1.0, 1.6)
    width, depth = _snap(math.sqrt(area * aspect)), _snap(math.sqrt(area / aspect))
    rects = _split_footprint(width, depth, n_target, rng)
    if len(rects) < min_rooms:
        return None
    has_hallway = n_target >= 6
    types = _assign_room_types(rects, rng, has_hallway)
    # Centre the house on the origin (MP3D scenes are roughly centred too).
    ox, oz = _snap(width / 2), _snap(depth / 2)
    rects = [(_snap(r[0] - ox), _snap(r[1] - oz), _snap(r[2] - ox), _snap(r[3] - oz)) for r in rects]
    counts: dict[str, int] = {}
    rooms = []
    for r, t in zip(rects, types):
        k = counts.get(t, 0)
        counts[t] = k + 1
        rooms.append(Room(f"{t.replace(' ', '_')}_{k}", t, (r[0], r[1]), (r[2], r[3])))

    # Room graph: edges where the shared wall leaves room for a doorway away from the corners.
    min_seg = MIN_DOOR_WIDTH + 0.4
    edges = []
    for i in range(len(rects)):
        for j in range(i + 1, len(rects)):
            seg = _shared_segment(rects[i], rects[j])
            if seg and seg[3] - seg[2] >= min_seg:
                edges.append((i, j, seg))
    chosen = _choose_doors(len(rects), edges, types, rng)
    if chosen is None:
        return None

    wall_height = _snap(rng.uniform(2.5, 3.0))
    doorways: list[Doorway] = []
    openings: list[tuple[str, float, float, float]] = []  # axis, line, lo, hi
    for i, j, (axis, line, lo, hi) in chosen:
        w = _snap(rng.uniform(MIN_DOOR_WIDTH, 1.1))
        c = _snap(rng.uniform(lo + w / 2 + 0.2, hi - w / 2 - 0.2)) if hi - lo > w + 0.4 else (lo + hi) / 2
        openings.append((axis, line, c - w / 2, c + w / 2))
        center = (line, c) if axis == "x" else (c, line)
        doorways.append(
            Doorway((rooms[i].name, rooms[j].name), (float(center[0]), float(center[1])), float(w))
        )

    b = _Builder()
    room_rects = {room.name: (*room.min_xz, *room.max_xz) for room in rooms}
    for room in rooms:
        (x0, z0), (x1, z1) = room.min_xz, room.max_xz
        b.add("floor", room.name, [((x0, -FLOOR_THICKNESS, z0), (x1, 0.0, z1))])
    window_zones = _build_walls(b, rooms, rects, openings, wall_height, rng)
    for room in rooms:
        (x0, z0), (x1, z1) = room.min_xz, room.max_xz
        b.add("ceiling", room.name, [((x0, wall_height, z0), (x1, wall_height + FLOOR_THICKNESS, z1))])

    # Doorway keep-out zones (both sides), then open door leaves against the wall next to some openings.
    keepout: list[Rect] = []
    for axis, line, lo, hi in openings:
        if axis == "x":
            keepout.append((line - 0.9, lo - 0.15, line + 0.9, hi + 0.15))
        else:
            keepout.append((lo - 0.15, line - 0.9, hi + 0.15, line + 0.9))
    placer = _Placer(room_rects, keepout, window_zones)
    removable: list[int] = []
    for (i, j, _), (axis, line, lo, hi) in zip(chosen, openings):
        if rng.random() < 0.6:
            leaf = _door_leaf(axis, line, lo, hi, rects[i], rects[j], rng)
            obj = b.add("door", rooms[i].name, [leaf])
            placer.placed.append((rooms[i].name, "door", leaf))
            removable.append(obj.object_id)
    for room in rooms:
        for cat, wr, dr, hr, how, p, (cmin, cmax) in _RECIPES.get(room.room_type, []):
            if rng.random() >= p:
                continue
            for _ in range(int(rng.integers(cmin, cmax + 1))):
                w, d, h = rng.uniform(*wr), rng.uniform(*dr), rng.uniform(*hr)
                box = placer.try_place(rng, room.name, cat, w, d, h, how)
                if box is None:
                    continue
                box = (tuple(round(v, 3) for v in box[0]), tuple(round(v, 3) for v in box[1]))  # type: ignore[assignment]
                placer.placed.append((room.name, cat, box))
                obj = b.add(cat, room.name, _furniture_boxes(cat, box[0], box[1]))
                removable.append(obj.object_id)
    house = House(scene_id, int(seed), rooms, b.objects, doorways, float(wall_height), 0.0)
    _drop_disconnecting(house, removable)
    _renumber(house)
    return house


def _choose_doors(
    n: int, edges: list[tuple[int, int, Any]], types: list[str], rng: np.random.Generator
) -> Optional[list[tuple[int, int, Any]]]:
    """A random spanning tree of the room graph; private rooms (bathrooms, closets) become leaves."""
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    order = rng.permutation(len(edges))

    def weight(e: tuple[int, int, Any]) -> int:
        i, j, _ = e
        return (
            int(types[i] in _PRIVATE)
            + int(types[j] in _PRIVATE) * 1
            + 2 * int(types[i] in _PRIVATE and types[j] in _PRIVATE)
        )

    ranked = sorted((edges[k] for k in order), key=weight)
    chosen = []
    degree = [0] * n
    for e in ranked:
        i, j, _ = e
        # A private room keeps a single door.
        if (types[i] in _PRIVATE and degree[i] > 0) or (types[j] in _PRIVATE and degree[j] > 0):
            continue
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[ri] = rj
            chosen.append(e)
            degree[i] += 1
            degree[j] += 1
    if len(chosen) != n - 1:
        return None
    # A few loops between public rooms, as real homes have.
    for e in ranked:
        i, j, _ = e
        if e not in chosen and types[i] not in _PRIVATE and types[j] not in _PRIVATE and rng.random() < 0.25:
            chosen.append(e)
    return chosen


def _wall_lines(rects: list[Rect]) -> dict[tuple[str, float], list[tuple[float, float]]]:
    """Merged wall centre-line intervals: ('x', x) -> z intervals, ('z', z) -> x intervals."""
    raw: dict[tuple[str, float], list[tuple[float, float]]] = {}
    for x0, z0, x1, z1 in rects:
        raw.setdefault(("x", x0), []).append((z0, z1))
        raw.setdefault(("x", x1), []).append((z0, z1))
        raw.setdefault(("z", z0), []).append((x0, x1))
        raw.setdefault(("z", z1), []).append((x0, x1))
    merged = {}
    for key, ivs in raw.items():
        ivs.sort()
        out = [list(ivs[0])]
        for lo, hi in ivs[1:]:
            if lo <= out[-1][1] + _EPS:
                out[-1][1] = max(out[-1][1], hi)
            else:
                out.append([lo, hi])
        merged[key] = [(a, c) for a, c in out]
    return merged


def _build_walls(
    b: _Builder,
    rooms: list[Room],
    rects: list[Rect],
    openings: list[tuple[str, float, float, float]],
    height: float,
    rng: np.random.Generator,
) -> list[Box]:
    """Wall boxes with door gaps (+ lintels) and windows on exterior walls. Returns window boxes."""
    t = WALL_THICKNESS
    lines = _wall_lines(rects)
    xs = [r[0] for r in rects] + [r[2] for r in rects]
    zs = [r[1] for r in rects] + [r[3] for r in rects]
    hx0, hx1, hz0, hz1 = min(xs), max(xs), min(zs), max(zs)

    def passes_through(axis: str, line: float, at: float) -> bool:
        # Does a wall of the other axis run through the point (line on ``axis``, ``at``) strictly inside?
        other = "z" if axis == "x" else "x"
        return any(lo + _EPS < line < hi - _EPS for lo, hi in lines.get((other, at), []))

    windows: list[Box] = []
    for (axis, line), intervals in sorted(lines.items()):
        exterior = (axis == "x" and line in (hx0, hx1)) or (axis == "z" and line in (hz0, hz1))
        for lo, hi in intervals:
            # Horizontal (z = const) walls own the corners; vertical ones stop at their faces.
            if axis == "z":
                elo = lo - (0.0 if passes_through("z", line, lo) else t / 2)
                ehi = hi + (0.0 if passes_through("z", line, hi) else t / 2)
            else:
                elo, ehi = lo + t / 2, hi - t / 2
            gaps = sorted(
                (g0, g1, "door") for a, ln, g0, g1 in openings if a == axis and ln == line and lo < g0 < hi
            )
            if exterior and hi - lo > 2.0:
                ww = _snap(rng.uniform(0.8, min(1.6, hi - lo - 1.0)))
                for _ in range(10):
                    c = _snap(rng.uniform(lo + ww / 2 + 0.4, hi - ww / 2 - 0.4))
                    if all(c + ww / 2 + 0.3 < g0 or c - ww / 2 - 0.3 > g1 for g0, g1, _ in gaps):
                        gaps = sorted([*gaps, (c - ww / 2, c + ww / 2, "window")])
                        break
            pieces: list[tuple[float, float, float, float, str]] = []  # u0, u1, y0, y1, category
            cur = elo
            for g0, g1, kind in gaps:
                pieces.append((cur, g0, 0.0, height, "wall"))
                if kind == "door":
                    pieces.append((g0, g1, DOOR_HEIGHT, height, "wall"))
                else:
                    pieces.append((g0, g1, 0.0, WINDOW_SILL, "wall"))
                    pieces.append((g0, g1, WINDOW_TOP, height, "wall"))
                    pieces.append((g0, g1, WINDOW_SILL, WINDOW_TOP, "window"))
                cur = g1
            pieces.append((cur, ehi, 0.0, height, "wall"))
            for u0, u1, y0, y1, cat in pieces:
                if u1 - u0 < 1e-4:
                    continue
                th = t * 0.3 if cat == "window" else t
                if axis == "z":
                    box: Box = ((u0, y0, line - th / 2), (u1, y1, line + th / 2))
                    probe = ((u0 + u1) / 2, line + 0.01 if line < hz1 else line - 0.01)
                else:
                    box = ((line - th / 2, y0, u0), (line + th / 2, y1, u1))
                    probe = (line + 0.01 if line < hx1 else line - 0.01, (u0 + u1) / 2)
                room = next((r for r in rooms if r.contains(*probe)), rooms[0])
                b.add(cat, room.name, [box])
                if cat == "window":
                    windows.append(box)
    return windows


def _door_leaf(
    axis: str, line: float, lo: float, hi: float, ra: Rect, rb: Rect, rng: np.random.Generator
) -> Box:
    """An open door leaf standing perpendicular to the wall at the hinge side of the opening."""
    t = WALL_THICKNESS
    w = hi - lo
    hinge_lo = rng.random() < 0.5
    u0, u1 = (lo, lo + 0.04) if hinge_lo else (hi - 0.04, hi)
    # Swing into the room that has more depth behind the wall.
    depth_a = (ra[2] - ra[0]) if axis == "x" else (ra[3] - ra[1])
    depth_b = (rb[2] - rb[0]) if axis == "x" else (rb[3] - rb[1])
    a_side = ra[0] if axis == "x" else ra[1]
    a_is_low = a_side < line - _EPS  # room a lies on the low side of the line
    low = a_is_low if depth_a >= depth_b else not a_is_low
    v0, v1 = (line - t / 2 - w + 0.02, line - t / 2) if low else (line + t / 2, line + t / 2 + w - 0.02)
    if axis == "x":
        return ((v0, 0.01, u0), (v1, DOOR_HEIGHT - 0.02, u1))
    return ((u0, 0.01, v0), (u1, DOOR_HEIGHT - 0.02, v1))


def _drop_disconnecting(house: House, removable: list[int]) -> None:
    """Drop furniture/door leaves (newest first) until every doorway and room is in the main component."""
    from habitat_extensions.embedded.worlds.navigation import NavGrid

    for _ in range(len(removable) + 1):
        grid = NavGrid.from_house(house)
        bad_xz = _connectivity_problem(house, grid)
        if bad_xz is None:
            break
        # Remove the most recently placed removable object nearest to the problem spot.
        alive = {o.object_id: o for o in house.objects}
        cands = [oid for oid in removable if oid in alive]
        if not cands:
            return
        victim = min(cands, key=lambda oid: (round(_footprint_distance(alive[oid], *bad_xz), 1), -oid))
        house.objects = [o for o in house.objects if o.object_id != victim]


def _footprint_distance(o: SceneObject, x: float, z: float) -> float:
    dx = max(o.bbox_min[0] - x, 0.0, x - o.bbox_max[0])
    dz = max(o.bbox_min[2] - z, 0.0, z - o.bbox_max[2])
    return math.hypot(dx, dz)


def _renumber(house: House) -> None:
    for k, obj in enumerate(house.objects, start=1):
        obj.object_id = k


def _connectivity_problem(house: House, grid: Any) -> Optional[Vec2]:
    """A spot that is cut off from the main navigable component, or None if all is connected."""
    for d in house.doorways:
        if not grid.is_navigable_xz(*d.center_xz):
            return d.center_xz
    for room in house.rooms:
        (x0, z0), (x1, z1) = room.min_xz, room.max_xz
        free, main = grid.room_coverage(x0, z0, x1, z1)
        if free > 0 and main < 0.5 * free:
            return ((x0 + x1) / 2, (z0 + z1) / 2)
    return None


# ------------------------------------------------------------------------------------------------- mesh

# Base colour per mpcat40 category (RGB in [0, 1]); fixed so RGB carries the category.
_rng_c = np.random.default_rng(12345)
CATEGORY_COLORS: np.ndarray = _rng_c.uniform(0.25, 0.9, size=(len(MPCAT40_NAMES), 3)).astype(np.float32)
CATEGORY_COLORS[MPCAT40_ID["wall"]] = (0.82, 0.80, 0.74)
CATEGORY_COLORS[MPCAT40_ID["floor"]] = (0.55, 0.42, 0.30)
CATEGORY_COLORS[MPCAT40_ID["ceiling"]] = (0.92, 0.92, 0.90)
CATEGORY_COLORS[MPCAT40_ID["window"]] = (0.55, 0.75, 0.92)
CATEGORY_COLORS[MPCAT40_ID["door"]] = (0.50, 0.33, 0.20)
CATEGORY_COLORS[MPCAT40_ID["plant"]] = (0.20, 0.55, 0.22)
CATEGORY_COLORS[0] = (0.0, 0.0, 0.0)

# Unit cube faces: (normal axis, sign) -> 4 corners (counter-clockwise seen from outside).
_FACES = {
    (0, -1): [(0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0)],
    (0, 1): [(1, 0, 0), (1, 1, 0), (1, 1, 1), (1, 0, 1)],
    (1, -1): [(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)],
    (1, 1): [(0, 1, 0), (0, 1, 1), (1, 1, 1), (1, 1, 0)],
    (2, -1): [(0, 0, 0), (0, 1, 0), (1, 1, 0), (1, 0, 0)],
    (2, 1): [(0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)],
}


def _faces_for(category: str, lo: Vec3, floor_y: float) -> list[tuple[int, int]]:
    """Faces worth drawing: floors only their top, ceilings their underside, nothing resting on the floor."""
    if category == "floor":
        return [(1, 1)]
    if category == "ceiling":
        return [(1, -1)]
    faces = list(_FACES)
    if category == "wall":  # wall tops touch the ceiling
        faces.remove((1, 1))
    if lo[1] <= floor_y + 0.02:
        faces.remove((1, -1))
    return faces


def instance_color(category_id: int, object_id: int) -> np.ndarray:
    """Category colour with a small deterministic per-instance variation."""
    h = (object_id * 2654435761) & 0xFFFFFFFF
    var = 0.88 + 0.24 * ((h & 0xFFFF) / 0xFFFF)
    return np.clip(CATEGORY_COLORS[category_id] * var, 0.0, 1.0).astype(np.float32)


def house_mesh(house: House) -> dict[str, np.ndarray]:
    """Non-indexed triangles of the house: positions (T*3, 3), normals, colours, instance and category ids.

    One vertex per triangle corner so per-face attributes (flat normals, instance ids) stay exact.
    """
    pos, nrm, col, inst, cat = [], [], [], [], []
    for obj in house.objects:
        c = instance_color(obj.mpcat40_id, obj.object_id)
        for lo, hi in obj.boxes:
            lo_a, size = np.asarray(lo), np.asarray(hi) - np.asarray(lo)
            for axis, sign in _faces_for(obj.category, lo, house.floor_y):
                q = lo_a + np.asarray(_FACES[(axis, sign)], dtype=np.float64) * size
                n = np.zeros(3)
                n[axis] = sign
                pos.append(q[[0, 1, 2, 0, 2, 3]])
                nrm.append(np.tile(n, (6, 1)))
                col.append(np.tile(c, (6, 1)))
                inst.append(np.full(6, obj.object_id))
                cat.append(np.full(6, obj.mpcat40_id))
    return {
        "positions": np.concatenate(pos).astype(np.float32),
        "normals": np.concatenate(nrm).astype(np.float32),
        "colors": np.concatenate(col).astype(np.float32),
        "instance_ids": np.concatenate(inst).astype(np.int32),
        "category_ids": np.concatenate(cat).astype(np.int32),
    }


# -------------------------------------------------------------------------------------------------- I/O


def write_scene(house: House, scenes_dir: str | Path) -> Path:
    """Write ``{scenes_dir}/{scene_id}/{scene_id}.glb`` and ``.json`` atomically; returns the .glb path.

    The glb is one triangle mesh with vertex colours per category; per-face instance and mpcat40 ids are kept
    as custom vertex attributes ``_INSTANCE_ID`` / ``_MPCAT40_ID`` (three identical corners per face) and the
    instance table in the scene's ``extras``.
    """
    import trimesh

    out_dir = Path(scenes_dir) / house.scene_id
    m = house_mesh(house)
    n_faces = len(m["positions"]) // 3
    mesh = trimesh.Trimesh(
        vertices=m["positions"],
        faces=np.arange(n_faces * 3, dtype=np.int64).reshape(-1, 3),
        vertex_colors=(
            np.concatenate([m["colors"], np.ones((len(m["colors"]), 1), np.float32)], 1) * 255
        ).astype(np.uint8),
        process=False,
    )
    mesh.vertex_attributes["_INSTANCE_ID"] = m["instance_ids"].astype(np.float32)
    mesh.vertex_attributes["_MPCAT40_ID"] = m["category_ids"].astype(np.float32)
    scene = trimesh.Scene()
    scene.add_geometry(mesh, geom_name="house", node_name="house")
    scene.metadata["cm2_instances"] = {
        str(o.object_id): {"name": o.name, "category": o.category, "mpcat40_id": o.mpcat40_id}
        for o in house.objects
    }
    glb = scene.export(file_type="glb")
    glb_path = out_dir / f"{house.scene_id}.glb"
    atomic_write_bytes(out_dir / f"{house.scene_id}.json", json.dumps(house.to_json(), indent=1).encode())
    atomic_write_bytes(glb_path, glb)
    return glb_path


def load_house(path: str | Path) -> House:
    """Load the House described by the .json beside a scene .glb (either path may be given)."""
    p = Path(path)
    json_path = p.with_suffix(".json") if p.suffix.lower() in (".glb", ".gltf", ".ply", ".obj") else p
    if not json_path.is_file():
        raise FileNotFoundError(
            f"scene description {json_path} not found (expected beside the scene file {p})"
        )
    try:
        with open(json_path, encoding="utf-8") as f:
            data = json.load(f)
        return House.from_json(data)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"malformed scene description {json_path}: {type(e).__name__}: {e}") from e
