"""Training targets for the waypoint predictor: Gaussian heatmaps, visibility, traversal and P^0.

Coordinates: "map" coordinates are continuous (row, col) on the egocentric map (``MapGeometry.local_to_cell``;
cell centres at integer + 0.5); "heatmap" coordinates are the same divided by ``heatmap_downsample``.
"""

from __future__ import annotations

import numpy as np
import torch

from habitat_extensions.conventions import DEFAULT_MAP, HEATMAP_SIGMA_CELLS, MapGeometry
from habitat_extensions.task.waypoints import sample_path_waypoints, waypoint_arc_lengths

__all__ = [
    "gaussian_heatmaps",
    "local_to_heatmap_coords",
    "sample_path_waypoints",
    "start_heatmap",
    "waypoint_targets",
    "waypoint_traversed",
    "waypoint_visibility",
]


def gaussian_heatmaps(
    centers_rc: torch.Tensor, size: int, sigma: float = HEATMAP_SIGMA_CELLS
) -> torch.Tensor:
    """exp(-d^2 / (2 sigma^2)) evaluated at the cell centres, peak 1 at the (continuous) centre.

    Shapes: centers_rc (..., 2) heatmap (row, col) -> (..., size, size).
    """
    centers_rc = torch.as_tensor(centers_rc, dtype=torch.float32)
    cell_centres = torch.arange(size, dtype=torch.float32, device=centers_rc.device) + 0.5
    d_row = cell_centres[:, None] - centers_rc[..., 0, None, None]
    d_col = cell_centres[None, :] - centers_rc[..., 1, None, None]
    return torch.exp(-(d_row**2 + d_col**2) / (2.0 * sigma**2))


def local_to_heatmap_coords(points_local_xz: np.ndarray, geometry: MapGeometry = DEFAULT_MAP) -> torch.Tensor:
    """Agent-local (x right, z backward) metres (..., 2) -> continuous heatmap (row, col) (..., 2)."""
    points = np.asarray(points_local_xz, dtype=np.float64)
    row, col = geometry.local_to_cell(points[..., 0], points[..., 1])
    return torch.as_tensor(np.stack([row, col], axis=-1) / geometry.heatmap_downsample, dtype=torch.float32)


def waypoint_visibility(centers_rc: torch.Tensor, size: int) -> torch.Tensor:
    """b_i: 1.0 where the heatmap (row, col) (..., 2) lies inside the size x size grid, else 0.0. -> (...)."""
    inside = (centers_rc >= 0) & (centers_rc < size)
    return inside.all(dim=-1).float()


def waypoint_traversed(path_xyz: np.ndarray, k: int, progress_m: float) -> torch.Tensor:
    """xi_i: 1.0 for the waypoints at or behind ``progress_m`` metres along the reference path. -> (k,)."""
    return torch.as_tensor(waypoint_arc_lengths(path_xyz, k) <= progress_m, dtype=torch.float32)


def waypoint_targets(
    waypoints_local_xz: np.ndarray, geometry: MapGeometry = DEFAULT_MAP, sigma: float = HEATMAP_SIGMA_CELLS
) -> dict[str, torch.Tensor]:
    """Targets for k waypoints given in the agent's local frame (k, 2) metres (from sample_path_waypoints
    followed by ``conventions.world_to_local``): {"waypoint_heatmaps": (k, u, v), "waypoint_visible": (k,)}.

    Waypoints outside the map keep their (truncated) Gaussian tail; ``waypoint_visible`` masks them in the
    loss.
    """
    centers = local_to_heatmap_coords(waypoints_local_xz, geometry)
    size = geometry.heatmap_size
    return {
        "waypoint_heatmaps": gaussian_heatmaps(centers, size, sigma),
        "waypoint_visible": waypoint_visibility(centers, size),
    }


def start_heatmap(
    start_local_xz: np.ndarray, geometry: MapGeometry = DEFAULT_MAP, sigma: float = HEATMAP_SIGMA_CELLS
) -> torch.Tensor:
    """P^0: a Gaussian at the episode start, given in the current agent's local frame (2,) metres.

    Shapes: (2,) -> (1, u, v).
    """
    centers = local_to_heatmap_coords(np.asarray(start_local_xz)[None], geometry)
    return gaussian_heatmaps(centers, geometry.heatmap_size, sigma)
