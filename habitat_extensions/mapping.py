"""Ground projection of depth (and per-pixel labels) to egocentric grids, and a per-episode global map.

Everything here is torch, batched over environments (leading dim B), on whatever device the inputs live on.

Frames (the one place that defines the pose convention used by the maps and the ``relative_pose`` sensor):

- **camera frame**: habitat's; x right, y up, z backward (the camera looks along -z).
- **agent frame**: habitat's agent body frame; x right, y up (0 = the floor the agent stands on), z backward.
  The camera sits at ``position`` and is rotated by ``orientation`` (sensor config) in this frame.
- **pose** ``(x, z, yaw)``: an agent's position on the ground plane and its rotation about +y (radians,
  counter-clockwise seen from above, :func:`habitat_extensions.conventions.yaw_from_quaternion_coeffs`).
  World poses come from the simulator; *episode poses* are relative to the episode start pose: ``(x, z)`` =
  the agent's position in the start pose's local frame (x right of the start heading, z behind it) and
  ``yaw`` = world yaw - start yaw, wrapped to (-pi, pi]. :func:`relative_pose` converts one to the other.
- **egocentric map**: :class:`~habitat_extensions.conventions.MapGeometry`; a point at agent-local (x, z)
  falls in row ``S/2 + z / cell``, col ``S/2 + x / cell`` (agent at the centre, facing up).
- **global map**: a ``G x G`` grid in the episode frame with the same rule, i.e. the egocentric map of the
  agent at its start pose, enlarged.

Ground projection follows MapNet (Henriques & Vedaldi, 2018): unproject every depth pixel with the pinhole
intrinsics, bin the 3-D points into grid cells and keep per-cell point counts (with the default thresholds
of one point, only the per-cell highest point class, a cheaper uint8 max-scatter). A cell with at least
``min_obstacle_points`` points in the obstacle height band is *occupied*, else one with at least
``min_floor_points`` points in the floor band is *free*, else *void*. No free-space ray filling: like CM2's
o_t, only cells where the floor itself is seen are free (ray filling would mark space under tables and
behind thin obstacles as free and costs a ray walk per pixel).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Optional, Union

import numpy as np
import torch
import torch.nn.functional as F

from habitat_extensions.conventions import (
    DEFAULT_MAP,
    MAX_CLIMB_M,
    NUM_OCCUPANCY_CLASSES,
    MapGeometry,
    Occupancy,
    local_to_world,
    quaternion_to_coeffs,
    sensor_rotation_matrix,
    world_to_local,
    yaw_from_quaternion_coeffs,
)
from habitat_extensions.utils import config_get

Device = Union[str, torch.device, None]


# ----------------------------------------------------------------------------------------------------------
# Poses
# ----------------------------------------------------------------------------------------------------------
def wrap_angle(angle: float) -> float:
    """An angle wrapped to (-pi, pi]."""
    return math.atan2(math.sin(angle), math.cos(angle))


def pose_from_position_rotation(position: Sequence[float], rotation: Any) -> np.ndarray:
    """World pose (3,) ``[x, z, yaw]`` of an agent at ``position`` (x, y, z) with ``rotation`` (see above)."""
    return np.array(
        [float(position[0]), float(position[2]), yaw_from_quaternion_coeffs(quaternion_to_coeffs(rotation))],
        dtype=np.float64,
    )


def relative_pose(pose: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """World pose(s) (..., 3) -> pose(s) in the frame of the world pose ``origin`` (3,) (episode poses)."""
    pose = np.asarray(pose, dtype=np.float64)
    xz = world_to_local(pose[..., :2], origin[:2], float(origin[2]))
    yaw = np.arctan2(np.sin(pose[..., 2] - origin[2]), np.cos(pose[..., 2] - origin[2]))
    return np.concatenate([xz, yaw[..., None]], axis=-1)


def compose_pose(origin: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Inverse of :func:`relative_pose`: episode pose(s) (..., 3) -> world pose(s), given the world ``origin``."""
    pose = np.asarray(pose, dtype=np.float64)
    xz = local_to_world(pose[..., :2], origin[:2], float(origin[2]))
    yaw = np.arctan2(np.sin(pose[..., 2] + origin[2]), np.cos(pose[..., 2] + origin[2]))
    return np.concatenate([xz, yaw[..., None]], axis=-1)


# ----------------------------------------------------------------------------------------------------------
# Camera
# ----------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraIntrinsics:
    """A pinhole depth camera as habitat configures it (square pixels, principal point at the image centre).

    ``position`` (x, y, z metres) and ``orientation`` (Euler x/pitch, y/yaw, z/roll radians) place the camera in
    the agent frame. Depth is z-depth; with ``normalize_depth`` observations are (d - min) / (max - min).
    """

    width: int
    height: int
    hfov_deg: float = 90.0
    position: tuple[float, float, float] = (0.0, 1.25, 0.0)
    orientation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    min_depth: float = 0.0
    max_depth: float = 10.0
    normalize_depth: bool = True

    @classmethod
    def from_sensor_config(cls, config: Any) -> CameraIntrinsics:
        """From a habitat depth sensor config (``habitat.simulator.agents.<a>.sim_sensors.depth_sensor``)."""

        def get(key: str, default: Any) -> Any:
            return config_get(config, key, default)

        return cls(
            width=int(get("width", 640)),
            height=int(get("height", 480)),
            hfov_deg=float(get("hfov", 90.0)),
            position=tuple(float(v) for v in get("position", (0.0, 1.25, 0.0))),
            orientation=tuple(float(v) for v in get("orientation", (0.0, 0.0, 0.0))),
            min_depth=float(get("min_depth", 0.0)),
            max_depth=float(get("max_depth", 10.0)),
            normalize_depth=bool(get("normalize_depth", True)),
        )

    @property
    def focal(self) -> float:
        """Focal length in pixels (fx = fy)."""
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    def agent_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel rays (H*W, 3) in the agent frame scaled to unit z-depth, and the camera origin (3,).

        The agent-frame point of a pixel with z-depth d is ``origin + d * ray``. Pixel centres are at +0.5.
        """
        f = self.focal
        u = (np.arange(self.width) + 0.5 - self.width / 2.0) / f
        v = (np.arange(self.height) + 0.5 - self.height / 2.0) / f
        uu, vv = np.meshgrid(u, v)  # (H, W): image rows go down, camera y goes up
        rays_cam = np.stack([uu, -vv, -np.ones_like(uu)], axis=-1).reshape(-1, 3)
        rotation = sensor_rotation_matrix(self.orientation)
        return rays_cam @ rotation.T, np.asarray(self.position, dtype=np.float64)

    def metric_depth(self, depth: torch.Tensor) -> torch.Tensor:
        """Depth observations -> metres (un-normalises when ``normalize_depth``)."""
        if self.normalize_depth:
            return self.min_depth + depth * (self.max_depth - self.min_depth)
        return depth


@dataclass(frozen=True)
class HeightBands:
    """Height bands (metres above the floor the agent stands on) that classify projected points.

    free: ``floor_min <= y < obstacle_min``; occupied: ``obstacle_min <= y < obstacle_max``; other points
    (holes, stairs down, ceilings, things above the agent's head) are ignored. ``obstacle_min`` is
    :data:`~habitat_extensions.conventions.MAX_CLIMB_M` (0.2 m, habitat's agent ``max_climb``: lower things do
    not block the agent, the embedded navigation grid uses the same value); ``obstacle_max`` = 1.5 m is
    habitat's default agent height.
    """

    floor_min: float = -0.25
    obstacle_min: float = MAX_CLIMB_M
    obstacle_max: float = 1.5


# Point codes: a cell's o_t class is the max code of its points (obstacle beats floor beats nothing).
POINT_IGNORED, POINT_FLOOR, POINT_OBSTACLE = 0, 1, 2


class ProjectedPoints(NamedTuple):
    """Depth pixels binned into the egocentric grid (N = H * W, row-major pixel order).

    cell: (B, N) int64 flat indices into per-env padded (S+2)^2 grids (env offset included; the one-cell
    border collects the points outside the map); code: (B, N) uint8 POINT_FLOOR / POINT_OBSTACLE /
    POINT_IGNORED (invalid depth, outside the height bands). Reused for labels of the same frame.
    """

    cell: torch.Tensor
    code: torch.Tensor


class OccupancyProjection:
    """An occupancy grid: ``ids`` (B, S, S) uint8 Occupancy ids and ``probs`` (B, 3, S, S) float32 class
    probabilities [void, occupied, free] (one-hot for a single frame's o_t), computed on first access."""

    def __init__(self, ids: torch.Tensor, probs: Optional[torch.Tensor] = None) -> None:
        self.ids = ids
        self._probs = probs

    @property
    def probs(self) -> torch.Tensor:
        if self._probs is None:
            self._probs = occupancy_one_hot(self.ids)
        return self._probs


class _CropOccupancy(OccupancyProjection):
    """A global-map crop: probs from the sampled observed fraction and log-odds."""

    def __init__(self, ids: torch.Tensor, observed: torch.Tensor, logodds: torch.Tensor) -> None:
        super().__init__(ids)
        self.observed, self.logodds = observed, logodds

    @property
    def probs(self) -> torch.Tensor:
        if self._probs is None:
            p = torch.sigmoid(self.logodds)
            self._probs = torch.stack(
                [1.0 - self.observed, self.observed * p, self.observed * (1.0 - p)], dim=1
            )
        return self._probs


class SemanticProjection(NamedTuple):
    """Projected labels: probs (B, C, S, S) per-cell mean class probabilities (class 0 = void where no point
    fell); ids (B, S, S) uint8 per-cell class; counts (B, S, S) float number of points per cell."""

    probs: torch.Tensor
    ids: torch.Tensor
    counts: torch.Tensor


def _max_code_grid(index: torch.Tensor, code: torch.Tensor, size: int) -> torch.Tensor:
    """Per-cell max point code (B, size, size) uint8 from padded indices (B, N) and point codes (B, N)."""
    batch, padded = index.shape[0], size + 2
    grid = torch.zeros(batch * padded * padded, dtype=torch.uint8, device=index.device)
    grid.scatter_reduce_(0, index.flatten(), code.flatten(), "amax")
    return grid.view(batch, padded, padded)[:, 1:-1, 1:-1]


def _counted_code_grid(
    index: torch.Tensor, code: torch.Tensor, size: int, min_floor_points: int, min_obstacle_points: int
) -> torch.Tensor:
    """Like :func:`_max_code_grid` but a class needs ``min_*_points`` points in the cell (per-cell counts)."""
    batch, cells = index.shape[0], (size + 2) ** 2
    # Floor points count in plane 0, obstacle points in plane 1, ignored points in a dump bin.
    offset = (code.long() - 1) * (batch * cells)
    flat = torch.where(code > 0, index + offset, 2 * batch * cells).flatten()
    counts = torch.bincount(flat, minlength=2 * batch * cells + 1)[:-1].view(2, batch, size + 2, size + 2)
    counts = counts[:, :, 1:-1, 1:-1]
    grid = torch.zeros(counts.shape[1:], dtype=torch.uint8, device=index.device)
    grid[counts[0] >= min_floor_points] = POINT_FLOOR
    grid[counts[1] >= min_obstacle_points] = POINT_OBSTACLE
    return grid


def occupancy_ids_from_codes(codes: torch.Tensor) -> torch.Tensor:
    """Point codes (ignored 0, floor 1, obstacle 2) -> Occupancy ids (void 0, free 2, occupied 1), uint8."""
    return torch.where(codes > 0, 3 - codes, 0).to(torch.uint8)


_CPU_CHUNK_PIXELS = 1 << 16


class GroundProjector:
    """Depth (B, 1, H, W) -> agent-frame points -> egocentric grids. One per camera configuration and device.

    >>> projector = GroundProjector(CameraIntrinsics.from_sensor_config(depth_cfg))
    >>> points = projector.points(depth)                 # binned once per frame
    >>> o_t = projector.occupancy_from_points(points)    # ids (B, S, S), probs (B, 3, S, S)
    >>> sem = projector.project_labels(labels, 27, points)
    """

    def __init__(
        self,
        camera: CameraIntrinsics,
        geometry: MapGeometry = DEFAULT_MAP,
        bands: HeightBands = HeightBands(),
        min_floor_points: int = 1,
        min_obstacle_points: int = 1,
        device: Device = None,
    ) -> None:
        self.camera = camera
        self.geometry = geometry
        self.bands = bands
        self.min_floor_points = int(min_floor_points)
        self.min_obstacle_points = int(min_obstacle_points)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        rays, origin = camera.agent_rays()
        s, inv = geometry.size, 1.0 / geometry.cell_size
        f32 = {"dtype": torch.float32, "device": self.device}
        # Per-pixel factors (N,) so that each quantity is one fused multiply-add of the metric depth:
        # padded grid col = depth * ray_x / cell + (origin_x / cell + S/2 + 1), likewise row from z; height y.
        self._rays = torch.as_tensor(rays.T.copy(), **f32)  # (3, N): agent-frame ray per unit z-depth
        self._origin = torch.as_tensor(origin, **f32)
        self._col_gain, self._row_gain, self._y_gain = self._rays[0] * inv, self._rays[2] * inv, self._rays[1]
        self._col_bias = torch.tensor(origin[0] * inv + s / 2.0 + 1.0, **f32)
        self._row_bias = torch.tensor(origin[2] * inv + s / 2.0 + 1.0, **f32)
        self._y_bias = torch.tensor(origin[1], **f32)

    def to(self, device: Device) -> GroundProjector:
        return GroundProjector(
            self.camera, self.geometry, self.bands, self.min_floor_points, self.min_obstacle_points, device
        )

    def _metres(self, depth: torch.Tensor) -> torch.Tensor:
        if depth.dim() == 3:
            depth = depth.unsqueeze(1)
        if depth.dim() != 4 or depth.shape[1] != 1:
            raise ValueError(f"depth must be (B, 1, H, W), got {tuple(depth.shape)}")
        if tuple(depth.shape[2:]) != (self.camera.height, self.camera.width):
            raise ValueError(
                f"depth is {tuple(depth.shape[2:])} but the camera is {(self.camera.height, self.camera.width)}"
            )
        metres = self.camera.metric_depth(depth.to(device=self.device, dtype=torch.float32).flatten(1))
        # NaN/inf would poison the cell indices; 0 is "no hit" and is ignored. Checked first: rare and cheap.
        if not bool(torch.isfinite(metres).all()):
            metres = torch.nan_to_num(metres, nan=0.0, posinf=0.0, neginf=0.0)
        return metres

    def point_cloud(self, depth: torch.Tensor) -> torch.Tensor:
        """Depth (B, 1, H, W) -> agent-frame points (B, N, 3) (x right, y up from the floor, z backward)."""
        return self._origin + self._metres(depth).unsqueeze(-1) * self._rays.T

    def points(self, depth: torch.Tensor) -> ProjectedPoints:
        """Depth observations (B, 1, H, W) (normalised or metres, per the camera) -> :class:`ProjectedPoints`.

        Pixels at or below ``min_depth`` (habitat-sim's "no hit" is 0) or at ``max_depth`` (clipped far
        readings) are ignored, as are points outside the height bands.
        """
        metres = self._metres(depth)
        s = self.geometry.size
        col = torch.addcmul(self._col_bias, metres, self._col_gain).clamp_(0.0, s + 1.0).long()
        row = torch.addcmul(self._row_bias, metres, self._row_gain).clamp_(0.0, s + 1.0).long()
        env = torch.arange(metres.shape[0], device=self.device).unsqueeze(1) * ((s + 2) * (s + 2))
        cell = row.mul_(s + 2).add_(col).add_(env)
        y = torch.addcmul(self._y_bias, metres, self._y_gain)
        b = self.bands
        keep = (metres > max(self.camera.min_depth, 1e-3)) & (metres < self.camera.max_depth * (1 - 1e-4))
        keep &= (y >= b.floor_min) & (y < b.obstacle_max)
        code = (y >= b.obstacle_min).to(torch.uint8).add_(1).mul_(keep)
        return ProjectedPoints(cell, code)

    def occupancy_from_points(self, points: ProjectedPoints) -> OccupancyProjection:
        """Bin :class:`ProjectedPoints` into the egocentric grid: o_t (ids and one-hot)."""
        s = self.geometry.size
        if self.min_floor_points <= 1 and self.min_obstacle_points <= 1:
            codes = _max_code_grid(points.cell, points.code, s)
        else:
            codes = _counted_code_grid(
                points.cell, points.code, s, self.min_floor_points, self.min_obstacle_points
            )
        return OccupancyProjection(occupancy_ids_from_codes(codes))

    def project_occupancy(self, depth: torch.Tensor) -> OccupancyProjection:
        """Depth (B, 1, H, W) -> o_t of this frame (:class:`OccupancyProjection`).

        On the CPU environments are projected in chunks of ~64k pixels: the per-pixel temporaries then stay
        in the cache (25% faster for 8 x 256^2 than one pass over the batch).
        """
        batch = depth.shape[0]
        chunk = batch if self.device.type != "cpu" else max(1, _CPU_CHUNK_PIXELS // self._rays.shape[1])
        if chunk >= batch:
            return self.occupancy_from_points(self.points(depth))
        s = self.geometry.size
        ids = torch.empty(batch, s, s, dtype=torch.uint8, device=self.device)
        for start in range(0, batch, chunk):
            ids[start : start + chunk] = self.occupancy_from_points(
                self.points(depth[start : start + chunk])
            ).ids
        return OccupancyProjection(ids)

    def project_labels(
        self,
        labels: torch.Tensor,
        num_classes: int,
        points: ProjectedPoints,
        free_class: Optional[int] = None,
    ) -> SemanticProjection:
        """Carry per-pixel labels of the frame whose depth gave ``points`` to the egocentric grid.

        labels: (B, H, W) integer class ids (0 = void, ignored) or (B, C, H, W) float class probabilities (a
        segmentation net's softmax). Only points inside the height bands are used (no ceilings).
        probs: per-cell histogram / mean probability, normalised; ids: the most frequent class, where any
        class other than ``free_class`` (the floor class, e.g. CM2's free-space) beats ``free_class`` --
        the top-down view shows objects over the floor, as the ground-truth maps do.
        """
        s, batch = self.geometry.size, points.cell.shape[0]
        cells = (s + 2) ** 2
        index = points.cell - torch.arange(batch, device=self.device).unsqueeze(1) * cells
        use = points.code > 0
        if not labels.is_floating_point():
            ids = labels.reshape(batch, -1).to(device=self.device, dtype=torch.long)
            if ids.numel() and (ids.min() < 0 or ids.max() >= num_classes):
                raise ValueError(f"label ids must be in [0, {num_classes}), got [{ids.min()}, {ids.max()}]")
            hist = torch.zeros(batch, num_classes * cells, device=self.device)
            hist.scatter_add_(1, ids * cells + index, (use & (ids > 0)).float())
        else:
            if labels.dim() != 4 or labels.shape[1] != num_classes:
                raise ValueError(
                    f"label probabilities must be (B, {num_classes}, H, W), got {tuple(labels.shape)}"
                )
            probs_px = labels.reshape(batch, num_classes, -1).to(device=self.device, dtype=torch.float32)
            hist = torch.zeros(batch, num_classes, cells, device=self.device)
            hist.scatter_add_(2, index.unsqueeze(1).expand(-1, num_classes, -1), probs_px * use.unsqueeze(1))
        hist = hist.view(batch, num_classes, s + 2, s + 2)[:, :, 1:-1, 1:-1]
        return _histogram_to_semantics(hist, free_class)


def _histogram_to_semantics(hist: torch.Tensor, free_class: Optional[int]) -> SemanticProjection:
    """Per-cell class mass (B, C, S, S) -> :class:`SemanticProjection` (void where the mass is 0)."""
    counts = hist.sum(1)
    seen = counts > 1e-6
    probs = hist / counts.clamp(min=1e-12).unsqueeze(1)
    probs[:, 0] = torch.where(seen, probs[:, 0], torch.ones_like(counts))
    ranked = hist.clone()
    ranked[:, 0] = -1.0  # void never wins where something was seen
    if free_class is not None:
        # The floor class only wins where nothing else was seen.
        others = ranked.clone()
        others[:, free_class] = -1.0
        has_other = others.amax(1) > 1e-6
        ranked[:, free_class] = torch.where(has_other, torch.full_like(counts, -0.5), ranked[:, free_class])
    ids = torch.where(seen, ranked.argmax(1), torch.zeros_like(counts, dtype=torch.long)).to(torch.uint8)
    return SemanticProjection(probs, ids, counts)


def occupancy_one_hot(ids: torch.Tensor) -> torch.Tensor:
    """Occupancy ids (B, S, S) -> one-hot float (B, 3, S, S)."""
    return torch.stack([ids == k for k in range(NUM_OCCUPANCY_CLASSES)], dim=1).float()


def _affine_grid(theta: torch.Tensor, size: int) -> torch.Tensor:
    """``F.affine_grid(theta, [B, 1, size, size], align_corners=False)`` by broadcasting (no bmm): 3x faster
    on the CPU for these sizes."""
    base = (torch.arange(size, device=theta.device, dtype=theta.dtype) * 2 + 1) / size - 1  # pixel centres
    grid = torch.empty(theta.shape[0], size, size, 2, device=theta.device, dtype=theta.dtype)
    for k in range(2):
        along_x = theta[:, k, 0:1] * base + theta[:, k, 2:3]  # (B, size) over columns
        along_y = theta[:, k, 1:2] * base  # (B, size) over rows
        torch.add(along_x[:, None, :], along_y[:, :, None], out=grid[..., k])
    return grid


# ----------------------------------------------------------------------------------------------------------
# Global map
# ----------------------------------------------------------------------------------------------------------
def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


class GlobalMap:
    """Per-episode maps of B environments in their episode frames, registered by episode poses (B, 3).

    Occupancy: Bayesian log-odds per cell; every frame adds ``logit(p_hit)`` where its egocentric o_t is
    occupied and ``logit(p_miss)`` where it is free, clamped to +-``clamp``; cells never observed stay void.
    Semantics (``num_classes > 0``): per-cell sums of egocentric class probabilities, whose normalisation is
    the mean class distribution. Memory: 4 * B * G^2 * (2 + num_classes) bytes (G = 768, B = 8: 38 MB for
    occupancy, +510 MB with 27 classes).

    Maps are anchored at the episode start: the agent starts at the centre cell facing up. A frame is
    registered by inverse-warping its egocentric grid (nearest neighbour, ``grid_sample``) onto a window of
    the global map around the agent that holds the egocentric square at any yaw; cells outside the global
    map are dropped. Cost O(window^2) per frame whatever the global size.
    """

    def __init__(
        self,
        num_envs: int,
        size: int = 768,
        cell_size: float = DEFAULT_MAP.cell_size,
        p_hit: float = 0.7,
        p_miss: float = 0.4,
        clamp: float = 10.0,
        num_classes: int = 0,
        egocentric: MapGeometry = DEFAULT_MAP,
        device: Device = None,
    ) -> None:
        if egocentric.cell_size != cell_size:
            raise ValueError("the egocentric and global maps must share the cell size")
        self.num_envs, self.size, self.cell_size = int(num_envs), int(size), float(cell_size)
        self.egocentric = egocentric
        self.l_hit, self.l_miss, self.clamp = _logit(p_hit), _logit(p_miss), float(clamp)
        self.num_classes = int(num_classes)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        # Channel 0: observed (0/1), channel 1: occupancy log-odds -- one tensor, so a crop is one grid_sample.
        self.occupancy = torch.zeros(self.num_envs, 2, self.size, self.size, device=self.device)
        self.semantics = (
            torch.zeros(self.num_envs, self.num_classes, self.size, self.size, device=self.device)
            if self.num_classes
            else None
        )
        # Occupancy id -> [observed, log-odds increment] of a frame.
        # A quadratic through (0, 0), (OCCUPIED, l_hit), (FREE, l_miss): cheaper than a table gather.
        o, f = float(Occupancy.OCCUPIED), float(Occupancy.FREE)
        self._quad_b = (self.l_miss / f - self.l_hit / o) / (f - o)
        self._quad_a = self.l_hit / o - self._quad_b * o
        # The egocentric square rotated by any yaw fits in a window of its diagonal (+2 cells for flooring).
        self.window = math.ceil(egocentric.extent_m * math.sqrt(2.0) / self.cell_size) + 2

    def reset(self, env_ids: Optional[Sequence[int]] = None) -> None:
        """Clear the maps of ``env_ids`` (all when None), e.g. at the start of their next episode."""
        index = slice(None) if env_ids is None else torch.as_tensor(list(env_ids), dtype=torch.long)
        self.occupancy[index] = 0.0
        if self.semantics is not None:
            self.semantics[index] = 0.0

    def _window_warp(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sampling grid (B, W, W, 2) of the egocentric map for every cell of a window of the global map, and
        the windows' top-left global cells (B, 2) (row, col).

        A window cell at global (row, col) lies at episode-frame (x, z) = ((col - G/2) cell, (row - G/2) cell);
        conventions.world_to_local with the agent pose gives agent-local (lx, lz), which is egocentric
        normalised u = 2 lx / (S cell), v = 2 lz / (S cell): an affine map of the window's own normalised
        coordinates (a, b) = theta @ (a, b, 1).
        """
        g, w, cell = self.size, self.window, self.cell_size
        s_ego = self.egocentric.size
        inv = 1.0 / cell
        agent_col = torch.floor(pose[:, 0] * inv + g / 2.0).long()
        agent_row = torch.floor(pose[:, 1] * inv + g / 2.0).long()
        origin = torch.stack([agent_row, agent_col], dim=1) - w // 2  # (B, 2)
        # Episode-frame centre of each window minus the agent position.
        dx = (origin[:, 1].float() + w / 2.0 - g / 2.0) * cell - pose[:, 0]
        dz = (origin[:, 0].float() + w / 2.0 - g / 2.0) * cell - pose[:, 1]
        c, s = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
        ratio, scale = w / s_ego, 2.0 / (s_ego * cell)
        theta = torch.stack(
            [
                torch.stack([ratio * c, -ratio * s, scale * (dx * c - dz * s)], dim=1),
                torch.stack([ratio * s, ratio * c, scale * (dx * s + dz * c)], dim=1),
            ],
            dim=1,
        )
        return _affine_grid(theta, w), origin

    def _add_windows(
        self, target: torch.Tensor, delta: torch.Tensor, origin: torch.Tensor, occupancy: bool = False
    ) -> None:
        """target[b, :, r0:r0+W, c0:c0+W] += delta[b] with the window clipped at the map border.

        With ``occupancy`` the touched cells are then clamped (observed <= 1, |log-odds| <= clamp).
        """
        g, w = self.size, delta.shape[-1]
        for b, (r0, c0) in enumerate(origin.tolist()):
            r1, c1 = max(r0, 0), max(c0, 0)
            r2, c2 = min(r0 + w, g), min(c0 + w, g)
            if r2 <= r1 or c2 <= c1:
                continue
            view = target[b, :, r1:r2, c1:c2]
            view += delta[b, :, r1 - r0 : r2 - r0, c1 - c0 : c2 - c0]
            if occupancy:
                view[0].clamp_(max=1.0)
                view[1].clamp_(-self.clamp, self.clamp)

    def update(
        self,
        occupancy_ids: torch.Tensor,
        pose: torch.Tensor,
        semantic_probs: Optional[torch.Tensor] = None,
    ) -> None:
        """Register one egocentric frame per environment.

        occupancy_ids: (B, S, S) Occupancy ids of o_t (:attr:`OccupancyProjection.ids`; any egocentric
        occupancy grid of this map's egocentric geometry); pose: (B, 3) episode poses [x, z, yaw] (the
        ``relative_pose`` sensor). semantic_probs: optional (B, C, S, S) egocentric class distributions
        (:attr:`SemanticProjection.probs`); cells whose void probability is 1 add nothing.
        """
        pose = torch.as_tensor(pose, dtype=torch.float32, device=self.device).reshape(-1, 3)
        ids = occupancy_ids.to(self.device)
        if ids.shape[-2:] != (self.egocentric.size, self.egocentric.size):
            raise ValueError(f"egocentric grids must be {self.egocentric.size}^2, got {tuple(ids.shape)}")
        grid, origin = self._window_warp(pose)
        # The per-cell increments [observed, log-odds] are made on the (smaller) egocentric grid, then warped.
        w = ids.float()
        increments = torch.empty(w.shape[0], 2, *w.shape[1:], device=self.device)  # (B, 2, S, S)
        torch.gt(w, 0, out=increments[:, 0])
        torch.mul(w, self._quad_b, out=increments[:, 1]).add_(self._quad_a).mul_(w)
        delta = F.grid_sample(increments, grid, mode="nearest", padding_mode="zeros", align_corners=False)
        self._add_windows(self.occupancy, delta, origin, occupancy=True)
        if semantic_probs is not None:
            if self.semantics is None:
                raise ValueError("this GlobalMap was built with num_classes=0")
            probs = semantic_probs.to(device=self.device, dtype=torch.float32)
            seen = (probs[:, :1] < 1.0).float()  # void-only cells (unobserved) carry no evidence
            warped = F.grid_sample(
                probs * seen, grid, mode="nearest", padding_mode="zeros", align_corners=False
            )
            self._add_windows(self.semantics, warped, origin)

    def _crop_grid(self, pose: torch.Tensor, size: int) -> torch.Tensor:
        """Sampling grid (B, size, size, 2) for grid_sample: egocentric cells of ``size`` at the poses.

        With align_corners=False an output pixel centre u in [-1, 1] is agent-local x = u * size/2 * cell;
        local_to_world to the episode frame, then x_norm = 2 x / (G * cell) (likewise z).
        """
        pose = torch.as_tensor(pose, dtype=torch.float32, device=self.device).reshape(-1, 3)
        c, s = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
        ratio = size / self.size
        scale = 2.0 / (self.size * self.cell_size)
        theta = torch.stack(
            [
                torch.stack([ratio * c, ratio * s, scale * pose[:, 0]], dim=1),
                torch.stack([-ratio * s, ratio * c, scale * pose[:, 1]], dim=1),
            ],
            dim=1,
        )
        return _affine_grid(theta, size)

    def egocentric_crop(
        self, pose: torch.Tensor, size: int = DEFAULT_MAP.size, mode: str = "nearest"
    ) -> OccupancyProjection:
        """The occupancy map seen from the episode poses (B, 3), rotated to the agent heading, ``size`` cells.

        probs (B, 3, S, S): [void, occupied, free] = [1 - observed, observed * p, observed * (1 - p)], p the
        posterior occupancy; ids: Occupancy ids (void where unobserved, occupied where p >= 0.5). Outside the
        global map is void. ``mode``: grid_sample's "nearest" (crisp, exact at right angles) or "bilinear".
        """
        sampled = F.grid_sample(
            self.occupancy, self._crop_grid(pose, size), mode=mode, padding_mode="zeros", align_corners=False
        )
        observed, logodds = sampled[:, 0], sampled[:, 1]
        # OCCUPIED (1) where log-odds >= 0, FREE (2) below, VOID (0) where unobserved.
        ids = (logodds < 0).to(torch.uint8).add_(1).mul_(observed >= 0.5)
        return _CropOccupancy(ids, observed, logodds)

    def egocentric_semantic_crop(
        self,
        pose: torch.Tensor,
        size: int = DEFAULT_MAP.size,
        mode: str = "nearest",
        free_class: Optional[int] = None,
    ) -> SemanticProjection:
        """The accumulated semantic map seen from the episode poses (B, 3) (see :meth:`egocentric_crop`)."""
        if self.semantics is None:
            raise ValueError("this GlobalMap was built with num_classes=0")
        sampled = F.grid_sample(
            self.semantics, self._crop_grid(pose, size), mode=mode, padding_mode="zeros", align_corners=False
        )
        return _histogram_to_semantics(sampled, free_class)


__all__ = [
    "POINT_FLOOR",
    "POINT_IGNORED",
    "POINT_OBSTACLE",
    "CameraIntrinsics",
    "GlobalMap",
    "GroundProjector",
    "HeightBands",
    "OccupancyProjection",
    "ProjectedPoints",
    "SemanticProjection",
    "compose_pose",
    "occupancy_ids_from_codes",
    "occupancy_one_hot",
    "pose_from_position_rotation",
    "quaternion_to_coeffs",
    "relative_pose",
    "wrap_angle",
]
