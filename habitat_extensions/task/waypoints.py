"""Waypoints sampled along a reference path: shared by the CM2 training targets and a Habitat measure.

A path of k waypoints starts at the path's first point, ends at its last and is evenly spaced by arc length
(3D polyline length, the same length habitat's geodesic distance measures). No torch here on purpose.
"""

from __future__ import annotations

import numpy as np


def path_arc_lengths(path_xyz: np.ndarray) -> np.ndarray:
    """Cumulative arc length (n,) of a polyline (n, 3); the first entry is 0."""
    path = np.asarray(path_xyz, dtype=np.float64)
    if path.ndim != 2 or path.shape[0] < 1:
        raise ValueError(f"path must have shape (n, D) with n >= 1, got {path.shape}")
    segment_lengths = np.linalg.norm(np.diff(path, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(segment_lengths)])


def waypoint_arc_lengths(path_xyz: np.ndarray, k: int) -> np.ndarray:
    """Arc length (k,) at which each of the k evenly spaced waypoints sits: 0, L/(k-1), ..., L."""
    if k < 2:
        raise ValueError(f"k must be >= 2 (first waypoint = start, last = goal), got {k}")
    return np.linspace(0.0, path_arc_lengths(path_xyz)[-1], k)


def sample_path_waypoints(path_xyz: np.ndarray, k: int) -> np.ndarray:
    """k points (k, 3) on the polyline ``path_xyz`` (n, 3), evenly spaced by arc length.

    The first is the path's start and the last its goal; a path of one point (or zero length) gives k copies.
    """
    path = np.asarray(path_xyz, dtype=np.float64)
    cumulative = path_arc_lengths(path)
    targets = waypoint_arc_lengths(path, k)
    # Interpolate every coordinate as a function of arc length; zero-length segments are dropped first so
    # that the arc-length abscissa is strictly increasing (np.interp needs it sorted, without duplicates).
    keep = np.concatenate([[True], np.diff(cumulative) > 0.0])
    cumulative, path = cumulative[keep], path[keep]
    if len(cumulative) == 1:
        return np.repeat(path[:1], k, axis=0)
    return np.stack([np.interp(targets, cumulative, path[:, axis]) for axis in range(path.shape[1])], axis=1)
