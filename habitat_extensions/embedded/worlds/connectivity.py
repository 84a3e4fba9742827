"""Connectivity repair: furniture and door leaves that cut the navigable grid apart are dropped."""

from __future__ import annotations

import math
from typing import Any, Optional

from habitat_extensions.embedded.worlds.model import House, SceneObject, Vec2
from habitat_extensions.embedded.worlds.navigation import NavGrid


def drop_disconnecting(house: House, removable: list[int]) -> None:
    """Drop furniture/door leaves (newest first) until every doorway and room is in the main component."""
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


def renumber(house: House) -> None:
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
