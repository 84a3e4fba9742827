"""The house as a triangle mesh: flat-shaded boxes coloured by category, with per-face instance and mpcat40
ids (what the renderer draws and the ``.glb`` holds)."""

from __future__ import annotations

import numpy as np

from habitat_extensions.embedded.worlds.model import House, Vec3
from habitat_extensions.semantics import MPCAT40_ID, MPCAT40_NAMES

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
