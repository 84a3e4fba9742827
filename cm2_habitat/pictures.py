"""Pictures: per-step episode frames (RGB | the house with the reference path, goal and agent path | predicted
semantic map + waypoints | attention to the current landmark word, over the instruction), their GIF /
TensorBoard writer, and the training example image."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import imageio.v2 as imageio
import numpy as np
from habitat_baselines.common.tensorboard_utils import TensorboardWriter

from cm2_habitat.models import decode_waypoints
from habitat_extensions.conventions import SUCCESS_DISTANCE_M, MapGeometry
from habitat_extensions.semantics import CM2_CLASS_NAMES
from habitat_extensions.task.gt_maps import SceneMap
from habitat_extensions.task.visualization import colorize_semantic_map, draw_episode


class EpisodeFrames:
    """Per-episode pictures (:func:`step_picture` frames) as a GIF and its last frame, or TensorBoard video."""

    def __init__(self, out_dir: Path, max_episodes: int, fps: int) -> None:
        self.out_dir, self.max_episodes, self.fps = out_dir, max_episodes, fps
        self.frames: dict[str, list[np.ndarray]] = {}
        self.done = 0

    def accepting(self) -> bool:
        """Whether another episode's frames would still be kept."""
        return self.done + len(self.frames) < self.max_episodes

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


def _draw_points(image: np.ndarray, rc: np.ndarray, color: tuple[int, int, int], radius: int = 2) -> None:
    h, w = image.shape[:2]
    for r, c in np.asarray(rc).reshape(-1, 2):
        if not (math.isfinite(r) and math.isfinite(c)):
            continue
        r0, c0 = int(r), int(c)
        image[
            max(r0 - radius, 0) : min(r0 + radius + 1, h), max(c0 - radius, 0) : min(c0 + radius + 1, w)
        ] = color


# ---- landmark words: the instruction tokens that name an object class (what the map can attend to) ----------
_NOT_LANDMARKS = {
    "void",
    "floor",
    "wall",
    "ceiling",
    "free",
    "space",
    "other",
    "structure",
    "of",
    "equipment",
}
LANDMARK_WORDS: frozenset[str] = frozenset(
    word for name in CM2_CLASS_NAMES for word in re.split(r"[_\- ]", name) if word not in _NOT_LANDMARKS
)


def landmark_tokens(tokens: Sequence[str]) -> list[int]:
    """Indices of the word-piece tokens that name an object class (``##`` continuations never do)."""
    return [j for j, t in enumerate(tokens) if not t.startswith("##") and t.lower() in LANDMARK_WORDS]


def current_landmark(attention: np.ndarray, tokens: Sequence[str]) -> int | None:
    """The landmark token the map attends to most now: the largest mean attention over the map tokens
    (attention (N map tokens, T text tokens)); None when the instruction names no object class."""
    candidates = landmark_tokens(tokens)
    if not candidates:
        return None
    mean = np.asarray(attention)[:, candidates].mean(axis=0)
    return candidates[int(np.argmax(mean))]


# Attention to one word, relative to a uniform spread over the instruction's tokens, on one fixed log2 scale
# for every frame (x1/8 blue ... x1 white ... x8 red), so frames compare: no per-frame stretching.
ATTENTION_LOG2_RANGE = 3.0


def attention_image(attention_to_word: np.ndarray, num_tokens: int, size: int) -> np.ndarray:
    """(N,) attention of the map tokens to one word -> (size, size, 3) uint8 on the fixed scale."""
    side = round(math.sqrt(attention_to_word.size))
    ratio = np.log2(np.maximum(attention_to_word.reshape(side, side) * num_tokens, 1e-6))
    t = np.clip(ratio / ATTENTION_LOG2_RANGE, -1.0, 1.0)
    hot, cold = np.clip(t, 0, 1), np.clip(-t, 0, 1)
    rgb = np.stack([1 - cold, 1 - hot - cold * 0.6, 1 - hot], axis=-1)  # white -> red (+), white -> blue (-)
    rgb = (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    return cv2.resize(rgb, (size, size), interpolation=cv2.INTER_NEAREST)


# ---- one episode's fixed parts and its frames ------------------------------------------------------------------
@dataclass
class EpisodeView:
    """What every frame of one episode shares: the house map cropped to the episode (fixed per episode, so the
    frames of a video line up), the reference path, the goal, and the instruction's tokens."""

    scene_map: SceneMap | None
    crop: tuple[int, int, int, int]  # rows r0:r1, cols c0:c1 of the scene map (square)
    reference_path: np.ndarray  # (n, 3) world
    goal: np.ndarray | None  # (3,) world
    instruction: str
    tokens: list[str]  # word pieces of the model's input, in order

    @classmethod
    def of(
        cls, scene_map: SceneMap | None, episode: Any, tokens: list[str], margin_m: float = 1.0
    ) -> EpisodeView:
        reference = np.asarray(getattr(episode, "reference_path", None) or [episode.start_position], float)
        goals = getattr(episode, "goals", None) or []
        goal = np.asarray(goals[0].position, dtype=np.float64) if goals else None
        crop = (0, 0, 0, 0)
        if scene_map is not None:
            points = [reference[:, [0, 2]], np.asarray(episode.start_position, float)[None, [0, 2]]]
            if goal is not None:  # the whole success circle
                points.append(goal[None, [0, 2]] + SUCCESS_DISTANCE_M * np.array([[-1, -1], [1, 1]]))
            xz = np.concatenate(points)
            lo, hi = xz.min(0) - margin_m, xz.max(0) + margin_m
            centre, half = (lo + hi) / 2, float((hi - lo).max()) / 2
            (r0, r1), (c0, c1) = scene_map.world_to_cell(np.stack([centre - half, centre + half]))
            crop = (int(r0), int(r1), int(c0), int(c1))
        instruction = str(getattr(getattr(episode, "instruction", None), "instruction_text", ""))
        return cls(scene_map, crop, reference, goal, instruction, tokens)

    def top_down(self, agent_path: np.ndarray, agent_pose: np.ndarray, size: int) -> np.ndarray:
        """The house around the episode: reference path (green), goal and its success circle (orange), the
        agent's path so far (blue) and its pose, (size, size, 3) uint8."""
        if self.scene_map is None:
            return _placeholder(size, "no ground-truth map")
        r0, r1, c0, c1 = self.crop
        image = draw_episode(
            self.scene_map,
            agent_path=agent_path,
            reference_path=self.reference_path,
            agent_pose=agent_pose,
            goal=self.goal,
            success_radius_m=SUCCESS_DISTANCE_M,
            thickness=max(1, math.ceil(2.5 * (r1 - r0) / size)),  # >= 2 pixels once shrunk to ``size``
        )
        h, w = image.shape[:2]
        canvas = np.full((r1 - r0, c1 - c0, 3), 255, dtype=np.uint8)  # the crop may reach past the map
        rs, cs = slice(max(r0, 0), min(r1, h)), slice(max(c0, 0), min(c1, w))
        canvas[rs.start - r0 : rs.stop - r0, cs.start - c0 : cs.stop - c0] = image[rs, cs]
        return cv2.resize(canvas, (size, size), interpolation=cv2.INTER_AREA)


def _placeholder(size: int, text: str) -> np.ndarray:
    image = np.full((size, size, 3), 235, dtype=np.uint8)
    cv2.putText(image, text, (6, size // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (90, 90, 90), 1, cv2.LINE_AA)
    return image


def _titled(image: np.ndarray, text: str) -> np.ndarray:
    """``image`` under a one-line title (shrunk to fit the width), with a white line on its right."""
    width = image.shape[1]
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.4
    scale *= min(1.0, (width - 6) / max(cv2.getTextSize(text, font, scale, 1)[0][0], 1))
    title = np.full((16, width, 3), 255, dtype=np.uint8)
    cv2.putText(title, text, (3, 12), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    out = np.concatenate([title, np.ascontiguousarray(image)], axis=0)
    out[:, -1] = 255
    return out


def instruction_band(instruction: str, highlight: str | None, width: int, footer: str) -> np.ndarray:
    """The instruction word-wrapped to ``width`` (the highlighted word in red), then ``footer``."""
    font, scale, line = cv2.FONT_HERSHEY_SIMPLEX, 0.42, 16
    placed: list[tuple[int, int, str]] = []  # (line, x, word)
    row, x = 0, 6
    for word in instruction.split():
        w = cv2.getTextSize(word + " ", font, scale, 1)[0][0]
        if x + w > width - 6 and x > 6:
            row, x = row + 1, 6
        placed.append((row, x, word))
        x += w
    lines = row + 1
    band = np.full((line * (lines + 1) + 8, width, 3), 255, dtype=np.uint8)
    key = (highlight or "").lower()
    for row, x, word in placed:
        hit = key and re.sub(r"[^a-z]", "", word.lower()) == key
        color = (210, 0, 0) if hit else (40, 40, 40)
        cv2.putText(band, word, (x, line * (row + 1)), font, scale, color, 1, cv2.LINE_AA)
    cv2.putText(band, footer, (6, line * (lines + 1) + 2), font, scale, (90, 90, 90), 1, cv2.LINE_AA)
    return band


def step_picture(
    rgb: np.ndarray,
    outputs: dict,
    decoded: Any,
    index: int,
    geometry: MapGeometry,
    gt_waypoints: np.ndarray | None,
    view: EpisodeView,
    agent_path: np.ndarray,
    agent_pose: np.ndarray,
    step: int,
    input_map: np.ndarray | None = None,
) -> np.ndarray:
    """One frame (uint8 HxWx3): RGB | the house with the reference path, goal + success circle and the agent's
    path | the predicted semantic map with the predicted (red) and ground-truth (green) waypoints | the path
    attention to the current landmark word; below, the instruction with that word in red.

    gt_waypoints: (k, >=2) egocentric map (row, col) or None; agent_path (n, 3) and agent_pose [x, z, yaw]: world;
    input_map: the (S, S) class ids CM2-GT reads (shown where there is no predicted map).
    """
    size = geometry.size
    if "semantic_logits" in outputs:
        sem = colorize_semantic_map(outputs["semantic_logits"][index].argmax(0).cpu().numpy())
        sem_title = "predicted map + waypoints"
    elif input_map is not None:
        sem = colorize_semantic_map(input_map)
        sem_title = "ground-truth map + waypoints"
    else:
        sem = np.full((size, size, 3), 255, dtype=np.uint8)
        sem_title = "waypoints"
    sem = np.ascontiguousarray(sem).copy()
    if gt_waypoints is not None:
        _draw_points(sem, gt_waypoints[:, :2], (20, 170, 20), radius=2)
    _draw_points(sem, decoded.map_rc[index].cpu().numpy(), (220, 20, 20))
    _draw_points(sem, np.array([[size / 2, size / 2]]), (0, 0, 0), radius=2)
    word, attention = None, outputs.get("path_attention")
    if attention is not None and view.tokens:
        att = attention[index].float().cpu().numpy()[:, : len(view.tokens)]
        j = current_landmark(att, view.tokens)
        if j is not None:
            word = view.tokens[j]
            att_img = attention_image(att[:, j], len(view.tokens), size)
            att_img = (0.55 * att_img + 0.45 * sem).astype(np.uint8)
            att_title = f"attention: '{word}'"
        else:
            att_img, att_title = _placeholder(size, "no landmark word"), "attention"
    else:
        att_img, att_title = _placeholder(size, "no attention"), "attention"
    rgb_img = np.asarray(rgb, dtype=np.uint8)[..., :3]
    if rgb_img.shape[0] != size:
        idx = (np.arange(size) * rgb_img.shape[0] / size).astype(int)
        jdx = (np.arange(size) * rgb_img.shape[1] / size).astype(int)
        rgb_img = rgb_img[idx][:, jdx]
    confidence = float(decoded.confidence[index, -1])  # the goal's, as the controller reads it
    tiles = [
        _titled(rgb_img, "RGB"),
        _titled(view.top_down(agent_path, agent_pose, size), "house: reference, goal 3 m, agent"),
        _titled(sem, sem_title),
        _titled(att_img, att_title),
    ]
    top = np.concatenate(tiles, axis=1)
    footer = f"step {step}   goal confidence {confidence:.2f}   red: predicted   green: ground truth"
    return np.concatenate([top, instruction_band(view.instruction, word, top.shape[1], footer)], axis=0)


def training_example_image(batch: dict, outputs: dict, geometry: MapGeometry) -> np.ndarray:
    """TensorBoard picture of the first training sample: GT map | predicted map | predicted vs GT waypoints."""
    gt = colorize_semantic_map(batch["semantic_target"][0].cpu().numpy())
    if "semantic_logits" in outputs:
        pred = colorize_semantic_map(outputs["semantic_logits"][0].detach().argmax(0).cpu().numpy())
    else:
        pred = gt.copy()
    pred = pred.copy()
    decoded = decode_waypoints(outputs["waypoint_heatmaps"][:1].detach(), geometry)
    _draw_points(pred, decoded.map_rc[0].cpu().numpy(), (220, 20, 20))
    _draw_points(pred, batch["waypoint_rc"][0].cpu().numpy() * geometry.heatmap_downsample, (20, 200, 20), 1)
    return np.concatenate([gt, pred], axis=1)


__all__ = [
    "LANDMARK_WORDS",
    "EpisodeFrames",
    "EpisodeView",
    "attention_image",
    "current_landmark",
    "instruction_band",
    "landmark_tokens",
    "step_picture",
    "training_example_image",
]
