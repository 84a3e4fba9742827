"""Figures of the report: learning curves, navigation-episode strips, cross-modal attention for a landmark word.

Every PNG is rendered to memory and written atomically (temp + ``os.replace``).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any, Optional

import numpy as np

from experiments.common import atomic_write_bytes


def _figure_bytes(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# Curves to plot: (panel title, TensorBoard tag of the trainer, log-scale y).
CURVE_PANELS: tuple[tuple[str, str, bool], ...] = (
    ("total loss", "train/loss", True),
    ("waypoint loss", "train/loss_waypoint", True),
    ("semantic map loss", "train/loss_semantic", False),
    ("semantic IoU (train batches)", "train/semantic_iou", False),
    ("PCW (train batches)", "train/pcw", False),
)


def learning_curves_png(curves: dict[str, dict[str, list[list[float]]]], path: Path) -> Optional[str]:
    """One panel per quantity, one line per model: ``curves[model][tag] = [[samples, value], ...]``."""
    panels = []
    for title, tag, log in CURVE_PANELS:
        found = {m: c[tag] for m, c in curves.items() if c.get(tag) and any(v for _, v in c[tag])}
        if found:
            panels.append((title, found, log))
    if not panels:
        return None
    plt = _plt()
    from matplotlib.ticker import LogFormatter

    # One colour per model in every panel (map-loss panels have only the CM2 models).
    colours = {model: f"C{i % 10}" for i, model in enumerate(curves)}
    fig, axes = plt.subplots(1, len(panels), figsize=(4.0 * len(panels), 3.2), squeeze=False)
    for ax, (title, found, log) in zip(axes[0], panels):
        for model, pts in found.items():
            a = np.asarray(pts, dtype=np.float64)
            ax.plot(a[:, 0], a[:, 1], label=model, lw=1.2, color=colours[model])
        if log:
            ax.set_yscale("log")
            # Plain numbers (12, 14, ...), not 1.2 x 10^1, on the narrow ranges a loss spans.
            ax.yaxis.set_major_formatter(LogFormatter())
            ax.yaxis.set_minor_formatter(LogFormatter(minor_thresholds=(2, 0.5)))
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("training samples")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    atomic_write_bytes(path, _figure_bytes(fig))
    return str(path)


def interim_sr_png(points: list[dict[str, Any]], path: Path) -> Optional[str]:
    """SR with its 95 % interval against the training samples, one line per run for CM2-GT and its
    no-language control, over a band of the random baseline's SR. ``points``: ``{"run", "samples", "rows":
    {"cm2_gt" | "control" | "random": (SR, low, high)}}`` (fractions). None when there are no points."""
    if not points:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    styles = {"cm2_gt": ("CM2-GT", "C0", 0.0), "control": ("CM2-GT, shuffled instructions", "C1", 2.0)}
    for run in sorted({p["run"] for p in points}):
        mine = sorted((p for p in points if p["run"] == run), key=lambda p: p["samples"])
        for kind, (label, colour, offset) in styles.items():  # offset: side by side, not on top
            sr, low, high = (np.array([100 * p["rows"][kind][i] for p in mine]) for i in range(3))
            ax.errorbar([p["samples"] / 1000 + offset for p in mine], sr, yerr=[sr - low, high - sr],
                        color=colour, capsize=3, lw=1.2, marker="o" if run == 1 else "s",
                        ls="-" if run == 1 else "--", label=f"{label} (run {run})")  # fmt: skip
    random_sr = [100 * p["rows"]["random"][0] for p in points]
    ax.axhspan(min(random_sr), max(random_sr) + 0.3, color="0.8", label="random baseline")
    ax.set_xlabel("training samples (thousands)")
    ax.set_ylabel("SR (%), val_unseen subset")
    ax.set_title("Large CM2-GT run: interim SR with 95 % intervals", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    atomic_write_bytes(path, _figure_bytes(fig))
    return str(path)


def episode_strips(video_dir: Path, out_dir: Path, frames_per_strip: int = 5) -> list[str]:
    """Evenly spaced frames of each episode GIF the evaluation wrote (cm2_habitat.pictures.step_picture: RGB |
    the house with reference path, goal and agent path | predicted map + waypoints | attention to the current
    landmark word, over the instruction), stacked into one PNG per episode."""
    import imageio.v2 as imageio

    from experiments.cm2_runs import save_png

    written = []
    for gif in sorted(video_dir.rglob("episode_*.gif")):
        frames = [np.asarray(f)[..., :3] for f in imageio.mimread(gif, memtest=False)]
        if not frames:
            continue
        idx = np.unique(
            np.linspace(0, len(frames) - 1, min(frames_per_strip, len(frames))).round().astype(int)
        )
        strip = np.concatenate([frames[i] for i in idx], axis=0)
        path = out_dir / f"{gif.stem}_strip.png"
        save_png(path, strip)
        written.append(str(path))
    return written


def attention_figures(
    store_path: Path, checkpoint_path: Path, out_dir: Path, max_figures: int = 2
) -> list[str]:
    """For validation samples whose instruction names an object class: GT map + GT waypoints, predicted map +
    predicted waypoints, and the path module's cross-modal attention of that word over the map (Sec. 4.3)."""
    import torch

    from cm2_habitat.checkpoints import model_from_checkpoint
    from cm2_habitat.data.dataset import CM2SampleDataset, collate
    from cm2_habitat.models import decode_waypoints
    from cm2_habitat.pictures import landmark_tokens
    from habitat_extensions.semantics import CM2_CLASS_COLORS
    from habitat_extensions.text import load_tokenizer

    model = model_from_checkpoint(str(checkpoint_path))
    geometry = model.config.geometry
    tokenizer = load_tokenizer(model.config.text_encoder_name_or_path)
    dataset = CM2SampleDataset(str(store_path), geometry, model.config.variant)
    plt = _plt()
    written: list[str] = []
    seen_keys: set[str] = set()
    for i in range(len(dataset)):
        key, t = dataset.index[i]
        if key in seen_keys or t < 8:  # one sample per episode, a few steps in (something is mapped)
            continue
        item = dataset[i]
        tokens = tokenizer.convert_ids_to_tokens(
            item["instruction_ids"][item["instruction_mask"].bool()].tolist()
        )
        landmarks = landmark_tokens(tokens)
        if not landmarks:
            continue
        j = landmarks[0]
        seen_keys.add(key)
        batch = collate([item])
        with torch.no_grad():
            out = model(batch)
        decoded = decode_waypoints(out["waypoint_heatmaps"], geometry)
        att = out["path_attention"][0][:, j].numpy()
        side = round(np.sqrt(att.size))
        att = att.reshape(side, side)
        pred = (
            out["semantic_logits"][0].argmax(0).numpy()
            if "semantic_logits" in out
            else batch["semantic_target"][0].numpy()
        )
        gt = batch["semantic_target"][0].numpy()
        fig, axes = plt.subplots(1, 3, figsize=(11, 4))
        axes[0].imshow(CM2_CLASS_COLORS[gt])
        gt_rc = batch["waypoint_rc"][0].numpy() * geometry.heatmap_downsample
        axes[0].plot(gt_rc[:, 1], gt_rc[:, 0], "o-", color="lime", ms=3, lw=1)
        axes[0].set_title("GT map + GT waypoints")
        axes[1].imshow(CM2_CLASS_COLORS[pred])
        rc = decoded.map_rc[0].numpy()
        axes[1].plot(rc[:, 1], rc[:, 0], "o-", color="red", ms=3, lw=1)
        axes[1].set_title(
            "predicted map + waypoints" if "semantic_logits" in out else "GT map + predicted waypoints"
        )
        axes[2].imshow(CM2_CLASS_COLORS[pred], alpha=0.5)
        axes[2].imshow(att, cmap="inferno", alpha=0.6, extent=(0, geometry.size, geometry.size, 0))
        axes[2].set_title(f"path attention for '{tokens[j]}'")
        for ax in axes:
            ax.plot(geometry.size / 2, geometry.size / 2, "o", color="green", ms=6)
            ax.set_xticks([])
            ax.set_yticks([])
        text = tokenizer.decode(
            item["instruction_ids"][item["instruction_mask"].bool()].tolist(), skip_special_tokens=True
        )
        fig.suptitle(text[:160], fontsize=8)
        path = out_dir / f"attention_{len(written)}_{tokens[j].lstrip('#')}.png"
        atomic_write_bytes(path, _figure_bytes(fig))
        written.append(str(path))
        if len(written) >= max_figures:
            break
    return written
