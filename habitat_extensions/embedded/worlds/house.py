"""Procedural single-floor houses of MP3D room types and object categories (seeded, deterministic).

A footprint is split recursively into rectangular rooms; adjacent rooms are joined by doorways along a
random spanning tree of the room graph (plus a few loops); walls, floors, ceilings, doors, windows and
furniture are axis-aligned boxes. Every box belongs to one :class:`SceneObject` carrying its mpcat40 id, so
every rendered face belongs to exactly one instance (as in MP3D's semantic meshes). Furniture is placed by
room type against walls or free-standing, never in front of doorways; an object that cuts the navigable
grid apart is dropped.

The parts: :mod:`.model` (data model), :mod:`.layout` (rooms and doorways), :mod:`.walls`, :mod:`.furniture`
(recipes as named data and their placement), :mod:`.connectivity` (dropping what cuts the grid apart),
:mod:`.mesh` and :mod:`.scene_files` (``.glb`` / ``.json``). This module runs them in order.
"""

from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np

from habitat_extensions.embedded.worlds.connectivity import drop_disconnecting, renumber
from habitat_extensions.embedded.worlds.furniture import Placer, furnish_room
from habitat_extensions.embedded.worlds.layout import (
    assign_room_types,
    choose_doors,
    shared_segment,
    snap,
    split_footprint,
)
from habitat_extensions.embedded.worlds.model import (
    FLOOR_THICKNESS,
    MIN_DOOR_WIDTH,
    Doorway,
    House,
    ObjectBuilder,
    Rect,
    Room,
)
from habitat_extensions.embedded.worlds.walls import build_walls, door_leaf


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
    width, depth = snap(math.sqrt(area * aspect)), snap(math.sqrt(area / aspect))
    rects = split_footprint(width, depth, n_target, rng)
    if len(rects) < min_rooms:
        return None
    has_hallway = n_target >= 6
    types = assign_room_types(rects, rng, has_hallway)
    # Centre the house on the origin (MP3D scenes are roughly centred too).
    ox, oz = snap(width / 2), snap(depth / 2)
    rects = [(snap(r[0] - ox), snap(r[1] - oz), snap(r[2] - ox), snap(r[3] - oz)) for r in rects]
    rooms = _named_rooms(rects, types)
    chosen = choose_doors(len(rects), _door_candidates(rects), types, rng)
    if chosen is None:
        return None

    wall_height = snap(rng.uniform(2.5, 3.0))
    doorways, openings = _doorways(rng, rooms, chosen)

    b = ObjectBuilder()
    room_rects = {room.name: (*room.min_xz, *room.max_xz) for room in rooms}
    for room in rooms:
        (x0, z0), (x1, z1) = room.min_xz, room.max_xz
        b.add("floor", room.name, [((x0, -FLOOR_THICKNESS, z0), (x1, 0.0, z1))])
    window_zones = build_walls(b, rooms, rects, openings, wall_height, rng)
    for room in rooms:
        (x0, z0), (x1, z1) = room.min_xz, room.max_xz
        b.add("ceiling", room.name, [((x0, wall_height, z0), (x1, wall_height + FLOOR_THICKNESS, z1))])

    # Doorway keep-out zones, then open door leaves against the wall next to some openings, then furniture.
    placer = Placer(room_rects, _doorway_keepout(openings), window_zones)
    removable: list[int] = []
    for (i, j, _), (axis, line, lo, hi) in zip(chosen, openings):
        if rng.random() < 0.6:
            leaf = door_leaf(axis, line, lo, hi, rects[i], rects[j], rng)
            obj = b.add("door", rooms[i].name, [leaf])
            placer.placed.append((rooms[i].name, "door", leaf))
            removable.append(obj.object_id)
    for room in rooms:
        removable += furnish_room(rng, placer, b, room)
    house = House(scene_id, int(seed), rooms, b.objects, doorways, float(wall_height), 0.0)
    drop_disconnecting(house, removable)
    renumber(house)
    return house


Opening = tuple[str, float, float, float]  # wall axis, wall line, lo, hi along the wall


def _named_rooms(rects: list[Rect], types: list[str]) -> list[Room]:
    """Rooms named by type and a per-type count (``bedroom_0``, ``bedroom_1``, ...)."""
    counts: dict[str, int] = {}
    rooms = []
    for r, t in zip(rects, types):
        k = counts.get(t, 0)
        counts[t] = k + 1
        rooms.append(Room(f"{t.replace(' ', '_')}_{k}", t, (r[0], r[1]), (r[2], r[3])))
    return rooms


def _door_candidates(rects: list[Rect]) -> list[tuple[int, int, Any]]:
    """Room graph edges: pairs whose shared wall leaves room for a doorway away from the corners."""
    min_seg = MIN_DOOR_WIDTH + 0.4
    edges = []
    for i in range(len(rects)):
        for j in range(i + 1, len(rects)):
            seg = shared_segment(rects[i], rects[j])
            if seg and seg[3] - seg[2] >= min_seg:
                edges.append((i, j, seg))
    return edges


def _doorways(
    rng: np.random.Generator, rooms: list[Room], chosen: list[tuple[int, int, Any]]
) -> tuple[list[Doorway], list[Opening]]:
    """A doorway of random width on each chosen shared wall, and its opening in the wall."""
    doorways: list[Doorway] = []
    openings: list[Opening] = []
    for i, j, (axis, line, lo, hi) in chosen:
        w = snap(rng.uniform(MIN_DOOR_WIDTH, 1.1))
        c = snap(rng.uniform(lo + w / 2 + 0.2, hi - w / 2 - 0.2)) if hi - lo > w + 0.4 else (lo + hi) / 2
        openings.append((axis, line, c - w / 2, c + w / 2))
        center = (line, c) if axis == "x" else (c, line)
        doorways.append(
            Doorway((rooms[i].name, rooms[j].name), (float(center[0]), float(center[1])), float(w))
        )
    return doorways, openings


def _doorway_keepout(openings: list[Opening]) -> list[Rect]:
    """Floor rectangles on both sides of each opening where no furniture may stand."""
    keepout: list[Rect] = []
    for axis, line, lo, hi in openings:
        if axis == "x":
            keepout.append((line - 0.9, lo - 0.15, line + 0.9, hi + 0.15))
        else:
            keepout.append((lo - 0.15, line - 0.9, hi + 0.15, line + 0.9))
    return keepout
