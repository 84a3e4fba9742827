"""Intervals for the map rows (Table 3: semantic IoU / F1 over the 27 classes, PCW) that resample episodes.

Table 3's numbers are pooled over every scored sample (one confusion matrix, then the mean over the classes
present), and samples of one episode are not independent, so an interval resamples whole episodes with
replacement and pools their counts again. Two models scored on the same samples (CM2 and CM2-w/o-MapAttn on
one validation store) are compared paired: each resample draws the same episodes for both.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, Optional

import numpy as np

if TYPE_CHECKING:
    import torch

MAP_METRICS = ("IoU", "F1", "PCW")


class EpisodeMapCounts:
    """One episode's counts: per-class true positives, false positives and false negatives of the predicted
    semantic map, and its correct and counted waypoints."""

    def __init__(self, num_classes: int) -> None:
        self.tp = np.zeros(num_classes, dtype=np.int64)
        self.fp = np.zeros(num_classes, dtype=np.int64)
        self.fn = np.zeros(num_classes, dtype=np.int64)
        self.waypoints_correct = 0
        self.waypoints_counted = 0

    def add_map(self, logits: torch.Tensor, target: torch.Tensor) -> None:
        """``logits`` (C, H, W), ``target`` (H, W) class ids (outside 0..C-1: not counted)."""
        import torch

        classes = logits.shape[0]
        prediction, target = logits.argmax(dim=0).reshape(-1), target.reshape(-1).long()
        keep = (target >= 0) & (target < classes)
        matrix = torch.bincount(target[keep] * classes + prediction[keep], minlength=classes * classes)
        matrix = matrix.reshape(classes, classes).numpy()
        diagonal = np.diag(matrix)
        self.tp += diagonal
        self.fp += matrix.sum(axis=0) - diagonal
        self.fn += matrix.sum(axis=1) - diagonal

    def add_waypoints(self, correct: torch.Tensor, counted: torch.Tensor) -> None:
        """(1, k) bool: each waypoint within the PCW radius, and whether it is counted (visible)."""
        counted = counted.bool()
        self.waypoints_correct += int((correct.bool() & counted).sum())
        self.waypoints_counted += int(counted.sum())

    def to_dict(self, with_map: bool) -> dict[str, Any]:
        out: dict[str, Any] = {"pcw_correct": self.waypoints_correct, "pcw_counted": self.waypoints_counted}
        if with_map:
            out.update(tp=self.tp.tolist(), fp=self.fp.tolist(), fn=self.fn.tolist())
        return out


def _pooled(tp: np.ndarray, fp: np.ndarray, fn: np.ndarray, correct: np.ndarray, counted: np.ndarray) -> dict:
    """Pooled metrics of summed counts; arrays (..., C) and (...,): mean IoU / F1 over the classes present."""
    union = tp + fp + fn
    present = union > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(present, tp / np.maximum(union, 1), 0.0).sum(-1) / present.sum(-1)
        f1 = np.where(present, 2 * tp / np.maximum(2 * tp + fp + fn, 1), 0.0).sum(-1) / present.sum(-1)
        pcw = correct / np.maximum(counted, 1)
    return {"IoU": iou, "F1": f1, "PCW": pcw}


def _stack(
    per_episode: Mapping[str, Mapping[str, Any]], episodes: Sequence[str]
) -> tuple[Optional[tuple[np.ndarray, ...]], tuple[np.ndarray, np.ndarray]]:
    """(tp, fp, fn) arrays (E, C), None when any episode lacks the map's counts; (correct, counted) (E,)."""
    rows = [per_episode[e] for e in episodes]
    counts = (np.array([r["pcw_correct"] for r in rows]), np.array([r["pcw_counted"] for r in rows]))
    if not all("tp" in r for r in rows):
        return None, counts
    maps = tuple(np.array([r[k] for r in rows], dtype=np.float64) for k in ("tp", "fp", "fn"))
    return maps, counts


def _draw_metrics(per_episode: Mapping[str, Mapping[str, Any]], episodes: Sequence[str], weights: np.ndarray):
    """Each metric pooled over every resample: ``weights`` (R, E) how often each episode is drawn."""
    maps, (correct, counted) = _stack(per_episode, episodes)
    if maps is None:
        tp = fp = fn = np.zeros((weights.shape[0], 1))
    else:
        tp, fp, fn = (weights @ m for m in maps)
    out = _pooled(tp, fp, fn, weights @ correct, weights @ counted)
    return {k: v for k, v in out.items() if maps is not None or k == "PCW"}


def _weights(episodes: int, resamples: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, episodes, size=(resamples, episodes))
    weights = np.zeros((resamples, episodes))
    np.add.at(weights, (np.arange(resamples)[:, None], draws), 1.0)
    return weights


def map_intervals(
    per_episode: Mapping[str, Mapping[str, Any]], resamples: int = 2000, seed: int = 0
) -> dict[str, dict[str, Any]]:
    """metric -> {"value", "ci95"} with a 95 % percentile interval resampling episodes (IoU / F1 only where the
    counts hold the map's)."""
    episodes = sorted(per_episode)
    if not episodes:
        raise ValueError("map_intervals: no episode counts")
    point = _draw_metrics(per_episode, episodes, np.ones((1, len(episodes))))
    boot = _draw_metrics(per_episode, episodes, _weights(len(episodes), resamples, seed))
    return {
        k: {"value": float(point[k][0]), "ci95": [float(x) for x in np.percentile(boot[k], [2.5, 97.5])]}
        for k in point
    }


def paired_map_difference(
    a: Mapping[str, Mapping[str, Any]],
    b: Mapping[str, Mapping[str, Any]],
    resamples: int = 2000,
    seed: int = 0,
) -> dict[str, dict[str, Any]]:
    """metric -> {"difference" (a - b), "ci95", "episodes"} on the episodes both were scored on, each resample
    drawing the same episodes for both."""
    episodes = sorted(set(a) & set(b))
    if not episodes:
        raise ValueError("paired_map_difference: the rows share no episode")
    ones, weights = np.ones((1, len(episodes))), _weights(len(episodes), resamples, seed)
    point_a, point_b = _draw_metrics(a, episodes, ones), _draw_metrics(b, episodes, ones)
    boot_a, boot_b = _draw_metrics(a, episodes, weights), _draw_metrics(b, episodes, weights)
    out = {}
    for k in point_a.keys() & point_b.keys():
        diff = boot_a[k] - boot_b[k]
        out[k] = {
            "difference": float(point_a[k][0] - point_b[k][0]),
            "ci95": [float(x) for x in np.percentile(diff, [2.5, 97.5])],
            "episodes": len(episodes),
        }
    return {k: out[k] for k in MAP_METRICS if k in out}
