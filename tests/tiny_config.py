"""Overrides that shrink CM2 to a model the CPU trains in seconds (shared by the trainer, policy and e2e tests),
and the tiny training config of the trainer and checkpoint tests."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

TINY_MODEL = [
    "cm2.model.preset=cpu_small",
    "cm2.model.map_size=64",
    "cm2.model.feature_dim=16",
    "cm2.model.num_heads=2",
    "cm2.model.map_unet_widths=[4,8,8,16]",
    "cm2.model.waypoint_unet_widths=[8,8,16,16]",
    "cm2.model.trainable_bert_layers=0",
]

# A training stage of that model on a store, logging every update.
TINY_TRAINING = [
    "cm2.stage=train",
    *TINY_MODEL,
    "cm2.train.batch_size=2",
    "cm2.train.image_interval=0",
    "habitat_baselines.log_interval=1",
]


def tiny_training_config(tmp: Path, *overrides: str) -> Any:
    """The tiny training of ``cm2``: its store, checkpoints and TensorBoard folder under ``tmp``."""
    from cm2_habitat.registration import compose_config

    return compose_config(
        "cm2",
        [
            *TINY_TRAINING,
            f"cm2.data.store_path={tmp / 'store'}",
            f"habitat_baselines.checkpoint_folder={tmp / 'ckpt'}",
            f"habitat_baselines.tensorboard_dir={tmp / 'tb'}",
            *overrides,
        ],
    )


def logged_losses(tmp: Path) -> list[dict]:
    """The per-update records a training under ``tmp`` logged (losses.jsonl)."""
    return [json.loads(line) for line in (tmp / "tb" / "losses.jsonl").read_text().splitlines()]
