"""Pictures of maps and episodes (numpy RGB uint8, writable with ``imageio.imwrite``).

- :func:`colorize_semantic_map`, :func:`colorize_occupancy`: class ids -> colours (semantics.CM2_CLASS_COLORS).
- :func:`draw_episode`: a top-down view of the scene map with the reference path, the goal and its success
  circle, the agent path and its pose, plus optionally a panel of a (predicted) egocentric semantic map with predicted and ground-truth
  waypoints. Paths and the agent marker are drawn with habitat's ``maps.draw_path`` / ``maps.draw_agent``.
"""

from __future__ import annotations

import math
from typing import Optional

import cv2
import numpy as np
from habitat.utils.visualizations import maps

from habitat_extensions.conventions import DEFAULT_MAP, MapGeometry, Occupancy, world_to_local
from habitat_extensions.semantics import CM2_CLASS_COLORS
from habitat_extensions.task.gt_maps import SceneMap

OCCUPANCY_COLORS = np.zeros((3, 3), dtype=np.uint8)
OCCUPANCY_COLORS[int(Occupancy.VOID)] = (255, 255, 255)
OCCUPANCY_COLORS[int(Occupancy.OCCUPIED)] = (60, 60, 60)
OCCUPANCY_COLORS[int(Occupancy.FREE)] = (190, 220, 190)

REFERENCE_PATH_COLOR = (0, 160, 0)
AGENT_PATH_COLOR = (30, 60, 230)
PREDICTED_WAYPOINT_COLOR = (220, 20, 20)
GT_WAYPOINT_COLOR = (0, 160, 0)
GOAL_COLOR = (230, 120, 0)
# habitat's TopDownMap passes (heading + pi) to maps.draw_agent: its sprite points down at angle 0 and turns
# counter-clockwise on screen, as yaw does on our maps (rows +z, columns +x).
_HABITAT_SPRITE_OFFSET = math.pi


def colorize_semantic_map(ids: np.ndarray) -> np.ndarray:
    """CM2 class ids (H, W) -> RGB (H, W, 3) uint8; accepts (C, H, W) probabilities too (argmax)."""
    ids = np.asarray(ids)
    if ids.ndim == 3:
        ids = ids.argmax(0)
    return CM2_CLASS_COLORS[np.clip(ids.astype(np.int64), 0, len(CM2_CLASS_COLORS) - 1)]


def colorize_occupancy(ids: np.ndarray) -> np.ndarray:
    """Occupancy ids (H, W) (or (3, H, W) probabilities) -> RGB (H, W, 3) uint8: void white, occupied dark
    grey, free light green."""
    ids = np.asarray(ids)
    if ids.ndim == 3:
        ids = ids.argmax(0)
    return OCCUPANCY_COLORS[np.clip(ids.astype(np.int64), 0, 2)]


def _to_pixels(scene_map: SceneMap, xyz: np.ndarray) -> list[tuple[int, int]]:
    row, col = scene_map.world_to_cell(np.asarray(xyz, dtype=np.float64).reshape(-1, 3)[:, [0, 2]])
    return [(int(r), int(c)) for r, c in zip(row, col)]


def _egocentric_pixels(
    xyz: np.ndarray, agent_pose: np.ndarray, geometry: MapGeometry
) -> list[tuple[int, int]]:
    local = world_to_local(
        np.asarray(xyz, dtype=np.float64).reshape(-1, 3)[:, [0, 2]], agent_pose[:2], agent_pose[2]
    )
    row, col = geometry.local_to_cell(local[:, 0], local[:, 1])
    return [(math.floor(r), math.floor(c)) for r, c in zip(row, col)]


def _draw_markers(image: np.ndarray, pixels: list[tuple[int, int]], color: tuple, radius: int) -> None:
    for i, (r, c) in enumerate(pixels):
        cv2.circle(image, (c, r), radius, color, thickness=-1)
        cv2.putText(image, str(i + 1), (c + radius, r - radius), cv2.FONT_HERSHEY_SIMPLEX, 0.3, color, 1)


def draw_egocentric(
    semantic: np.ndarray,
    agent_pose: Optional[np.ndarray] = None,
    predicted_waypoints: Optional[np.ndarray] = None,
    gt_waypoints: Optional[np.ndarray] = None,
    geometry: MapGeometry = DEFAULT_MAP,
) -> np.ndarray:
    """An egocentric semantic map (S, S) ids or (C, S, S) probabilities with the agent at the centre (facing
    up) and world waypoints (k, 3) drawn at the agent's world pose [x, z, yaw]."""
    image = np.ascontiguousarray(colorize_semantic_map(semantic))
    radius = max(2, geometry.size // 96)
    if agent_pose is not None:
        for waypoints, color in (
            (gt_waypoints, GT_WAYPOINT_COLOR),
            (predicted_waypoints, PREDICTED_WAYPOINT_COLOR),
        ):
            if waypoints is not None:
                _draw_markers(image, _egocentric_pixels(waypoints, agent_pose, geometry), color, radius)
    c = geometry.center
    maps.draw_agent(image, (c, c), _HABITAT_SPRITE_OFFSET, agent_radius_px=max(3, geometry.size // 40))
    return image


def draw_episode(
    scene_map: SceneMap,
    agent_path: Optional[np.ndarray] = None,
    reference_path: Optional[np.ndarray] = None,
    agent_pose: Optional[np.ndarray] = None,
    layer: str = "semantic",
    egocentric_semantic: Optional[np.ndarray] = None,
    predicted_waypoints: Optional[np.ndarray] = None,
    gt_waypoints: Optional[np.ndarray] = None,
    geometry: MapGeometry = DEFAULT_MAP,
    goal: Optional[np.ndarray] = None,
    success_radius_m: float = 0.0,
    thickness: Optional[int] = None,
) -> np.ndarray:
    """Top-down picture of an episode (RGB uint8).

    scene_map: the scene's :class:`~habitat_extensions.task.gt_maps.SceneMap`; agent_path / reference_path:
    world points (n, 3); agent_pose: world [x, z, yaw] (drawn with habitat's agent marker); layer: "semantic"
    or "occupancy"; goal: world (3,), drawn as a dot with its success circle of ``success_radius_m``. With
    ``egocentric_semantic`` ((S, S) ids or (C, S, S) probabilities) a second panel shows it with the predicted /
    ground-truth world waypoints (k, 3), scaled to the top-down view's height. thickness: of the lines in map
    cells (default 10 cm; thicker for a picture that is shrunk afterwards).
    """
    grid = scene_map.layer(layer)
    image = np.ascontiguousarray(
        colorize_semantic_map(grid) if layer == "semantic" else colorize_occupancy(grid)
    )
    thickness = thickness or max(1, round(0.05 / scene_map.cell_size * 2))
    if goal is not None:
        (r, c) = _to_pixels(scene_map, goal)[0]
        if success_radius_m > 0:
            radius = round(success_radius_m / scene_map.cell_size)
            cv2.circle(image, (c, r), radius, GOAL_COLOR, thickness=thickness, lineType=cv2.LINE_AA)
        cv2.circle(image, (c, r), 2 * thickness, GOAL_COLOR, thickness=-1)
    if reference_path is not None and len(reference_path) > 1:
        maps.draw_path(image, _to_pixels(scene_map, reference_path), REFERENCE_PATH_COLOR, thickness)
    if agent_path is not None and len(agent_path) > 1:
        maps.draw_path(image, _to_pixels(scene_map, agent_path), AGENT_PATH_COLOR, thickness)
    if gt_waypoints is not None:
        _draw_markers(image, _to_pixels(scene_map, gt_waypoints), GT_WAYPOINT_COLOR, 2 * thickness)
    if predicted_waypoints is not None:
        _draw_markers(
            image, _to_pixels(scene_map, predicted_waypoints), PREDICTED_WAYPOINT_COLOR, 2 * thickness
        )
    if agent_pose is not None:
        (r, c) = _to_pixels(scene_map, np.array([agent_pose[0], 0.0, agent_pose[1]]))[0]
        radius = max(3, round(0.2 / scene_map.cell_size), 2 * thickness)
        maps.draw_agent(image, (r, c), float(agent_pose[2]) + _HABITAT_SPRITE_OFFSET, agent_radius_px=radius)
    if egocentric_semantic is None:
        return image
    panel = draw_egocentric(egocentric_semantic, agent_pose, predicted_waypoints, gt_waypoints, geometry)
    height = image.shape[0]
    panel = cv2.resize(
        panel, (max(1, round(panel.shape[1] * height / panel.shape[0])), height), cv2.INTER_NEAREST
    )
    gap = np.full((height, 4, 3), 255, dtype=np.uint8)
    return np.concatenate([image, gap, panel], axis=1)


__all__ = [
    "GOAL_COLOR",
    "OCCUPANCY_COLORS",
    "colorize_occupancy",
    "colorize_semantic_map",
    "draw_egocentric",
    "draw_episode",
]
