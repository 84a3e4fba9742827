"""Pictures: per-step episode frames (RGB | predicted semantic map + waypoints | cross-modal attention | top-down
path), their GIF / TensorBoard writer, and the training example image."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import imageio.v2 as imageio
import numpy as np
from habitat_baselines.common.tensorboard_utils import TensorboardWriter

from cm2_habitat.models import decode_waypoints
from habitat_extensions.conventions import MapGeometry
from habitat_extensions.semantics import CM2_CLASS_COLORS


class EpisodeFrames:
    """Per-episode pictures: RGB | predicted semantic map + waypoints | cross-modal attention | top-down path."""

    def __init__(self, out_dir: Path, max_episodes: int, fps: int) -> None:
        self.out_dir, self.max_episodes, self.fps = out_dir, max_episodes, fps
        self.frames: dict[str, list[np.ndarray]] = {}
        self.done = 0

    def add(self, episode_id: str, image: np.ndarray) -> None:
        if self.done < self.max_episodes:
            self.frames.setdefault(episode_id, []).append(image)

    def finish(self, episode_id: str, writer: TensorboardWriter, step: int, video_option: list[str]) -> None:
        frames = self.frames.pop(episode_id, None)
        if not frames:
            return
        self.done += 1
        if "disk" in video_option or not video_option:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            imageio.mimsave(self.out_dir / f"episode_{episode_id}.gif", frames, duration=1.0 / self.fps)
            imageio.imwrite(self.out_dir / f"episode_{episode_id}_last.png", frames[-1])
        if "tensorboard" in video_option:
            writer.add_video_from_np_images(f"episode_{episode_id}", step, frames, fps=self.fps)


def _colorize(ids: np.ndarray) -> np.ndarray:
    return CM2_CLASS_COLORS[np.clip(ids, 0, len(CM2_CLASS_COLORS) - 1)]


def _draw_points(image: np.ndarray, rc: np.ndarray, color: tuple[int, int, int], radius: int = 2) -> None:
    h, w = image.shape[:2]
    for r, c in np.asarray(rc).reshape(-1, 2):
        if not (math.isfinite(r) and math.isfinite(c)):
            continue
        r0, c0 = int(r), int(c)
        image[
            max(r0 - radius, 0) : min(r0 + radius + 1, h), max(c0 - radius, 0) : min(c0 + radius + 1, w)
        ] = color


def step_picture(
    rgb: np.ndarray,
    outputs: dict,
    decoded: Any,
    index: int,
    geometry: MapGeometry,
    gt_waypoints: np.ndarray | None,
    trajectory_episode: list[np.ndarray],
) -> np.ndarray:
    """One frame (uint8 HxWx3) for the episode pictures."""
    size = geometry.size
    if "semantic_logits" in outputs:
        sem = _colorize(outputs["semantic_logits"][index].argmax(0).cpu().numpy())
    else:
        sem = np.full((size, size, 3), 255, dtype=np.uint8)
    sem = sem.copy()
    _draw_points(sem, decoded.map_rc[index].cpu().numpy(), (220, 20, 20))
    if gt_waypoints is not None:
        _draw_points(sem, gt_waypoints[:, :2], (20, 200, 20), radius=1)
    _draw_points(sem, np.array([[size / 2, size / 2]]), (0, 0, 0), radius=2)
    attention = outputs.get("path_attention")
    if attention is not None:
        att = attention[index].mean(-1).cpu().numpy()  # (N,) mean over instruction tokens
        side = round(math.sqrt(att.size))
        att = att.reshape(side, side)
        att = (att - att.min()) / max(att.max() - att.min(), 1e-9)
        att = np.kron(att, np.ones((size // side, size // side)))
        att_img = (np.stack([att, att * 0.3, 1 - att], -1) * 255).astype(np.uint8)
    else:
        att_img = np.zeros((size, size, 3), dtype=np.uint8)
    # Top-down path in the episode frame (start at the centre, 10 cm per pixel).
    top = np.full((size, size, 3), 255, dtype=np.uint8)
    if trajectory_episode:
        xz = np.stack(trajectory_episode)
        _draw_points(
            top, np.stack([size / 2 + xz[:, 1] / 0.1, size / 2 + xz[:, 0] / 0.1], 1), (30, 30, 200), 1
        )
    tiles = [sem, att_img, top]
    rgb_img = np.asarray(rgb, dtype=np.uint8)
    if rgb_img.shape[0] != size:
        idx = (np.arange(size) * rgb_img.shape[0] / size).astype(int)
        jdx = (np.arange(size) * rgb_img.shape[1] / size).astype(int)
        rgb_img = rgb_img[idx][:, jdx]
    return np.concatenate([rgb_img[..., :3], *tiles], axis=1)


def training_example_image(batch: dict, outputs: dict, geometry: MapGeometry) -> np.ndarray:
    """TensorBoard picture of the first training sample: GT map | predicted map | predicted vs GT waypoints."""
    gt = _colorize(batch["semantic_target"][0].cpu().numpy())
    if "semantic_logits" in outputs:
        pred = _colorize(outputs["semantic_logits"][0].detach().argmax(0).cpu().numpy())
    else:
        pred = gt.copy()
    pred = pred.copy()
    decoded = decode_waypoints(outputs["waypoint_heatmaps"][:1].detach(), geometry)
    _draw_points(pred, decoded.map_rc[0].cpu().numpy(), (220, 20, 20))
    _draw_points(pred, batch["waypoint_rc"][0].cpu().numpy() * geometry.heatmap_downsample, (20, 200, 20), 1)
    return np.concatenate([gt, pred], axis=1)


__all__ = ["EpisodeFrames", "step_picture", "training_example_image"]
