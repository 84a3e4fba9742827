"""Checks of the composed ``cm2`` node at trainer start: no key the schema does not know, every value in range.

hydra's struct mode refuses a misspelt ``cm2.x=1``, but ``+cm2.x=1`` (the form its own error message
suggests) force-adds the key and is accepted silently; :func:`unknown_keys` compares the node with the
:class:`~cm2_habitat.configs.CM2Config` schema and names the closest known key. :data:`RANGES` holds one rule
per setting whose values are limited; :func:`check_cm2_config` raises one ValueError listing every violation.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from cm2_habitat.configs import STAGES, CM2Config, model_config
from cm2_habitat.models.cm2 import MODEL_PRESETS, VARIANTS
from cm2_habitat.models.map_encoder import MAP_ENCODER_STRIDE, MAP_ENCODER_TRUNCATIONS
from cm2_habitat.models.map_predictor import UNET_KINDS
from cm2_habitat.models.precision import PRECISIONS
from cm2_habitat.observations import SEGMENTER_PLACES


@dataclass(frozen=True)
class Rule:
    """A predicate on one value and the words that say what it wants."""

    test: Callable[[Any], bool]
    wants: str


def _positive(value: Any) -> bool:
    return value > 0


def _non_negative(value: Any) -> bool:
    return value >= 0


def _at_least_one(value: Any) -> bool:
    return value >= 1


def _one_of(*choices: Any) -> Rule:
    return Rule(lambda v: v in choices, f"one of {list(choices)}")


def _or_preset(rule: Rule) -> Rule:
    """An architecture key that may stay None: the model preset fills it."""
    return Rule(lambda v: v is None or rule.test(v), f"{rule.wants} (or null: the preset's)")


POSITIVE = Rule(_positive, "> 0")
NON_NEGATIVE = Rule(_non_negative, ">= 0")
AT_LEAST_ONE = Rule(_at_least_one, ">= 1")
PROBABILITY = Rule(lambda v: 0 <= v <= 1, "in [0, 1]")
POSITIVE_LIST = Rule(lambda v: len(v) > 0 and all(w > 0 for w in v), "a non-empty list of positive numbers")

# One rule per limited setting (paths under ``cm2``); a test keeps every path in the schema.
RANGES: dict[str, Rule] = {
    "stage": _one_of(*STAGES),
    "model.preset": _one_of(*MODEL_PRESETS),
    "model.variant": _one_of(*VARIANTS),
    "model.feature_dim": POSITIVE,
    "model.num_heads": _or_preset(AT_LEAST_ONE),
    "model.attention_depth": _or_preset(AT_LEAST_ONE),
    "model.attention_ffn_dim": _or_preset(NON_NEGATIVE),
    "model.map_encoder": _or_preset(_one_of(*MAP_ENCODER_TRUNCATIONS)),
    "model.map_unet": _or_preset(_one_of(*UNET_KINDS)),
    "model.waypoint_unet": _or_preset(_one_of(*UNET_KINDS)),
    "model.num_waypoints": AT_LEAST_ONE,
    "model.map_size": Rule(
        lambda v: v > 0 and v % MAP_ENCODER_STRIDE == 0, f"a positive multiple of {MAP_ENCODER_STRIDE}"
    ),
    "model.cell_size": POSITIVE,
    "model.heatmap_downsample": AT_LEAST_ONE,
    "model.trainable_bert_layers": NON_NEGATIVE,
    "model.map_unet_widths": _or_preset(POSITIVE_LIST),
    "model.waypoint_unet_widths": _or_preset(POSITIVE_LIST),
    "model.dropout": _or_preset(Rule(lambda v: 0 <= v < 1, "in [0, 1)")),
    "loss.lambda_waypoint": NON_NEGATIVE,
    "loss.lambda_map": NON_NEGATIVE,
    "loss.lambda_traversed": NON_NEGATIVE,
    "loss.map_reduction": _one_of("sum", "mean"),
    "segmenter.widths": POSITIVE_LIST,
    "segmenter.num_frames": AT_LEAST_ONE,
    "segmenter.frame_every_n_steps": AT_LEAST_ONE,
    "segmenter.lr": POSITIVE,
    "segmenter.batch_size": AT_LEAST_ONE,
    "segmenter.num_updates": NON_NEGATIVE,
    "segmenter.input_downsample": AT_LEAST_ONE,
    "segmenter.runs_in": _one_of(*SEGMENTER_PLACES),
    "data.num_episodes": Rule(lambda v: v == -1 or v >= 1, "-1 (all) or >= 1"),
    "data.path_source": _one_of("gt_actions", "follower"),
    "data.source": _one_of("auto", "store", "ground_truth"),
    "data.every_n_steps": AT_LEAST_ONE,
    "data.max_steps_per_episode": AT_LEAST_ONE,
    "data.episodes_per_commit": AT_LEAST_ONE,
    "data.lmdb_map_size_gb": POSITIVE,
    "data.compression_level": Rule(lambda v: -1 <= v <= 9, "a zlib level in [-1, 9]"),
    "train.lr": POSITIVE,
    "train.batch_size": AT_LEAST_ONE,
    "train.num_samples": Rule(lambda v: v == -1 or v >= 1, "-1 (habitat_baselines.num_updates) or >= 1"),
    "train.num_workers": NON_NEGATIVE,
    "train.max_grad_norm": NON_NEGATIVE,
    "train.weight_decay": NON_NEGATIVE,
    "train.image_interval": NON_NEGATIVE,
    "train.resume_interval": NON_NEGATIVE,
    "train.loss_read_interval": NON_NEGATIVE,
    "train.ddp_backend": _one_of("auto", "nccl", "gloo"),
    "train.precision": _one_of(*PRECISIONS),
    "controller.tau": POSITIVE,
    "controller.gamma": PROBABILITY,
    "controller.local_policy": _one_of("fmm", "ddppo"),
    "controller.obstacle_inflation_m": NON_NEGATIVE,
    "controller.waypoint_reached_m": POSITIVE,
    "controller.predicted_occupied_threshold": PROBABILITY,
    "eval.max_frame_episodes": NON_NEGATIVE,
    "eval.precision": _one_of(*PRECISIONS),
    "eval.processes": NON_NEGATIVE,
}


def _leaf_paths(node: Any, prefix: str = "") -> Iterator[str]:
    if isinstance(node, DictConfig):
        for key in node.keys():
            path = f"{prefix}.{key}" if prefix else str(key)
            child = node._get_node(key)
            if isinstance(child, DictConfig):
                yield from _leaf_paths(child, path)
            else:
                yield path


def schema_paths() -> set[str]:
    return set(_leaf_paths(OmegaConf.structured(CM2Config)))


def unknown_keys(cm2: DictConfig) -> list[str]:
    """Messages for the keys of ``cm2`` that the schema does not have (each with the closest known key)."""
    known = schema_paths()
    messages = []
    for path in sorted(set(_leaf_paths(cm2)) - known):
        close = difflib.get_close_matches(path, sorted(known), n=1)
        hint = f" (did you mean cm2.{close[0]}?)" if close else ""
        messages.append(f"cm2.{path} is not a setting of cm2{hint}")
    return messages


def range_violations(cm2: DictConfig) -> list[str]:
    messages = []
    for path, rule in RANGES.items():
        value = OmegaConf.select(cm2, path)
        if isinstance(value, ListConfig):
            value = list(value)
        try:
            ok = rule.test(value)
        except TypeError:
            ok = False
        if not ok:
            messages.append(f"cm2.{path} must be {rule.wants}, got {value!r}")
    model = cm2.model
    if not messages:  # the preset resolved with the keys given (only once each key is in range)
        try:
            heads = model_config(cm2).num_heads
        except ValueError as err:
            messages.append(str(err))
        else:
            if model.feature_dim % heads:
                messages.append(
                    f"cm2.model.feature_dim ({model.feature_dim}) must be a multiple of cm2.model.num_heads ({heads})"
                )
    if model.map_size % model.heatmap_downsample:
        messages.append(
            f"cm2.model.map_size ({model.map_size}) must be a multiple of cm2.model.heatmap_downsample "
            f"({model.heatmap_downsample})"
        )
    if cm2.controller.local_policy == "ddppo" and not cm2.controller.ddppo_checkpoint:
        messages.append("cm2.controller.local_policy=ddppo needs cm2.controller.ddppo_checkpoint")
    return messages


def check_cm2_config(cm2: DictConfig) -> None:
    """Raise one ValueError listing every unknown key and every out-of-range value of the ``cm2`` node."""
    problems = unknown_keys(cm2) + range_violations(cm2)
    if problems:
        raise ValueError("invalid cm2 settings:\n  " + "\n  ".join(problems))
