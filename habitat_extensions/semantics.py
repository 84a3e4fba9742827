"""Matterport3D mpcat40 categories and CM2's 27 classes: the one place for the 40 -> 27 mapping.

Habitat-sim on MP3D gives per-instance mpcat40 ids (``semantic_annotations()``); the embedded world emits
the same ids, so :func:`mpcat40_to_cm2` serves both.
"""

from __future__ import annotations

import numpy as np

# mpcat40 index -> name (index 0 is void; -1 is also treated as void).
MPCAT40_NAMES: tuple[str, ...] = (
    "void", "wall", "floor", "chair", "door", "table", "picture", "cabinet", "cushion", "window",
    "sofa", "bed", "curtain", "chest_of_drawers", "plant", "sink", "stairs", "ceiling", "toilet", "stool",
    "towel", "mirror", "tv_monitor", "shower", "column", "bathtub", "counter", "fireplace", "lighting", "beam",
    "railing", "shelving", "blinds", "gym_equipment", "seating", "board_panel", "furniture", "appliances",
    "clothes", "objects", "misc",
)  # fmt: skip
MPCAT40_ID: dict[str, int] = {name: i for i, name in enumerate(MPCAT40_NAMES)}

CM2_CLASS_NAMES: tuple[str, ...] = (
    "void", "chair", "door", "table", "cushion", "sofa", "bed", "plant", "sink", "toilet",
    "tv_monitor", "shower", "bathtub", "counter", "appliances", "structure", "other", "free-space", "picture",
    "cabinet", "chest_of_drawers", "stool", "towel", "fireplace", "gym_equipment", "seating", "clothes",
)  # fmt: skip
NUM_CM2_CLASSES = len(CM2_CLASS_NAMES)  # 27
CM2_CLASS_ID: dict[str, int] = {name: i for i, name in enumerate(CM2_CLASS_NAMES)}

# mpcat40 index -> CM2 class index (from shared/reference/mp3d_27_classes.md).
_MPCAT40_TO_CM2_BY_NAME: dict[str, str] = {
    "void": "void", "wall": "structure", "floor": "free-space", "chair": "chair", "door": "door",
    "table": "table", "picture": "picture", "cabinet": "cabinet", "cushion": "cushion", "window": "structure",
    "sofa": "sofa", "bed": "bed", "curtain": "other", "chest_of_drawers": "chest_of_drawers", "plant": "plant",
    "sink": "sink", "stairs": "free-space", "ceiling": "free-space", "toilet": "toilet", "stool": "stool",
    "towel": "towel", "mirror": "other", "tv_monitor": "tv_monitor", "shower": "shower", "column": "structure",
    "bathtub": "bathtub", "counter": "counter", "fireplace": "fireplace", "lighting": "other", "beam": "other",
    "railing": "other", "shelving": "other", "blinds": "other", "gym_equipment": "gym_equipment",
    "seating": "seating", "board_panel": "other", "furniture": "other", "appliances": "appliances",
    "clothes": "clothes", "objects": "other", "misc": "other",
}  # fmt: skip
MPCAT40_TO_CM2: np.ndarray = np.array(
    [CM2_CLASS_ID[_MPCAT40_TO_CM2_BY_NAME[name]] for name in MPCAT40_NAMES], dtype=np.uint8
)


def mpcat40_to_cm2(ids: np.ndarray) -> np.ndarray:
    """Map an array of mpcat40 ids (-1 and 0 are void; out-of-range ids raise) to CM2 class ids (uint8)."""
    ids = np.asarray(ids)
    if ids.size and (ids.max() >= len(MPCAT40_NAMES) or ids.min() < -1):
        bad = ids[(ids >= len(MPCAT40_NAMES)) | (ids < -1)].flat[0]
        raise ValueError(f"mpcat40 id {int(bad)} is outside [-1, {len(MPCAT40_NAMES) - 1}]")
    return MPCAT40_TO_CM2[np.clip(ids, 0, None)]


# A fixed colour per CM2 class for pictures of maps (RGB uint8).
CM2_CLASS_COLORS: np.ndarray = np.array(
    [
        (255, 255, 255), (31, 119, 180), (174, 199, 232), (255, 127, 14), (255, 187, 120), (44, 160, 44),
        (152, 223, 138), (214, 39, 40), (255, 152, 150), (148, 103, 189), (197, 176, 213), (140, 86, 75),
        (196, 156, 148), (227, 119, 194), (247, 182, 210), (90, 90, 90), (199, 199, 199), (230, 230, 200),
        (188, 189, 34), (219, 219, 141), (23, 190, 207), (158, 218, 229), (57, 59, 121), (82, 84, 163),
        (107, 110, 207), (156, 158, 222), (99, 121, 57),
    ],
    dtype=np.uint8,
)  # fmt: skip
