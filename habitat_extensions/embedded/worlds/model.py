"""The embedded house's data model: rooms, semantic objects (boxes with an mpcat40 id), doorways, and the
:class:`House` with its ``.json`` form; the building constants every part of the generator shares."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from habitat_extensions.semantics import MPCAT40_ID

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Box = tuple[Vec3, Vec3]
Rect = tuple[float, float, float, float]  # x0, z0, x1, z1

WALL_THICKNESS = 0.12
DOOR_HEIGHT = 2.1
WINDOW_SILL = 0.9
WINDOW_TOP = 2.1
MIN_DOOR_WIDTH = 0.9
FLOOR_THICKNESS = 0.05
# Snap every layout coordinate to this grid (centimetre-exact json, stable adjacency tests).
SNAP = 0.05
EPS = 1e-6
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
    # How obstacles bound the agent (navigation.OBSTACLE_CORNERS): "round" since format 2; format-1 files
    # load as "square", the motion their datasets' reference actions were recorded with.
    obstacle_corners: str = "round"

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

    def to_json(self) -> dict:
        return {
            "format": "cm2_embedded_house/2",
            "scene_id": self.scene_id,
            "obstacle_corners": self.obstacle_corners,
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
            obstacle_corners=str(d.get("obstacle_corners", "square")),
        )


class ObjectBuilder:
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
