"""Training batches from a :class:`~cm2_habitat.data.store.SampleStore`, with a resumable, rank-aware order.

A stored sample holds uint8 maps, and its batches keep them so (compact: ~220 KB a CM2 sample at 192 x 192
instead of ~5 MB of floats); the model and the losses widen them on the device (:mod:`cm2_habitat.models.inputs`).
Here waypoints (k, 4) [row, col, visible, traversed] become Gaussian heatmaps (k, 24, 24) and the relative pose
the start heatmap P^0.
"""

from __future__ import annotations

import os

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset, Sampler

from cm2_habitat.configs import check_geometry
from cm2_habitat.models.targets import gaussian_heatmaps
from cm2_habitat.observations import start_heatmaps
from habitat_extensions.conventions import MapGeometry

from .store import SampleStore, store_geometry


def instruction_arrays(tokens: np.ndarray) -> dict[str, np.ndarray]:
    """An episode's stored instruction: the (2, max_length) instruction_tokens observation cut to its mask."""
    tokens = np.asarray(tokens)
    n = int(tokens[1].sum())
    return {
        "instruction_ids": tokens[0, :n].astype(np.int64),
        "instruction_mask": tokens[1, :n].astype(np.uint8),
    }


def gt_sample_arrays(
    gt_semantic: np.ndarray, gt_occupancy: np.ndarray, waypoints: np.ndarray, relative_pose: np.ndarray
) -> dict[str, np.ndarray]:
    """The ground-truth part of a stored sample (all of a cm2_gt sample) from the lab sensors' observations."""
    return {
        "gt_semantic": np.asarray(gt_semantic).astype(np.uint8),
        "gt_occupancy": np.asarray(gt_occupancy).astype(np.uint8),
        "waypoints": np.asarray(waypoints).astype(np.float32),
        "relative_pose": np.asarray(relative_pose).astype(np.float32),
    }


def sample_to_tensors(
    sample: dict[str, np.ndarray], episode: dict[str, np.ndarray], geometry: MapGeometry, variant: str = "cm2"
) -> dict[str, torch.Tensor]:
    """One stored sample (+ its episode arrays) -> the model's inputs and the loss targets (unbatched), the maps
    compact: "occupancy_input" (3, S, S) and "semantic_projection" (S, S) ids or (27, S, S) histograms uint8
    (cm2), "semantic_map_gt" (S, S) uint8 (cm2_gt), "occupancy_target" / "semantic_target" (S, S) uint8."""
    out: dict[str, torch.Tensor] = {}
    if variant == "cm2":
        out["occupancy_input"] = torch.from_numpy(sample["occupancy_input"])
        out["semantic_projection"] = torch.from_numpy(sample["semantic_projection"])
    else:
        out["semantic_map_gt"] = torch.from_numpy(sample["gt_semantic"])
    out["start_heatmap"] = start_heatmaps(sample["relative_pose"], geometry)
    out["occupancy_target"] = torch.from_numpy(sample["gt_occupancy"])
    out["semantic_target"] = torch.from_numpy(sample["gt_semantic"])
    wp = torch.from_numpy(sample["waypoints"].astype(np.float32))
    out["waypoint_heatmaps"] = gaussian_heatmaps(
        wp[:, :2] / geometry.heatmap_downsample, geometry.heatmap_size
    )
    out["waypoint_visible"] = wp[:, 2]
    out["waypoint_traversed"] = wp[:, 3]
    out["waypoint_rc"] = wp[:, :2] / geometry.heatmap_downsample  # heatmap coords, for PCW
    out["instruction_ids"] = torch.from_numpy(episode["instruction_ids"].astype(np.int64))
    out["instruction_mask"] = torch.from_numpy(episode["instruction_mask"].astype(np.int64))
    return out


def collate(items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack; instructions are padded to the longest in the batch (mask 0 on padding)."""
    batch: dict[str, torch.Tensor] = {}
    longest = max(int(item["instruction_ids"].shape[0]) for item in items)
    for key in items[0]:
        values = [item[key] for item in items]
        if key in ("instruction_ids", "instruction_mask"):
            values = [F.pad(v, (0, longest - v.shape[0])) for v in values]
        batch[key] = torch.stack(values)
    return batch


class CM2SampleDataset(Dataset):
    """Map-style dataset over every sample of the completed episodes of a store (fixed, sorted order).

    A store whose recorded map geometry differs from ``geometry`` is a ValueError naming both."""

    def __init__(self, path: str, geometry: MapGeometry, variant: str = "cm2") -> None:
        self.path, self.geometry, self.variant = path, geometry, variant
        store = SampleStore(path, readonly=True)
        self.index = store.index()
        recorded = store_geometry(store.meta())
        store.close()
        if recorded is not None:
            check_geometry(recorded, geometry, f"sample store {path}", "the model's (cm2.model)")
        if not self.index:
            raise RuntimeError(f"sample store {path} has no completed episodes: run the collect stage first")
        self._store: SampleStore | None = None
        self._store_pid = os.getpid()
        self._episodes: dict[str, dict[str, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.index)

    def _open(self) -> SampleStore:
        # Opened lazily, once per process: a DataLoader worker forked after this process read samples opens its
        # own LMDB handle (the store module closes the inherited ones in a forked child).
        if self._store is None or self._store_pid != os.getpid():
            self._store, self._store_pid = SampleStore(self.path, readonly=True), os.getpid()
        return self._store

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        key, t = self.index[i]
        store = self._open()
        if key not in self._episodes:
            self._episodes[key] = store.get_episode(key)
        return sample_to_tensors(store.get_sample(key, t), self._episodes[key], self.geometry, self.variant)


class ResumableBatchSampler(Sampler[list[int]]):
    """Batches of epoch-wise permutations from (seed, epoch), split across ranks, starting at ``start_sample``.

    The order depends only on (seed, epoch), never on global RNG state, and the position is just the number of
    samples this rank has consumed, so a resumed run (and a DataLoader with prefetching workers) draws exactly
    the same batches. Every rank gets ``length // world_size`` indices per epoch (the tail is dropped).
    """

    def __init__(
        self,
        length: int,
        batch_size: int,
        seed: int,
        rank: int = 0,
        world_size: int = 1,
        start_sample: int = 0,
    ) -> None:
        self.length, self.batch_size, self.seed = length, batch_size, seed
        self.rank, self.world_size, self.start_sample = rank, world_size, start_sample
        self.per_rank = length // world_size
        if self.per_rank == 0:
            raise RuntimeError(f"{length} samples cannot be split over {world_size} ranks")
        self._cache: tuple[int, list[int]] | None = None

    def order(self, epoch: int) -> list[int]:
        if self._cache is None or self._cache[0] != epoch:
            generator = torch.Generator().manual_seed(self.seed * 100_003 + epoch)
            perm = torch.randperm(self.length, generator=generator)[: self.per_rank * self.world_size]
            self._cache = (epoch, perm[self.rank :: self.world_size].tolist())
        return self._cache[1]

    def index_at(self, n: int) -> int:
        """The dataset index of this rank's n-th sample overall."""
        return self.order(n // self.per_rank)[n % self.per_rank]

    def __iter__(self):
        n = self.start_sample
        while True:
            yield [self.index_at(n + i) for i in range(self.batch_size)]
            n += self.batch_size

    def __len__(self) -> int:  # infinite; DataLoader only needs it for len(loader)
        return 1 << 62
