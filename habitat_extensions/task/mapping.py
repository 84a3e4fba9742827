"""Ground projection of depth (and per-pixel labels) to egocentric grids, and a per-episode global map.

Everything here is torch, batched over environments (leading dim B), on whatever device the inputs live on.

Frames (poses ``(x, z, yaw)`` and episode poses are defined in :mod:`habitat_extensions.task.poses`):

- **camera frame**: habitat's; x right, y up, z backward (the camera looks along -z).
- **agent frame**: habitat's agent body frame; x right, y up (0 = the floor the agent stands on), z backward.
  The camera sits at ``position`` and is rotated by ``orientation`` (sensor config) in this frame.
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
behind thin obstacles as free and costs a ray walk per pixel). That is the "plugin" rule; the "authors" rule
(:data:`PROJECTION_RULES`) follows ggeorgak11/CM2's projection instead.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator, Sequence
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
    sensor_rotation_matrix,
)
from habitat_extensions.utils import config_get

Device = Union[str, torch.device, None]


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

    def metric_depth(self, depth: torch.Tensor, out: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Depth observations -> metres (un-normalises when ``normalize_depth``), into ``out`` if given."""
        if self.normalize_depth:
            return torch.mul(depth, self.max_depth - self.min_depth, out=out).add_(self.min_depth)
        return depth if out is None else out.copy_(depth)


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


# The two projection rules of o_t and chi_hat (``GroundProjector`` + ``GlobalMap`` settings):
# - "plugin": the whole depth range, free -0.25 to 0.2 m, obstacle 0.2 to 1.5 m above the floor, a hard class per
#   cell (obstacle beats floor), occupancy accumulated in clamped log-odds, chi_hat the most probable class;
# - "authors": ggeorgak11/CM2's ``datasets/util/map_utils.py`` (see :func:`authors_bands`): points 0.5-3 m of
#   z-depth from the camera and below 1 m above it, occupied above 1 m below it, free below; per-cell point
#   histograms over a uniform prior, o_t accumulated by a per-cell Bayesian product, chi_hat a per-cell
#   histogram of the frame's class labels, uniform 1/C where no point fell.
PROJECTION_RULES = ("plugin", "authors")
# ``est_occ_from_depth`` / ``ground_projection``: 0.5 < z-depth < 3 m, camera-frame y < 1 m; occupied where
# camera-frame y > ``--occupancy_height_thresh`` = -1.0 m (``train_options.py``), free below.
AUTHORS_DEPTH_RANGE_M = (0.5, 3.0)
AUTHORS_ABOVE_CAMERA_M = 1.0
AUTHORS_OCCUPIED_BELOW_CAMERA_M = 1.0
# What their per-cell histograms add to a class with points (and the prior of a class without any).
AUTHORS_HISTOGRAM_EPS = 1e-5


def check_projection_rule(rule: str, setting: str = "projection rule") -> str:
    """``rule`` if it is one of :data:`PROJECTION_RULES`, else a ValueError naming ``setting``."""
    if rule not in PROJECTION_RULES:
        raise ValueError(f"{setting} must be one of {PROJECTION_RULES}, got {rule!r}")
    return rule


def authors_bands(camera: CameraIntrinsics) -> HeightBands:
    """The authors' height thresholds for ``camera``, as heights above the floor: their thresholds are on the
    camera-frame y (relative to the camera: 1.25 m above the floor in their habitat config, so points are kept
    below 2.25 m and occupied above 0.25 m); everything below the occupancy threshold is free, however low."""
    height = float(camera.position[1])
    return HeightBands(
        floor_min=-math.inf,
        obstacle_min=height - AUTHORS_OCCUPIED_BELOW_CAMERA_M,
        obstacle_max=height + AUTHORS_ABOVE_CAMERA_M,
    )


def authors_projector(
    camera: CameraIntrinsics, geometry: MapGeometry = DEFAULT_MAP, device: Device = None
) -> GroundProjector:
    """A :class:`GroundProjector` with the authors' depth range and heights (the "authors" rule)."""
    return GroundProjector(
        camera, geometry, authors_bands(camera), depth_range=AUTHORS_DEPTH_RANGE_M, device=device
    )


def authors_occupancy_evidence(counts: torch.Tensor) -> torch.Tensor:
    """Per-cell point counts (B, 2, S, S) [occupied, free] -> the frame's evidence (B, 2, S, S): the log-ratio of
    each class's histogram value to the void class's, log(g_c / (1/3)).

    The authors' frame grid g (``est_occ_from_depth``) starts at 1/3 in each of [void, occupied, free] and sets a
    class with n > 0 points to n + 1e-5, then normalises; void keeps 1/3. A class without points adds 0."""
    hit = counts > 0
    return torch.where(hit, torch.log((counts + AUTHORS_HISTOGRAM_EPS) * 3.0), torch.zeros_like(counts))


def authors_occupancy_probs(evidence: torch.Tensor) -> torch.Tensor:
    """Accumulated evidence (B, 2, S, S) (sums of :func:`authors_occupancy_evidence`) -> [void, occupied, free]
    probabilities (B, 3, S, S): the normalised product of the frames' grids (uniform where nothing was seen)."""
    zeros = torch.zeros_like(evidence[:, :1])
    return torch.softmax(torch.cat([zeros, evidence], dim=1), dim=1)


def observed_cells(occupancy: torch.Tensor, rule: str) -> torch.Tensor:
    """The cells of o_t (..., 3, S, S) [void, occupied, free] (float, or uint8 x 255 as stored) with evidence,
    (..., S, S) bool: under ``plugin`` those not void, under ``authors`` those off the uniform prior (the three
    probabilities no longer equal, to the stored uint8's resolution)."""
    probs = occupancy.float() / 255.0 if not occupancy.is_floating_point() else occupancy
    if check_projection_rule(rule) == "authors":
        return (probs.amax(-3) - probs.amin(-3)) > 0.5 / 255.0
    return probs[..., 0, :, :] < 0.5


# Point codes: a cell's o_t class is the max code of its points (obstacle beats floor beats nothing).
POINT_IGNORED, POINT_FLOOR, POINT_OBSTACLE = 0, 1, 2


class ProjectedPoints(NamedTuple):
    """Depth pixels binned into the egocentric grid (N = H * W, row-major pixel order).

    cell: (B, N) int64 flat indices into each env's padded (S+2)^2 grid (the one-cell border collects the
    points outside the map); code: (B, N) uint8 POINT_FLOOR / POINT_OBSTACLE / POINT_IGNORED (invalid depth,
    outside the height bands). Reused for labels of the same frame.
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


class SemanticProjection:
    """Projected labels: ids (B, S, S) uint8 per-cell class; counts (B, S, S) float number of points (class
    mass) per cell; probs (B, C, S, S) per-cell mean class probabilities (class 0 = void where no point fell),
    computed on first access (chi_hat needs only the ids)."""

    def __init__(self, hist: torch.Tensor, free_class: Optional[int]) -> None:
        self._hist = hist
        self.counts = hist.sum(1)
        self.ids = _histogram_to_ids(hist, self.counts, free_class)
        self._probs: Optional[torch.Tensor] = None

    def histogram(self) -> torch.Tensor:
        """The per-cell class mass (B, C, S, S)."""
        return self._hist

    @property
    def probs(self) -> torch.Tensor:
        if self._probs is None:
            counts = self.counts
            probs = self.histogram() / counts.clamp(min=1e-12).unsqueeze(1)
            probs[:, 0] = torch.where(counts > 1e-6, probs[:, 0], torch.ones_like(counts))
            self._probs = probs
        return self._probs


class _FrameSemantics(SemanticProjection):
    """A frame's projection, kept as the class mass of the cells its points fell in (a few per cent of the
    grid): ids and counts from those cells alone, the dense histogram only when ``probs`` asks for it."""

    def __init__(
        self,
        seen_mass: list[tuple[torch.Tensor, torch.Tensor]],
        num_classes: int,
        size: int,
        free_class: Optional[int],
        device: torch.device,
    ) -> None:
        """seen_mass: per env, the flat indices (U,) of its cells in the padded (size+2)^2 grid and their
        class mass (C, U)."""
        self._seen_mass, self._num_classes, self._size = seen_mass, num_classes, size
        batch, cells = len(seen_mass), (size + 2) ** 2
        counts = torch.zeros(batch, cells, device=device)
        ids = torch.zeros(batch, cells, dtype=torch.uint8, device=device)
        for env, (seen, mass) in enumerate(seen_mass):
            per_cell = mass.sum(0)
            counts[env, seen] = per_cell
            ids[env, seen] = _histogram_to_ids(mass.unsqueeze(0), per_cell.unsqueeze(0), free_class)[0]
        self.counts, self.ids = self._crop(counts), self._crop(ids)
        self._hist: Optional[torch.Tensor] = None
        self._probs = None

    def _crop(self, grid: torch.Tensor) -> torch.Tensor:
        """(..., (S+2)^2) padded flat grids -> (..., S, S) without the border (where points outside fell)."""
        s = self._size
        return grid.view(*grid.shape[:-1], s + 2, s + 2)[..., 1:-1, 1:-1]

    def histogram(self) -> torch.Tensor:
        if self._hist is None:
            cells = (self._size + 2) ** 2
            hist = torch.zeros(len(self._seen_mass), self._num_classes, cells, device=self.counts.device)
            for env, (seen, mass) in enumerate(self._seen_mass):
                hist[env][:, seen] = mass
            self._hist = self._crop(hist)
        return self._hist


class _Workspace:
    """Scratch tensors reused from step to step, one per (name, shape, dtype): on the CPU, writing into freshly
    allocated memory (page faults, cold cache lines) costs more than the arithmetic of these per-step passes.
    Never handed to callers."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self._buffers: dict[tuple[str, tuple[int, ...], torch.dtype], torch.Tensor] = {}

    def get(self, name: str, shape: Sequence[int], dtype: torch.dtype = torch.float32) -> torch.Tensor:
        key = (name, tuple(shape), dtype)
        buffer = self._buffers.get(key)
        if buffer is None:
            buffer = self._buffers[key] = torch.empty(key[1], dtype=dtype, device=self.device)
        return buffer


def _max_code_grid(index: torch.Tensor, code: torch.Tensor, size: int) -> torch.Tensor:
    """Per-cell max point code (B, size, size) uint8 from padded indices (B, N) and point codes (B, N)."""
    batch, padded = index.shape[0], size + 2
    grid = torch.zeros(batch, padded * padded, dtype=torch.uint8, device=index.device)
    grid.scatter_reduce_(1, index, code, "amax")
    return grid.view(batch, padded, padded)[:, 1:-1, 1:-1]


def _counted_code_grid(
    index: torch.Tensor, code: torch.Tensor, size: int, min_floor_points: int, min_obstacle_points: int
) -> torch.Tensor:
    """Like :func:`_max_code_grid` but a class needs ``min_*_points`` points in the cell (per-cell counts)."""
    batch, cells = index.shape[0], (size + 2) ** 2
    # Floor points count in plane 0, obstacle points in plane 1, ignored points in a dump bin.
    offset = (code.long() - 1) * (batch * cells) + torch.arange(batch, device=index.device)[:, None] * cells
    flat = torch.where(code > 0, index + offset, 2 * batch * cells).flatten()
    counts = torch.bincount(flat, minlength=2 * batch * cells + 1)[:-1].view(2, batch, size + 2, size + 2)
    counts = counts[:, :, 1:-1, 1:-1]
    grid = torch.zeros(counts.shape[1:], dtype=torch.uint8, device=index.device)
    grid[counts[0] >= min_floor_points] = POINT_FLOOR
    grid[counts[1] >= min_obstacle_points] = POINT_OBSTACLE
    return grid


def _next_f32(value: float, direction: int) -> float:
    """The float32 neighbour of float32(value) towards +inf (direction 1) or -inf (-1), as a Python float."""
    return float(np.nextafter(np.float32(value), np.float32(direction * np.inf)))


def occupancy_ids_from_codes(codes: torch.Tensor) -> torch.Tensor:
    """Point codes (ignored 0, floor 1, obstacle 2) -> Occupancy ids (void 0, free 2, occupied 1), uint8."""
    codes = codes.to(torch.uint8)
    # Swap the two low bits (1 <-> 2, 0 stays): uint8 shifts are ~10x cheaper than a where on the CPU.
    return ((codes << 1) | (codes >> 1)) & 3


# On the CPU frames are binned in pieces of this many pixels: their ~40 B/pixel of temporaries then stay in
# the L2 cache (smaller pieces cost more in per-op overhead).
_CPU_CHUNK_PIXELS = 1 << 15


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
        depth_range: Optional[tuple[float, float]] = None,
    ) -> None:
        """depth_range: (near, far) metres of z-depth, both open, that points must lie in (within the camera's
        own range); None: the camera's whole range."""
        self.camera = camera
        self.geometry = geometry
        self.bands = bands
        self.depth_range = None if depth_range is None else (float(depth_range[0]), float(depth_range[1]))
        if self.depth_range is not None and not 0.0 <= self.depth_range[0] < self.depth_range[1]:
            raise ValueError(f"depth_range must be (near, far) with 0 <= near < far, got {depth_range}")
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
        # Closed float32 bounds of the kept depths (near, far) (open) and heights [floor_min, obstacle_max), so
        # that each test is clamp(v) == v: two vectorised passes instead of two comparisons and a product.
        self._depth_range = (
            _next_f32(max(camera.min_depth, 1e-3), 1),
            _next_f32(camera.max_depth * (1 - 1e-4), -1),
        )
        if self.depth_range is not None:
            self._depth_range = (
                max(self._depth_range[0], _next_f32(self.depth_range[0], 1)),
                min(self._depth_range[1], _next_f32(self.depth_range[1], -1)),
            )
        self._height_range = (float(np.float32(bands.floor_min)), _next_f32(bands.obstacle_max, -1))
        self._work = _Workspace(self.device)
        n, step = self._col_gain.shape[0], _CPU_CHUNK_PIXELS if self.device.type == "cpu" else None
        pieces = [slice(p, p + step) for p in range(0, n, step)] if step else [slice(None)]
        self._gains = [(px, (self._col_gain[px], self._row_gain[px], self._y_gain[px])) for px in pieces]

    def to(self, device: Device) -> GroundProjector:
        return GroundProjector(
            self.camera,
            self.geometry,
            self.bands,
            self.min_floor_points,
            self.min_obstacle_points,
            device,
            self.depth_range,
        )

    def _metres(self, depth: torch.Tensor, scratch: bool = False) -> torch.Tensor:
        """Metric depth (B, N) float32, in a workspace buffer with ``scratch``."""
        if depth.dim() == 3:
            depth = depth.unsqueeze(1)
        if depth.dim() != 4 or depth.shape[1] != 1:
            raise ValueError(f"depth must be (B, 1, H, W), got {tuple(depth.shape)}")
        if tuple(depth.shape[2:]) != (self.camera.height, self.camera.width):
            raise ValueError(
                f"depth is {tuple(depth.shape[2:])} but the camera is {(self.camera.height, self.camera.width)}"
            )
        depth = depth.to(device=self.device, dtype=torch.float32).flatten(1)
        metres = self.camera.metric_depth(
            depth, out=self._work.get("metres", depth.shape) if scratch else None
        )
        # NaN/inf would poison the cell indices; 0 is "no hit" and is ignored. Checked first, on the sum (any
        # NaN/inf makes it non-finite): rare, and one vectorised pass where isfinite().all() takes ten.
        if not bool(torch.isfinite(metres.sum())):
            metres = torch.nan_to_num(metres, nan=0.0, posinf=0.0, neginf=0.0)
        return metres

    def point_cloud(self, depth: torch.Tensor) -> torch.Tensor:
        """Depth (B, 1, H, W) -> agent-frame points (B, N, 3) (x right, y up from the floor, z backward)."""
        return self._origin + self._metres(depth).unsqueeze(-1) * self._rays.T

    def _pieces(self, batch: int) -> list[tuple[Any, slice, tuple[torch.Tensor, ...]]]:
        """(env, pixels, per-pixel factors of those pixels) that cover a batch: ~32k-pixel pieces of one env on
        the CPU (see ``_CPU_CHUNK_PIXELS``), else the whole batch at once."""
        envs = range(batch) if self.device.type == "cpu" else [slice(None)]
        return [(env, pixels, gains) for env in envs for pixels, gains in self._gains]

    def _bin(
        self, metres: torch.Tensor, gains: tuple[torch.Tensor, ...]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Padded-grid cell ids (int64) and point codes (uint8) of pixels at metric depths ``metres`` (..., n)
        whose per-pixel factors are ``gains`` (col, row, y), in workspace buffers.

        Float32 up to the two conversions: on the CPU float ops (comparisons written as 0/1 floats included) are
        vectorised, bool and int64 ones 3-5x slower. Floored rows and cols and the ids are exact in float32.
        """
        s, work, shape = self.geometry.size, self._work, metres.shape
        col = torch.addcmul(self._col_bias, metres, gains[0], out=work.get("col", shape))
        row = torch.addcmul(self._row_bias, metres, gains[1], out=work.get("row", shape))
        cell = col.clamp_(0.0, s + 1.0).floor_().add_(row.clamp_(0.0, s + 1.0).floor_(), alpha=s + 2)
        y = torch.addcmul(self._y_bias, metres, gains[2], out=work.get("y", shape))
        keep = torch.eq(torch.clamp(metres, *self._depth_range, out=row), metres, out=row)  # row is spent
        keep *= torch.eq(
            torch.clamp(y, *self._height_range, out=work.get("tmp", shape)), y, out=work.get("tmp", shape)
        )
        obstacle = torch.ge(y, self.bands.obstacle_min, out=y)
        code = torch.addcmul(keep, keep, obstacle, out=keep)  # POINT_FLOOR + is-obstacle, or POINT_IGNORED
        as_int = work.get("int", shape, torch.int32)  # float -> int32 -> int64/uint8 beats direct conversions
        cell = work.get("cell", shape, torch.long).copy_(as_int.copy_(cell))
        return cell, work.get("code", shape, torch.uint8).copy_(as_int.copy_(code))

    def points(self, depth: torch.Tensor) -> ProjectedPoints:
        """Depth observations (B, 1, H, W) (normalised or metres, per the camera) -> :class:`ProjectedPoints`.

        Pixels at or below ``min_depth`` (habitat-sim's "no hit" is 0) or at ``max_depth`` (clipped far
        readings) are ignored, as are points outside the height bands.
        """
        metres = self._metres(depth, scratch=True)
        cell = torch.empty(metres.shape, dtype=torch.long, device=self.device)
        code = torch.empty(metres.shape, dtype=torch.uint8, device=self.device)
        for env, pixels, gains in self._pieces(metres.shape[0]):
            cell[env, pixels], code[env, pixels] = self._bin(metres[env, pixels], gains)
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

    def occupancy_counts(self, points: ProjectedPoints) -> torch.Tensor:
        """Per-cell point counts (B, 2, S, S) float32: [occupied (obstacle band), free (floor band)]."""
        batch, s = points.cell.shape[0], self.geometry.size
        cells = (s + 2) ** 2
        code = points.code.long()
        # Obstacle points count in plane 0, floor points in plane 1, ignored points in a dump bin.
        offset = (2 - code) * cells + torch.arange(batch, device=code.device)[:, None] * (2 * cells)
        flat = torch.where(code > 0, points.cell + offset, 2 * batch * cells).flatten()
        counts = torch.bincount(flat, minlength=2 * batch * cells + 1)[:-1].view(batch, 2, s + 2, s + 2)
        return counts[:, :, 1:-1, 1:-1].float()

    def label_histogram_cells(
        self, labels: torch.Tensor, num_classes: int, points: ProjectedPoints
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The authors' chi_hat (``map_utils.label_pooling``) on the cells that points fell in: per-pixel class ids
        (B, H, W) of the frame whose depth gave ``points`` -> per env, the cells' flat indices (U,) into the
        (S, S) map and their class histograms (C, U) float32, (count_c + 1e-5) / n over the cell's n points (class
        0 counted like any other). Every other cell holds the uniform 1 / C (:meth:`label_histograms`)."""
        s, batch = self.geometry.size, points.cell.shape[0]
        ids = labels.reshape(batch, -1).to(device=points.cell.device, dtype=torch.long)
        if ids.shape[1] != points.cell.shape[1]:
            raise ValueError(
                f"labels have {ids.shape[1]} pixels per frame, the points {points.cell.shape[1]}"
            )
        if ids.numel() and (ids.min() < 0 or ids.max() >= num_classes):
            raise ValueError(f"label ids must be in [0, {num_classes}), got [{ids.min()}, {ids.max()}]")
        out = []
        for env in range(batch):
            kept = torch.nonzero(points.code[env]).squeeze(1)
            seen, slot = self._cells_of(points.cell[env].index_select(0, kept), (s + 2) ** 2)
            u = seen.numel()
            flat = ids[env].index_select(0, kept) * u + slot
            counts = torch.bincount(flat, minlength=num_classes * u).view(num_classes, u).float()
            hist = (counts + AUTHORS_HISTOGRAM_EPS) / counts.sum(0, keepdim=True)
            # Padded-grid cells -> map cells; the border collected the points outside the map.
            row, col = seen // (s + 2) - 1, seen % (s + 2) - 1
            inside = (row >= 0) & (row < s) & (col >= 0) & (col < s)
            out.append(((row * s + col)[inside], hist[:, inside]))
        return out

    def label_histograms(
        self, labels: torch.Tensor, num_classes: int, points: ProjectedPoints
    ) -> torch.Tensor:
        """:meth:`label_histogram_cells` as dense per-cell class histograms (B, C, S, S) float32, uniform 1 / C
        where no point fell."""
        s, batch = self.geometry.size, points.cell.shape[0]
        hist = torch.full((batch, num_classes, s * s), 1.0 / num_classes, device=points.cell.device)
        for env, (cells, values) in enumerate(self.label_histogram_cells(labels, num_classes, points)):
            hist[env][:, cells] = values
        return hist.view(batch, num_classes, s, s)

    def project_occupancy(self, depth: torch.Tensor) -> OccupancyProjection:
        """Depth (B, 1, H, W) -> o_t of this frame (:class:`OccupancyProjection`).

        With the default one-point thresholds each piece of pixels goes straight into the grid (no full-frame
        int64 cell ids); otherwise via :meth:`points`.
        """
        if self.min_floor_points > 1 or self.min_obstacle_points > 1:
            return self.occupancy_from_points(self.points(depth))
        metres = self._metres(depth, scratch=True)
        padded = self.geometry.size + 2
        grid = self._work.get("grid", (metres.shape[0], padded * padded), torch.uint8).zero_()
        for env, pixels, gains in self._pieces(metres.shape[0]):
            grid[env].scatter_reduce_(-1, *self._bin(metres[env, pixels], gains), "amax")
        codes = grid.view(-1, padded, padded)[:, 1:-1, 1:-1]
        return OccupancyProjection(occupancy_ids_from_codes(codes))

    def project_labels(
        self,
        labels: torch.Tensor,
        num_classes: int,
        points: ProjectedPoints,
        free_class: Optional[int] = None,
        softmax: bool = False,
    ) -> SemanticProjection:
        """Carry per-pixel labels of the frame whose depth gave ``points`` to the egocentric grid.

        labels: (B, H, W) integer class ids (0 = void, ignored) or (B, C, H, W) float class probabilities (a
        segmentation net's softmax); with ``softmax``, (B, C, H, W) class logits, whose softmax over C is taken
        here for the pixels that have a point only (the same values; the others would never be read). Only
        points inside the height bands are used (no ceilings).
        probs: per-cell histogram / mean probability, normalised; ids: the most frequent class, where any
        class other than ``free_class`` (the floor class, e.g. CM2's free-space) beats ``free_class`` --
        the top-down view shows objects over the floor, as the ground-truth maps do.
        """
        s, batch = self.geometry.size, points.cell.shape[0]
        cells = (s + 2) ** 2
        counted = not labels.is_floating_point()
        if counted:
            if softmax:
                raise ValueError(f"softmax needs float class logits, got {labels.dtype} labels")
            pixels = labels.reshape(batch, -1).to(device=self.device, dtype=torch.long)
            if pixels.numel() and (pixels.min() < 0 or pixels.max() >= num_classes):
                raise ValueError(
                    f"label ids must be in [0, {num_classes}), got [{pixels.min()}, {pixels.max()}]"
                )
        else:
            if labels.dim() != 4 or labels.shape[1] != num_classes:
                raise ValueError(
                    f"label probabilities must be (B, {num_classes}, H, W), got {tuple(labels.shape)}"
                )
            pixels = labels.reshape(batch, num_classes, -1).to(device=self.device, dtype=torch.float32)
        # Per env only the pixels with a point (often half a frame) and the cells they fall in (a few per
        # cent of the grid): the class mass of those cells sums the points in pixel order (the same bits as a
        # whole-grid histogram), in buffers small enough for the cache.
        seen_mass = []
        for env in range(batch):
            kept = torch.nonzero(points.code[env]).squeeze(1)
            seen, slot = self._cells_of(points.cell[env].index_select(0, kept), cells)
            mass = torch.zeros(num_classes, seen.numel(), device=self.device)
            if counted:
                ones = torch.ones(kept.numel(), device=self.device)
                mass.index_put_((pixels[env].index_select(0, kept), slot), ones, accumulate=True)
                mass[0] = 0.0  # void pixels add nothing
            else:
                values = self._scratch("labels", num_classes, kept.numel())
                torch.index_select(pixels[env], 1, kept, out=values)
                if softmax:
                    values = torch.softmax(values, 0, out=self._scratch("probs", num_classes, kept.numel()))
                mass.index_add_(1, slot, values)
            seen_mass.append((seen, mass))
        return _FrameSemantics(seen_mass, num_classes, s, free_class, self.device)

    def _scratch(self, name: str, rows: int, cols: int) -> torch.Tensor:
        """A (rows, cols) float32 workspace view for a size that changes from frame to frame (one buffer of
        rows x the frame's pixels per name)."""
        flat = self._work.get(name, (rows * self.camera.width * self.camera.height,))
        return flat[: rows * cols].view(rows, cols)

    def _cells_of(self, cell: torch.Tensor, cells: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The distinct padded-grid cells (U,) (ascending) of points in cells ``cell`` (n,), and each point's
        index among them (n,)."""
        hit = self._work.get("hit", (cells,), torch.bool).zero_()
        hit[cell] = True
        seen = torch.nonzero(hit).squeeze(1)
        slot_of = self._work.get("slot", (cells,), torch.long)
        slot_of[seen] = torch.arange(seen.numel(), device=self.device)
        return seen, slot_of[cell]


def _first_argmax(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(argmax over dim 1, the first index on a tie, as torch.argmax; the max) of a (B, C, ...) float tensor.

    On the CPU torch.argmax along the strided class dim is ~4x slower than this amax, a compare and a weighted
    amax (index C - c for class c, so the first maximal class has the largest weight)."""
    num = x.shape[1]
    best = x.amax(1, keepdim=True)
    weights = torch.arange(num, 0, -1, dtype=x.dtype, device=x.device).view(1, num, *([1] * (x.dim() - 2)))
    first = num - torch.eq(x, best).to(x.dtype).mul_(weights).amax(1)
    return first.long().clamp_(0, num - 1), best.squeeze(1)  # (clamped: a NaN row matches no class)


def _histogram_to_ids(hist: torch.Tensor, counts: torch.Tensor, free_class: Optional[int]) -> torch.Tensor:
    """Per-cell class mass (B, C, S, S) and its sum over classes -> (B, S, S) uint8 class ids: the class of
    most mass (the first on a tie), never void where something was seen (void = 0 where nothing was); any class
    other than ``free_class`` beats ``free_class``, which competes as itself only where no other has mass."""
    if free_class == 0:
        raise ValueError("free_class must be a class other than void (0)")
    ranked = hist.clone()
    ranked[:, 0] = -1.0
    if free_class is not None:
        ranked[:, free_class] = -1.0
    best, best_mass = _first_argmax(ranked)
    if free_class is not None:
        free = hist[:, free_class]
        free_wins = (best_mass <= 1e-6) & ((free > best_mass) | ((free == best_mass) & (best > free_class)))
        best = torch.where(free_wins, torch.full_like(best, free_class), best)
    return torch.where(counts > 1e-6, best, torch.zeros_like(best)).to(torch.uint8)


def occupancy_one_hot(ids: torch.Tensor) -> torch.Tensor:
    """Occupancy ids (B, S, S) -> one-hot float (B, 3, S, S)."""
    return torch.stack([ids == k for k in range(NUM_OCCUPANCY_CLASSES)], dim=1).float()


# The affine maps of the warps are a few dozen float32 operations on (B, 2, 3) numbers: numpy on the host does
# them ~5x cheaper than as torch ops (same IEEE float32 rounding), except cos/sin, whose float32 roundings
# differ between the two (torch's are kept).
_F32 = np.float32


def _cos_sin(yaw: torch.Tensor) -> np.ndarray:
    """[cos, sin] (B, 2) float32 of yaws (B,), by torch on their device."""
    return torch.stack([torch.cos(yaw), torch.sin(yaw)], dim=1).cpu().numpy()


@functools.lru_cache(maxsize=16)
def _pixel_centres(size: int) -> np.ndarray:
    """grid_sample's normalised pixel centres (size,) float32 (align_corners=False)."""
    return (np.arange(size, dtype=_F32) * _F32(2) + _F32(1)) / _F32(size) - _F32(1)


def _affine_axes(theta: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The two terms of ``F.affine_grid(theta, [B, 1, size, size], align_corners=False)`` for theta (B, 2, 3)
    float32: (B, 2, size) per column (x and y coordinates) and (B, 2, size) per row, so that
    grid[b, i, j, k] = cols[b, k, j] + rows[b, k, i]."""
    base = _pixel_centres(size)
    return theta[:, :, 0:1] * base + theta[:, :, 2:3], theta[:, :, 1:2] * base


def _grid_from_axes(
    cols: np.ndarray, rows: np.ndarray, device: torch.device, out: Optional[torch.Tensor] = None
) -> torch.Tensor:
    """Sampling grid (B, h, w, 2) on ``device`` from :func:`_affine_axes` terms (B, 2, w) and (B, 2, h), by
    broadcasting (no bmm: 3x faster than ``F.affine_grid`` on the CPU). Stored coordinate-planar (B, 2, h, w):
    grid_sample takes any strides, and interleaving x and y would cost more than the sum itself."""
    cols_t, rows_t = torch.from_numpy(cols).to(device), torch.from_numpy(rows).to(device)
    return torch.add(cols_t[:, :, None, :], rows_t[:, :, :, None], out=out).permute(0, 2, 3, 1)


# ----------------------------------------------------------------------------------------------------------
# Global map
# ----------------------------------------------------------------------------------------------------------
_NEAREST = {"mode": "nearest", "padding_mode": "zeros", "align_corners": False}


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


class GlobalMap:
    """Per-episode maps of B environments in their episode frames, registered by episode poses (B, 3).

    Occupancy: Bayesian log-odds per cell; every frame adds ``logit(p_hit)`` where its egocentric o_t is
    occupied and ``logit(p_miss)`` where it is free, clamped to +-``clamp``; cells never observed stay void.
    Semantics (``num_classes > 0``): per-cell sums of egocentric class probabilities, whose normalisation is
    the mean class distribution. Memory: 4 * B * G^2 * (2 + num_classes) bytes (G = 768, B = 8: 38 MB for
    occupancy, +510 MB with 27 classes).

    With ``rule="authors"`` occupancy is instead the authors' Bayesian product (``SemanticGrid.
    update_proj_grid_bayes``): the two channels hold, per cell, the sums over frames of
    :func:`authors_occupancy_evidence` (log-ratios of occupied and free to void), fed by :meth:`update_evidence`;
    the crop's probabilities are their softmax with void at 0, the normalised product of the frames' grids.
    In log space the product does not underflow: the authors' float32 product, renormalised each step, pins a
    cell once a few dozen agreeing frames push a class below float32's range; here later evidence still moves it.

    Maps are anchored at the episode start: the agent starts at the centre cell facing up. A frame is
    registered by inverse-warping its egocentric grid (nearest neighbour, ``grid_sample``) onto a window of
    the global map around the agent that holds the egocentric square at any yaw; cells outside the global
    map are dropped. Only the part of the window that can sample an observed egocentric cell is warped and
    added (a frame sees a cone ahead, not the whole square): cost O(window^2) per frame at most, whatever the
    global size.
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
        rule: str = "plugin",
    ) -> None:
        if egocentric.cell_size != cell_size:
            raise ValueError("the egocentric and global maps must share the cell size")
        self.rule = check_projection_rule(rule, "GlobalMap rule")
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
        self._work = _Workspace(self.device)

    def reset(self, env_ids: Optional[Sequence[int]] = None) -> None:
        """Clear the maps of ``env_ids`` (all when None), e.g. at the start of their next episode."""
        index = slice(None) if env_ids is None else torch.as_tensor(list(env_ids), dtype=torch.long)
        self.occupancy[index] = 0.0
        if self.semantics is not None:
            self.semantics[index] = 0.0

    def _window_theta(self, pose: torch.Tensor) -> tuple[np.ndarray, list[tuple[int, int]]]:
        """Affine maps theta (B, 2, 3) float32 from a window of the global map to the egocentric map (both in
        grid_sample's normalised coordinates), and the windows' top-left global cells (row, col) per env.

        A window cell at global (row, col) lies at episode-frame (x, z) = ((col - G/2) cell, (row - G/2) cell);
        conventions.world_to_local with the agent pose gives agent-local (lx, lz), which is egocentric
        normalised u = 2 lx / (S cell), v = 2 lz / (S cell): an affine map of the window's own normalised
        coordinates (a, b) = theta @ (a, b, 1).
        """
        g, w, cell, s_ego, f = self.size, self.window, self.cell_size, self.egocentric.size, _F32
        ratio, scale = f(w / s_ego), f(2.0 / (s_ego * cell))
        thetas, corners = [], []
        for (x, z), (c, s) in zip(pose[:, :2].cpu().numpy(), _cos_sin(pose[:, 2])):
            col, row = (int(np.floor(v * f(1.0 / cell) + f(g / 2.0))) - w // 2 for v in (x, z))
            # Episode-frame centre of the window minus the agent position.
            dx = (f(col) + f(w / 2.0) - f(g / 2.0)) * f(cell) - x
            dz = (f(row) + f(w / 2.0) - f(g / 2.0)) * f(cell) - z
            thetas.append(
                [
                    [ratio * c, -ratio * s, scale * (dx * c - dz * s)],
                    [ratio * s, ratio * c, scale * (dx * s + dz * c)],
                ]
            )
            corners.append((row, col))
        return np.array(thetas, dtype=f).reshape(-1, 2, 3), corners

    def _touched(
        self, theta: np.ndarray, evidence: torch.Tensor
    ) -> list[Optional[tuple[int, int, int, int]]]:
        """Per env, the window cells [i0, i1) x [j0, j1) (rows, cols) whose nearest egocentric sample can be one
        of the egocentric cells with ``evidence`` (B, S, S) (None: no evidence). Elsewhere a warp adds zeros.

        The bounding box of the evidence, grown by one cell against rounding, is carried to the window by the
        inverse of theta (on the host, float64); one more cell of margin on each side.
        """
        s, w = self.egocentric.size, self.window
        lines = torch.stack([evidence.amax(2), evidence.amax(1)], dim=1).cpu().numpy() > 0  # (B, 2, S)
        boxes: list[Optional[tuple[int, int, int, int]]] = []
        for (rows, cols), ((a, b, tu), (c, d, tv)) in zip(lines, theta.tolist()):
            if not rows.any():
                boxes.append(None)
                continue
            # The grown box's corners in egocentric pixel coords (centres at integers) -> normalised - shift.
            x0, x1 = cols.argmax() - 1.5, s - 1 - cols[::-1].argmax() + 1.5
            y0, y1 = rows.argmax() - 1.5, s - 1 - rows[::-1].argmax() + 1.5
            uv = [((2 * x + 1) / s - 1 - tu, (2 * y + 1) / s - 1 - tv) for x in (x0, x1) for y in (y0, y1)]
            # Their window pixel coords, by theta's 2x2 part inverted.
            det = a * d - b * c
            js = [(((d * u - b * v) / det + 1) * w - 1) / 2 for u, v in uv]
            is_ = [(((a * v - c * u) / det + 1) * w - 1) / 2 for u, v in uv]
            i0, i1 = max(math.floor(min(is_)) - 1, 0), min(math.ceil(max(is_)) + 2, w)
            j0, j1 = max(math.floor(min(js)) - 1, 0), min(math.ceil(max(js)) + 2, w)
            boxes.append((i0, i1, j0, j1) if i1 > i0 and j1 > j0 else None)
        return boxes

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
        if self.rule != "plugin":
            raise ValueError("a GlobalMap with rule='authors' is fed by update_evidence, not occupancy ids")
        pose = torch.as_tensor(pose, dtype=torch.float32, device=self.device).reshape(-1, 3)
        ids = occupancy_ids.to(self.device)
        if ids.shape[-2:] != (self.egocentric.size, self.egocentric.size):
            raise ValueError(f"egocentric grids must be {self.egocentric.size}^2, got {tuple(ids.shape)}")
        if semantic_probs is not None and self.semantics is None:
            raise ValueError("this GlobalMap was built with num_classes=0")
        theta, corners = self._window_theta(pose)
        cols, rows = _affine_axes(theta, self.window)
        # The ids are warped (as floats), then turned into [observed, log-odds] increments per warped cell: on the
        # part of the window that sees evidence only, smaller than the egocentric grid.
        w = self._work.get("ids", ids.shape).copy_(ids)
        evidence, seen_probs = w, None
        if semantic_probs is not None:
            probs = semantic_probs.to(device=self.device, dtype=torch.float32)
            seen = probs[:, :1] < 1.0  # void-only cells (unobserved) carry no evidence
            seen_probs, evidence = probs * seen, w + seen[:, 0]
        for env, grid, on_map in self._placements(theta, corners, cols, rows, evidence):
            sampled = F.grid_sample(w[env : env + 1, None], grid, **_NEAREST)[0, 0]
            observed, logodds = self.occupancy[env, 0][on_map], self.occupancy[env, 1][on_map]
            torch.maximum(observed, sampled.clamp(max=1.0), out=observed)  # both 0/1: the sum clamped at 1
            increment = sampled.mul(self._quad_b).add_(self._quad_a).mul_(sampled)
            logodds.add_(increment).clamp_(-self.clamp, self.clamp)
            if seen_probs is not None:
                self.semantics[env][(slice(None), *on_map)] += F.grid_sample(
                    seen_probs[env : env + 1], grid, **_NEAREST
                )[0]

    def update_evidence(self, evidence: torch.Tensor, pose: torch.Tensor) -> None:
        """Register one frame per environment under the authors' rule: evidence (B, 2, S, S) from
        :func:`authors_occupancy_evidence` (0 where the frame saw nothing), pose (B, 3) episode poses. The frame
        is warped like :meth:`update` (nearest neighbour; the authors warp bilinearly) and added."""
        if self.rule != "authors":
            raise ValueError("update_evidence needs a GlobalMap with rule='authors'")
        pose = torch.as_tensor(pose, dtype=torch.float32, device=self.device).reshape(-1, 3)
        evidence = evidence.to(device=self.device, dtype=torch.float32)
        if evidence.shape[1:] != (2, self.egocentric.size, self.egocentric.size):
            raise ValueError(
                f"evidence must be (B, 2, {self.egocentric.size}, {self.egocentric.size}), got {tuple(evidence.shape)}"
            )
        theta, corners = self._window_theta(pose)
        cols, rows = _affine_axes(theta, self.window)
        seen = (evidence != 0).any(1).float()
        for env, grid, on_map in self._placements(theta, corners, cols, rows, seen):
            self.occupancy[env][(slice(None), *on_map)] += F.grid_sample(
                evidence[env : env + 1], grid, **_NEAREST
            )[0]

    def _placements(
        self,
        theta: torch.Tensor,
        corners: Any,
        cols: torch.Tensor,
        rows: torch.Tensor,
        evidence: torch.Tensor,
    ) -> Iterator[tuple[int, torch.Tensor, tuple[slice, slice]]]:
        """Per environment whose frame has evidence on the map: (env, the sampling grid of the window's box
        of evidence, that box's (rows, cols) on the map); cells outside the global map are dropped."""
        g = self.size
        for env, (box, (top, left)) in enumerate(zip(self._touched(theta, evidence), corners)):
            if box is None:
                continue
            i0, i1, j0, j1 = box
            i0, i1, j0, j1 = max(i0, -top), min(i1, g - top), max(j0, -left), min(j1, g - left)
            if i1 <= i0 or j1 <= j0:
                continue
            grid = _grid_from_axes(cols[env : env + 1, :, j0:j1], rows[env : env + 1, :, i0:i1], self.device)
            yield env, grid, (slice(top + i0, top + i1), slice(left + j0, left + j1))

    def _crop_grid(self, pose: torch.Tensor, size: int) -> torch.Tensor:
        """Sampling grid (B, size, size, 2) for grid_sample: egocentric cells of ``size`` at the poses.

        With align_corners=False an output pixel centre u in [-1, 1] is agent-local x = u * size/2 * cell;
        local_to_world to the episode frame, then x_norm = 2 x / (G * cell) (likewise z).
        """
        pose = torch.as_tensor(pose, dtype=torch.float32, device=self.device).reshape(-1, 3)
        ratio, scale = _F32(size / self.size), _F32(2.0 / (self.size * self.cell_size))
        theta = np.array(
            [
                [[ratio * c, ratio * s, scale * x], [-ratio * s, ratio * c, scale * z]]
                for (x, z), (c, s) in zip(pose[:, :2].cpu().numpy(), _cos_sin(pose[:, 2]))
            ],
            dtype=_F32,
        )
        grid = self._work.get("crop_grid", (theta.shape[0], 2, size, size))
        return _grid_from_axes(*_affine_axes(theta.reshape(-1, 2, 3), size), self.device, out=grid)

    def egocentric_crop(
        self, pose: torch.Tensor, size: int = DEFAULT_MAP.size, mode: str = "nearest"
    ) -> OccupancyProjection:
        """The occupancy map seen from the episode poses (B, 3), rotated to the agent heading, ``size`` cells.

        probs (B, 3, S, S): [void, occupied, free] = [1 - observed, observed * p, observed * (1 - p)], p the
        posterior occupancy; ids: Occupancy ids (void where unobserved, occupied where p >= 0.5). Under the
        authors' rule probs is their posterior (uniform where nothing was seen), ids its most probable class
        (void on a tie). Outside the global map is void. ``mode``: grid_sample's "nearest" (crisp, exact at
        right angles) or "bilinear".
        """
        sampled = F.grid_sample(
            self.occupancy, self._crop_grid(pose, size), mode=mode, padding_mode="zeros", align_corners=False
        )
        if self.rule == "authors":
            probs = authors_occupancy_probs(sampled)
            return OccupancyProjection(_first_argmax(probs)[0].to(torch.uint8), probs)
        observed, logodds = sampled[:, 0], sampled[:, 1]
        # OCCUPIED (1) where log-odds >= 0, FREE (2) below, VOID (0) where unobserved. Computed as 0/1 floats
        # (vectorised on the CPU, unlike bool comparisons); float -> int32 -> uint8 beats float -> uint8.
        work = self._work
        seen = torch.ge(observed, 0.5, out=work.get("seen", observed.shape))
        free = torch.lt(logodds, 0.0, out=work.get("free", observed.shape))
        ids = work.get("int", observed.shape, torch.int32).copy_(torch.addcmul(seen, seen, free, out=free))
        return _CropOccupancy(ids.to(torch.uint8), observed, logodds)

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
        return SemanticProjection(sampled, free_class)


__all__ = [
    "AUTHORS_DEPTH_RANGE_M",
    "POINT_FLOOR",
    "POINT_IGNORED",
    "POINT_OBSTACLE",
    "PROJECTION_RULES",
    "CameraIntrinsics",
    "GlobalMap",
    "GroundProjector",
    "HeightBands",
    "OccupancyProjection",
    "ProjectedPoints",
    "SemanticProjection",
    "authors_bands",
    "authors_occupancy_evidence",
    "authors_occupancy_probs",
    "authors_projector",
    "check_projection_rule",
    "observed_cells",
    "occupancy_ids_from_codes",
    "occupancy_one_hot",
]
