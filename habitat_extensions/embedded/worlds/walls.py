"""Walls with door gaps, lintels and exterior windows, and the open door leaves beside some doorways."""

from __future__ import annotations

import numpy as np

from habitat_extensions.embedded.worlds.layout import snap
from habitat_extensions.embedded.worlds.model import (
    DOOR_HEIGHT,
    EPS,
    WALL_THICKNESS,
    WINDOW_SILL,
    WINDOW_TOP,
    Box,
    ObjectBuilder,
    Rect,
    Room,
)


def wall_lines(rects: list[Rect]) -> dict[tuple[str, float], list[tuple[float, float]]]:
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
            if lo <= out[-1][1] + EPS:
                out[-1][1] = max(out[-1][1], hi)
            else:
                out.append([lo, hi])
        merged[key] = [(a, c) for a, c in out]
    return merged


def build_walls(
    b: ObjectBuilder,
    rooms: list[Room],
    rects: list[Rect],
    openings: list[tuple[str, float, float, float]],
    height: float,
    rng: np.random.Generator,
) -> list[Box]:
    """Wall boxes with door gaps (+ lintels) and windows on exterior walls. Returns window boxes."""
    t = WALL_THICKNESS
    lines = wall_lines(rects)
    xs = [r[0] for r in rects] + [r[2] for r in rects]
    zs = [r[1] for r in rects] + [r[3] for r in rects]
    hx0, hx1, hz0, hz1 = min(xs), max(xs), min(zs), max(zs)

    def passes_through(axis: str, line: float, at: float) -> bool:
        # Does a wall of the other axis run through the point (line on ``axis``, ``at``) strictly inside?
        other = "z" if axis == "x" else "x"
        return any(lo + EPS < line < hi - EPS for lo, hi in lines.get((other, at), []))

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
                ww = snap(rng.uniform(0.8, min(1.6, hi - lo - 1.0)))
                for _ in range(10):
                    c = snap(rng.uniform(lo + ww / 2 + 0.4, hi - ww / 2 - 0.4))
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


def door_leaf(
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
    a_is_low = a_side < line - EPS  # room a lies on the low side of the line
    low = a_is_low if depth_a >= depth_b else not a_is_low
    v0, v1 = (line - t / 2 - w + 0.02, line - t / 2) if low else (line + t / 2, line + t / 2 + w - 0.02)
    if axis == "x":
        return ((v0, 0.01, u0), (v1, DOOR_HEIGHT - 0.02, u1))
    return ((u0, 0.01, v0), (u1, DOOR_HEIGHT - 0.02, v1))
