"""RGB(-D) frames with per-pixel CM2 labels (collected by ``collect_frames``) for the segmenter pretraining."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .store import SampleStore


def _float_image(frame: dict[str, np.ndarray], use_depth: bool) -> torch.Tensor:
    """One frame as the network's input, (C, H, W) float32: RGB in [0, 1], then depth in metres."""
    image = torch.from_numpy(np.ascontiguousarray(frame["rgb"])).permute(2, 0, 1).float() / 255.0
    if use_depth:
        depth = torch.from_numpy(np.asarray(frame["depth"]).astype(np.float32)).permute(2, 0, 1)
        image = torch.cat([image, depth], dim=0)
    return image


class FrameDataset:
    """All frames of a frame store in memory, filled one decoded frame at a time, in the smaller of two forms.
    At full resolution: RGB as uint8, depth as float16 (as stored), converted per batch: 3 bytes a pixel
    instead of 12 as float32 (config/mp3d/'s 20,000 frames of 256 x 256: 3.9 GB of RGB instead of 15.7 GB, and
    no list of decoded frames or stacked copies beside). Downsampled (``downsample`` > 1, 4x fewer pixels or
    more): the float32 inputs themselves. Labels are uint8 class ids (int64 per batch)."""

    def __init__(self, path: str, use_depth: bool = False, downsample: int = 1) -> None:
        self.use_depth, self.downsample = bool(use_depth), int(downsample)
        with SampleStore(path, readonly=True) as store:
            keys = store.index()
            if not keys:
                raise RuntimeError(f"frame store {path} is empty: collect frames first")
            first = store.get_sample(*keys[0])
            labels = self._labels(first)
            self.labels = torch.empty((len(keys), *labels.shape), dtype=torch.uint8)
            self.rgb = self.depth = self.images = None
            if self.downsample == 1:
                height, width, channels = first["rgb"].shape
                self.rgb = torch.empty((len(keys), channels, height, width), dtype=torch.uint8)
                if self.use_depth:
                    self.depth = torch.empty((len(keys), 1, height, width), dtype=torch.float16)
            else:
                self.images = torch.empty((len(keys), *self._downsampled(first).shape), dtype=torch.float32)
            for n, (key, t) in enumerate(keys):
                frame = first if n == 0 else store.get_sample(key, t)
                self.labels[n] = self._labels(frame)
                if self.images is not None:
                    self.images[n] = self._downsampled(frame)
                    continue
                self.rgb[n] = torch.from_numpy(np.ascontiguousarray(frame["rgb"])).permute(2, 0, 1)
                if self.depth is not None:
                    self.depth[n] = torch.from_numpy(np.asarray(frame["depth"]).astype(np.float16)).permute(
                        2, 0, 1
                    )

    def _labels(self, frame: dict[str, np.ndarray]) -> torch.Tensor:
        label = np.asarray(frame["label"]).astype(np.uint8, copy=False)
        return torch.from_numpy(np.ascontiguousarray(label[:: self.downsample, :: self.downsample]))

    def _downsampled(self, frame: dict[str, np.ndarray]) -> torch.Tensor:
        image = _float_image(frame, self.use_depth)[None]
        return F.interpolate(image, scale_factor=1.0 / self.downsample, mode="bilinear", align_corners=False)[
            0
        ]

    def __len__(self) -> int:
        return self.labels.shape[0]

    def batch(self, index: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Frames ``index`` as float32 inputs (RGB in [0, 1], then depth in metres; bilinear downsampled) and
        int64 labels (every ``downsample``-th pixel)."""
        labels = self.labels[index].long()
        if self.images is not None:
            return self.images[index], labels
        images = self.rgb[index].float() / 255.0
        if self.depth is not None:
            images = torch.cat([images, self.depth[index].float()], dim=1)
        return images, labels
