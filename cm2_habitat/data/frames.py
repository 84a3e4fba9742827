"""RGB(-D) frames with per-pixel CM2 labels (collected by ``collect_frames``) for the segmenter pretraining."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .store import SampleStore


class FrameDataset:
    """All frames of a frame store in memory (the pretraining set is small: a few thousand frames)."""

    def __init__(self, path: str, use_depth: bool = False, downsample: int = 1) -> None:
        with SampleStore(path, readonly=True) as store:
            frames = [store.get_sample(k, t) for k, t in store.index()]
        if not frames:
            raise RuntimeError(f"frame store {path} is empty: collect frames first")
        rgb = torch.from_numpy(np.stack([f["rgb"] for f in frames])).permute(0, 3, 1, 2).float() / 255.0
        self.labels = torch.from_numpy(np.stack([f["label"] for f in frames]).astype(np.int64))
        if use_depth:
            depth = torch.from_numpy(np.stack([f["depth"] for f in frames]).astype(np.float32)).permute(
                0, 3, 1, 2
            )
            rgb = torch.cat([rgb, depth], dim=1)
        if downsample > 1:
            rgb = F.interpolate(rgb, scale_factor=1.0 / downsample, mode="bilinear", align_corners=False)
            self.labels = self.labels[:, ::downsample, ::downsample].contiguous()
        self.images = rgb

    def __len__(self) -> int:
        return self.images.shape[0]

    def batch(self, index: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        return self.images[index], self.labels[index]
