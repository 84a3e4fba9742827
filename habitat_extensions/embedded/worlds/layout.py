"""The floor plan: a footprint split into rectangular rooms, their room types and the doorways between them
(a random spanning tree of the room graph plus a few loops)."""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from habitat_extensions.embedded.worlds.model import EPS, SNAP, Rect


def snap(v: float) -> float:
    return round(round(v / SNAP) * SNAP, 4)


def split_footprint(width: float, depth: float, n_rooms: int, rng: np.random.Generator) -> list[Rect]:
    """Recursive rectangle splitting; a hallway strip is carved first in larger houses."""
    min_side = 2.0
    rects: list[Rect] = [(0.0, 0.0, width, depth)]
    if n_rooms >= 6:
        # A corridor across the longer side, joining many rooms (as real floor plans do).
        hw = snap(rng.uniform(1.3, 1.6))
        if width >= depth:
            c = snap(rng.uniform(0.4, 0.6) * depth)
            rects = [
                (0.0, 0.0, width, c - hw / 2),
                (0.0, c - hw / 2, width, c + hw / 2),
                (0.0, c + hw / 2, width, depth),
            ]
        else:
            c = snap(rng.uniform(0.4, 0.6) * width)
            rects = [
                (0.0, 0.0, c - hw / 2, depth),
                (c - hw / 2, 0.0, c + hw / 2, depth),
                (c + hw / 2, 0.0, width, depth),
            ]
        rects = [tuple(snap(v) for v in r) for r in rects]  # type: ignore[misc]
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
        cut = snap(lo + rng.uniform(0.3, 0.7) * (hi - lo))
        cut = min(max(cut, lo + min_side), hi - min_side)
        if along_x:
            rects += [(x0, z0, cut, z1), (cut, z0, x1, z1)]
        else:
            rects += [(x0, z0, x1, cut), (x0, cut, x1, z1)]
    return rects


def shared_segment(a: Rect, b: Rect) -> Optional[tuple[str, float, float, float]]:
    """(axis, line coordinate, lo, hi) of the wall shared by two rects; axis 'x' = line x=const."""
    for ax, (ia0, ia1, ib0, ib1, ja0, ja1, jb0, jb1) in (
        ("x", (a[2], a[0], b[0], b[2], a[1], a[3], b[1], b[3])),
        ("z", (a[3], a[1], b[1], b[3], a[0], a[2], b[0], b[2])),
    ):
        for line in ({ia0} & {ib0}) | ({ia1} & {ib1}):
            lo, hi = max(ja0, jb0), min(ja1, jb1)
            if hi - lo > EPS:
                return ax, line, lo, hi
    return None


PRIVATE_ROOM_TYPES = frozenset({"bathroom", "closet", "laundry room", "toilet"})


def assign_room_types(rects: list[Rect], rng: np.random.Generator, has_hallway: bool) -> list[str]:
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


def choose_doors(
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
            int(types[i] in PRIVATE_ROOM_TYPES)
            + int(types[j] in PRIVATE_ROOM_TYPES) * 1
            + 2 * int(types[i] in PRIVATE_ROOM_TYPES and types[j] in PRIVATE_ROOM_TYPES)
        )

    ranked = sorted((edges[k] for k in order), key=weight)
    chosen = []
    degree = [0] * n
    for e in ranked:
        i, j, _ = e
        # A private room keeps a single door.
        if (types[i] in PRIVATE_ROOM_TYPES and degree[i] > 0) or (
            types[j] in PRIVATE_ROOM_TYPES and degree[j] > 0
        ):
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
        if (
            e not in chosen
            and types[i] not in PRIVATE_ROOM_TYPES
            and types[j] not in PRIVATE_ROOM_TYPES
            and rng.random() < 0.25
        ):
            chosen.append(e)
    return chosen
