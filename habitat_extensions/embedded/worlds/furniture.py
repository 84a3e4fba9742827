"""Furniture by room type: recipes as named data, and the placer that puts them against walls, in corners,
in the middle, on walls or relative to another piece, never in front of doorways or into each other."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Optional

import numpy as np

from habitat_extensions.embedded.worlds.model import (
    WALL_THICKNESS,
    Box,
    ObjectBuilder,
    Rect,
    Room,
    Vec2,
    Vec3,
)


class Placement(Enum):
    """Where a piece goes; the last three are relative to the room's latest piece of ``Recipe.relative_to``."""

    WALL = "wall"  # back against a wall
    CORNER = "corner"  # against a wall, at one of its ends
    CENTER = "center"  # free-standing, at least 0.7 m from the walls
    MOUNTED = "mounted"  # on a wall at a height (pictures, towels, mirrors)
    ON = "on"  # on top of it (cushions on a sofa, a monitor on a cabinet)
    AROUND = "around"  # beside one of its long sides (chairs around a table)
    FRONT = "front"  # in front of it, on the side facing the room centre (a chair at a desk)


RELATIVE_PLACEMENTS = frozenset({Placement.ON, Placement.AROUND, Placement.FRONT})


@dataclass(frozen=True)
class Recipe:
    """One kind of furniture in a room type: size ranges in metres (width along the wall, depth away from it,
    height), where it goes, the probability that the room has it and how many (inclusive range)."""

    category: str
    width: Vec2
    depth: Vec2
    height: Vec2
    placement: Placement
    probability: float
    count: tuple[int, int]
    relative_to: Optional[str] = None  # the category a relative placement refers to
    # Mounted pieces hang with their bottom 1.2-1.5 m up; a recipe may lower that range (towels). The default
    # range is drawn first either way, so a recipe's draws stay in the order the generator has always used.
    mount_height: Optional[Vec2] = None

    def __post_init__(self) -> None:
        if (self.placement in RELATIVE_PLACEMENTS) != (self.relative_to is not None):
            raise ValueError(
                f"recipe {self.category!r}: placement {self.placement.value!r} "
                + (
                    "needs relative_to"
                    if self.relative_to is None
                    else f"takes no relative_to ({self.relative_to!r})"
                )
            )
        if self.mount_height is not None and self.placement is not Placement.MOUNTED:
            raise ValueError(
                f"recipe {self.category!r}: mount_height is for mounted pieces, not {self.placement.value!r}"
            )


# Recipes per MP3D room type, tried in this order (a relative placement refers to a piece placed before it).
# fmt: off
RECIPES: dict[str, tuple[Recipe, ...]] = {
    'bedroom': (
        Recipe('bed', width=(1.4, 1.8), depth=(1.9, 2.1), height=(0.5, 0.6), placement=Placement.WALL, probability=1.0, count=(1, 1)),
        Recipe('cushion', width=(0.5, 0.6), depth=(0.3, 0.4), height=(0.12, 0.18), placement=Placement.ON, relative_to='bed', probability=1.0, count=(1, 2)),
        Recipe('chest_of_drawers', width=(0.8, 1.2), depth=(0.4, 0.5), height=(0.8, 1.0), placement=Placement.WALL, probability=0.9, count=(1, 1)),
        Recipe('cabinet', width=(0.9, 1.3), depth=(0.55, 0.6), height=(1.9, 2.1), placement=Placement.WALL, probability=0.6, count=(1, 1)),
        Recipe('picture', width=(0.5, 0.9), depth=(0.03, 0.03), height=(0.4, 0.7), placement=Placement.MOUNTED, probability=0.8, count=(1, 2)),
        Recipe('plant', width=(0.35, 0.5), depth=(0.35, 0.5), height=(0.6, 1.2), placement=Placement.CORNER, probability=0.4, count=(1, 1)),
        Recipe('chair', width=(0.45, 0.5), depth=(0.45, 0.5), height=(0.85, 0.95), placement=Placement.WALL, probability=0.3, count=(1, 1)),
    ),
    'bathroom': (
        Recipe('toilet', width=(0.38, 0.42), depth=(0.6, 0.7), height=(0.72, 0.8), placement=Placement.WALL, probability=1.0, count=(1, 1)),
        Recipe('sink', width=(0.5, 0.7), depth=(0.42, 0.5), height=(0.82, 0.88), placement=Placement.WALL, probability=1.0, count=(1, 1)),
        Recipe('bathtub', width=(1.5, 1.7), depth=(0.7, 0.8), height=(0.5, 0.6), placement=Placement.WALL, probability=0.5, count=(1, 1)),
        Recipe('shower', width=(0.8, 0.95), depth=(0.8, 0.95), height=(1.9, 2.1), placement=Placement.CORNER, probability=0.6, count=(1, 1)),
        Recipe('towel', width=(0.4, 0.6), depth=(0.05, 0.05), height=(0.5, 0.7), placement=Placement.MOUNTED, probability=0.9, count=(1, 2), mount_height=(0.8, 1.0)),
        Recipe('mirror', width=(0.5, 0.8), depth=(0.03, 0.03), height=(0.6, 0.8), placement=Placement.MOUNTED, probability=0.6, count=(1, 1)),
    ),
    'kitchen': (
        Recipe('counter', width=(1.6, 2.8), depth=(0.6, 0.65), height=(0.88, 0.92), placement=Placement.WALL, probability=1.0, count=(1, 2)),
        Recipe('appliances', width=(0.7, 0.8), depth=(0.65, 0.75), height=(1.7, 1.9), placement=Placement.WALL, probability=1.0, count=(1, 1)),
        Recipe('appliances', width=(0.6, 0.6), depth=(0.6, 0.6), height=(0.85, 0.9), placement=Placement.WALL, probability=0.6, count=(1, 1)),
        Recipe('cabinet', width=(0.8, 1.2), depth=(0.35, 0.45), height=(0.85, 0.95), placement=Placement.WALL, probability=0.4, count=(1, 1)),
        Recipe('table', width=(1.0, 1.3), depth=(0.7, 0.85), height=(0.73, 0.77), placement=Placement.CENTER, probability=0.4, count=(1, 1)),
        Recipe('chair', width=(0.42, 0.48), depth=(0.42, 0.48), height=(0.85, 0.95), placement=Placement.AROUND, relative_to='table', probability=1.0, count=(2, 2)),
        Recipe('stool', width=(0.35, 0.4), depth=(0.35, 0.4), height=(0.6, 0.75), placement=Placement.WALL, probability=0.3, count=(1, 2)),
        Recipe('plant', width=(0.3, 0.4), depth=(0.3, 0.4), height=(0.4, 0.8), placement=Placement.CORNER, probability=0.3, count=(1, 1)),
    ),
    'living room': (
        Recipe('sofa', width=(1.8, 2.4), depth=(0.85, 0.95), height=(0.8, 0.9), placement=Placement.WALL, probability=1.0, count=(1, 1)),
        Recipe('cushion', width=(0.4, 0.5), depth=(0.15, 0.2), height=(0.4, 0.45), placement=Placement.ON, relative_to='sofa', probability=1.0, count=(2, 3)),
        Recipe('table', width=(0.9, 1.2), depth=(0.5, 0.65), height=(0.4, 0.48), placement=Placement.CENTER, probability=0.9, count=(1, 1)),
        Recipe('cabinet', width=(1.2, 1.6), depth=(0.4, 0.5), height=(0.45, 0.55), placement=Placement.WALL, probability=0.9, count=(1, 1)),
        Recipe('tv_monitor', width=(0.9, 1.2), depth=(0.08, 0.1), height=(0.55, 0.7), placement=Placement.ON, relative_to='cabinet', probability=1.0, count=(1, 1)),
        Recipe('fireplace', width=(1.2, 1.6), depth=(0.4, 0.5), height=(1.0, 1.2), placement=Placement.WALL, probability=0.3, count=(1, 1)),
        Recipe('chair', width=(0.75, 0.85), depth=(0.75, 0.85), height=(0.85, 0.95), placement=Placement.WALL, probability=0.5, count=(1, 2)),
        Recipe('plant', width=(0.4, 0.6), depth=(0.4, 0.6), height=(0.8, 1.5), placement=Placement.CORNER, probability=0.7, count=(1, 2)),
        Recipe('picture', width=(0.6, 1.2), depth=(0.03, 0.03), height=(0.5, 0.8), placement=Placement.MOUNTED, probability=0.9, count=(1, 2)),
    ),
    'family room': (
        Recipe('sofa', width=(1.8, 2.2), depth=(0.85, 0.95), height=(0.8, 0.9), placement=Placement.WALL, probability=1.0, count=(1, 1)),
        Recipe('cushion', width=(0.4, 0.5), depth=(0.15, 0.2), height=(0.4, 0.45), placement=Placement.ON, relative_to='sofa', probability=1.0, count=(1, 2)),
        Recipe('cabinet', width=(1.0, 1.4), depth=(0.4, 0.5), height=(0.45, 0.55), placement=Placement.WALL, probability=0.8, count=(1, 1)),
        Recipe('tv_monitor', width=(0.8, 1.1), depth=(0.08, 0.1), height=(0.5, 0.65), placement=Placement.ON, relative_to='cabinet', probability=1.0, count=(1, 1)),
        Recipe('seating', width=(0.6, 0.8), depth=(0.6, 0.8), height=(0.45, 0.6), placement=Placement.CENTER, probability=0.6, count=(1, 1)),
        Recipe('gym_equipment', width=(1.6, 1.9), depth=(0.6, 0.8), height=(1.1, 1.4), placement=Placement.WALL, probability=0.3, count=(1, 1)),
        Recipe('plant', width=(0.4, 0.6), depth=(0.4, 0.6), height=(0.8, 1.4), placement=Placement.CORNER, probability=0.5, count=(1, 1)),
        Recipe('picture', width=(0.6, 1.0), depth=(0.03, 0.03), height=(0.5, 0.8), placement=Placement.MOUNTED, probability=0.7, count=(1, 1)),
    ),
    'dining room': (
        Recipe('table', width=(1.4, 1.8), depth=(0.85, 1.0), height=(0.73, 0.77), placement=Placement.CENTER, probability=1.0, count=(1, 1)),
        Recipe('chair', width=(0.42, 0.48), depth=(0.42, 0.48), height=(0.85, 0.95), placement=Placement.AROUND, relative_to='table', probability=1.0, count=(4, 6)),
        Recipe('cabinet', width=(1.0, 1.6), depth=(0.4, 0.5), height=(0.85, 0.95), placement=Placement.WALL, probability=0.7, count=(1, 1)),
        Recipe('picture', width=(0.6, 1.0), depth=(0.03, 0.03), height=(0.5, 0.8), placement=Placement.MOUNTED, probability=0.8, count=(1, 2)),
        Recipe('plant', width=(0.35, 0.5), depth=(0.35, 0.5), height=(0.6, 1.2), placement=Placement.CORNER, probability=0.5, count=(1, 1)),
    ),
    'office': (
        Recipe('table', width=(1.1, 1.5), depth=(0.6, 0.7), height=(0.73, 0.77), placement=Placement.WALL, probability=1.0, count=(1, 1)),
        Recipe('chair', width=(0.5, 0.55), depth=(0.5, 0.55), height=(0.9, 1.05), placement=Placement.FRONT, relative_to='table', probability=1.0, count=(1, 1)),
        Recipe('tv_monitor', width=(0.5, 0.6), depth=(0.05, 0.08), height=(0.32, 0.4), placement=Placement.ON, relative_to='table', probability=0.7, count=(1, 1)),
        Recipe('shelving', width=(0.8, 1.0), depth=(0.3, 0.4), height=(1.7, 2.0), placement=Placement.WALL, probability=0.8, count=(1, 2)),
        Recipe('cabinet', width=(0.45, 0.55), depth=(0.5, 0.6), height=(0.6, 0.75), placement=Placement.WALL, probability=0.5, count=(1, 1)),
        Recipe('plant', width=(0.3, 0.45), depth=(0.3, 0.45), height=(0.6, 1.2), placement=Placement.CORNER, probability=0.4, count=(1, 1)),
        Recipe('picture', width=(0.5, 0.8), depth=(0.03, 0.03), height=(0.4, 0.6), placement=Placement.MOUNTED, probability=0.6, count=(1, 1)),
    ),
    'hallway': (
        Recipe('picture', width=(0.5, 0.9), depth=(0.03, 0.03), height=(0.4, 0.7), placement=Placement.MOUNTED, probability=0.8, count=(1, 2)),
        Recipe('plant', width=(0.3, 0.4), depth=(0.3, 0.4), height=(0.6, 1.0), placement=Placement.CORNER, probability=0.3, count=(1, 1)),
        Recipe('cabinet', width=(0.8, 1.0), depth=(0.3, 0.35), height=(0.8, 0.9), placement=Placement.WALL, probability=0.3, count=(1, 1)),
    ),
    'closet': (
        Recipe('shelving', width=(0.8, 1.0), depth=(0.35, 0.45), height=(1.8, 2.1), placement=Placement.WALL, probability=1.0, count=(1, 1)),
        Recipe('clothes', width=(0.8, 1.2), depth=(0.45, 0.55), height=(1.0, 1.4), placement=Placement.WALL, probability=0.7, count=(1, 1)),
    ),
    'laundry room': (
        Recipe('appliances', width=(0.6, 0.6), depth=(0.6, 0.65), height=(0.85, 0.9), placement=Placement.WALL, probability=1.0, count=(1, 2)),
        Recipe('sink', width=(0.5, 0.6), depth=(0.45, 0.5), height=(0.85, 0.9), placement=Placement.WALL, probability=0.5, count=(1, 1)),
        Recipe('cabinet', width=(0.6, 1.0), depth=(0.35, 0.45), height=(0.85, 1.9), placement=Placement.WALL, probability=0.6, count=(1, 1)),
        Recipe('towel', width=(0.4, 0.5), depth=(0.05, 0.05), height=(0.5, 0.6), placement=Placement.MOUNTED, probability=0.5, count=(1, 1), mount_height=(0.8, 1.0)),
    ),
}
# fmt: on


def _overlap3(a: Box, b: Box, margin: float = 0.0) -> bool:
    return all(a[0][k] < b[1][k] + margin and b[0][k] < a[1][k] + margin for k in range(3))


def _overlap2(a: Rect, b: Rect) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def furniture_boxes(category: str, lo: Vec3, hi: Vec3) -> list[Box]:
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


class Placer:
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
        self, rng: np.random.Generator, room: str, recipe: Recipe, w: float, d: float, h: float
    ) -> Optional[Box]:
        """A free box of size (w, h, d) for ``recipe`` in ``room`` (30 tries), or None."""
        how = recipe.placement
        x0, z0, x1, z1 = self.rects[room]
        half = WALL_THICKNESS / 2 + 0.01
        ix0, iz0, ix1, iz1 = x0 + half, z0 + half, x1 - half, z1 - half
        for _ in range(30):
            box: Optional[Box] = None
            mounted = how is Placement.MOUNTED
            if how in (Placement.WALL, Placement.MOUNTED, Placement.CORNER):
                side = int(rng.integers(4))  # 0: -z wall, 1: +z wall, 2: -x wall, 3: +x wall
                along_lo, along_hi = (ix0, ix1) if side < 2 else (iz0, iz1)
                if along_hi - along_lo < w + 0.02:
                    continue
                if how is Placement.CORNER:
                    a = along_lo if rng.random() < 0.5 else along_hi - w
                else:
                    a = rng.uniform(along_lo, along_hi - w)
                y0 = rng.uniform(1.2, 1.5) if mounted else 0.0
                if mounted and recipe.mount_height is not None:
                    y0 = rng.uniform(*recipe.mount_height)
                y1 = y0 + h
                if side == 0:
                    box = ((a, y0, iz0), (a + w, y1, iz0 + d))
                elif side == 1:
                    box = ((a, y0, iz1 - d), (a + w, y1, iz1))
                elif side == 2:
                    box = ((ix0, y0, a), (ix0 + d, y1, a + w))
                else:
                    box = ((ix1 - d, y0, a), (ix1, y1, a + w))
            elif how is Placement.CENTER:
                m = 0.7
                if ix1 - ix0 < w + 2 * m or iz1 - iz0 < d + 2 * m:
                    return None
                cx = rng.uniform(ix0 + m + w / 2, ix1 - m - w / 2)
                cz = rng.uniform(iz0 + m + d / 2, iz1 - m - d / 2)
                box = ((cx - w / 2, 0.0, cz - d / 2), (cx + w / 2, h, cz + d / 2))
            elif how in RELATIVE_PLACEMENTS:
                parents = [b for r, c, b in self.placed if r == room and c == recipe.relative_to]
                if not parents:
                    return None
                (px0, _, pz0), (px1, py1, pz1) = parents[-1]
                if how is Placement.ON:
                    if px1 - px0 < w or pz1 - pz0 < d:
                        w, d = min(w, px1 - px0), min(d, pz1 - pz0)
                    cx = rng.uniform(px0 + w / 2, px1 - w / 2)
                    cz = rng.uniform(pz0 + d / 2, pz1 - d / 2)
                    box = ((cx - w / 2, py1, cz - d / 2), (cx + w / 2, py1 + h, cz + d / 2))
                    # Sitting on its parent: no overlap test against it.
                    return box
                long_x = px1 - px0 >= pz1 - pz0
                if how is Placement.AROUND:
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


def furnish_room(rng: np.random.Generator, placer: Placer, builder: ObjectBuilder, room: Room) -> list[int]:
    """Place the room type's recipes in order; returns the instance ids added (all of them removable)."""
    added: list[int] = []
    for recipe in RECIPES.get(room.room_type, ()):
        if rng.random() >= recipe.probability:
            continue
        for _ in range(int(rng.integers(recipe.count[0], recipe.count[1] + 1))):
            w, d, h = rng.uniform(*recipe.width), rng.uniform(*recipe.depth), rng.uniform(*recipe.height)
            box = placer.try_place(rng, room.name, recipe, w, d, h)
            if box is None:
                continue
            box = (tuple(round(v, 3) for v in box[0]), tuple(round(v, 3) for v in box[1]))  # type: ignore[assignment]
            placer.placed.append((room.name, recipe.category, box))
            obj = builder.add(recipe.category, room.name, furniture_boxes(recipe.category, box[0], box[1]))
            added.append(obj.object_id)
    return added
