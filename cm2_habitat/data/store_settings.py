"""The settings a sample store's samples depend on, recorded in its meta and checked before it is reused.

A collection appends to a store only when every setting matches (so one store never mixes two settings); training
reads a store only when the settings it depends on match the config's (variant, map geometry, semantics source).
"""

from __future__ import annotations

import os
from typing import Any

from cm2_habitat.configs import geometry_record, map_geometry
from cm2_habitat.data.store import SampleStore, check_store_settings
from cm2_habitat.observations import projection_rule
from habitat_extensions.utils import file_sha256

# What training needs of a store's settings (the rest says how the samples were drawn).
TRAINING_KEYS = ("geometry", "semantics", "projection")


GROUND_TRUTH_SEMANTICS = "ground truth"
# A CM2 store's chi_hat from the ground-truth projected_semantics sensor. Stores collected before its maps were
# copied out of batch_obs's reused buffers recorded GROUND_TRUTH_SEMANTICS, and their chi_hat samples all hold
# whatever frame the buffer held when the episode was written: that value now refuses them, for collection and
# training alike.
PROJECTED_GROUND_TRUTH_SEMANTICS = "ground truth, projected_semantics"


def semantics_source(config: Any) -> Any:
    """Where chi_hat comes from: none (CM2-GT, whose input is the ground-truth map), the ground truth's
    projected_semantics, or the segmenter checkpoint (by its content)."""
    cm2 = config.cm2
    if cm2.model.variant == "cm2_gt":
        return GROUND_TRUTH_SEMANTICS
    if bool(cm2.segmenter.use_gt_semantics):
        return PROJECTED_GROUND_TRUTH_SEMANTICS
    path = cm2.segmenter.checkpoint
    return {"segmenter_sha256": file_sha256(path) if os.path.isfile(path) else None}


def store_settings(config: Any) -> dict[str, Any]:
    """Every setting the samples of ``cm2.data.store_path`` depend on."""
    dc = config.cm2.data
    split_file = config.habitat.dataset.data_path.format(split=dc.split)
    return {
        "variant": str(config.cm2.model.variant),
        "geometry": geometry_record(map_geometry(config.cm2)),
        "semantics": semantics_source(config),
        "projection": projection_rule(config.cm2),
        "split": str(dc.split),
        "dataset_sha256": file_sha256(split_file) if os.path.isfile(split_file) else None,
        "path_source": str(dc.path_source),
        "every_n_steps": int(dc.every_n_steps),
        "max_steps_per_episode": int(dc.max_steps_per_episode),
        "spread_over_scenes": bool(dc.spread_over_scenes),
    }


# What a store that records settings but not these (collected before they existed) was collected with.
SETTINGS_BEFORE_RECORDED = {"spread_over_scenes": False, "projection": "plugin"}


def check_store_for_collection(recorded: dict[str, Any] | None, config: Any, path: str) -> dict[str, Any]:
    """The config's store settings, after checking that a store being resumed was collected with them."""
    expected = store_settings(config)
    if recorded:
        recorded = {**SETTINGS_BEFORE_RECORDED, **recorded}
    check_store_settings(recorded, expected, path)
    return expected


def check_store_for_training(config: Any, path: str) -> None:
    """Training on the store at ``path`` with ``config``: the semantics source and geometry must be the
    store's, and a CM2 model needs a CM2 store (a CM2-GT store has no map inputs)."""
    with SampleStore(path, readonly=True) as store:
        recorded = store.meta().get("settings")
    if not recorded:
        return
    recorded = {**SETTINGS_BEFORE_RECORDED, **recorded}
    expected = {k: v for k, v in store_settings(config).items() if k in TRAINING_KEYS}
    no_segmenter_file = (
        isinstance(expected["semantics"], dict) and expected["semantics"]["segmenter_sha256"] is None
    )
    if no_segmenter_file and isinstance(recorded.get("semantics"), dict):
        expected.pop("semantics")  # segmenter chi_hat either way; no file to compare the store's with
    if config.cm2.model.variant == "cm2":
        expected["variant"] = "cm2"
    check_store_settings(recorded, expected, path)
