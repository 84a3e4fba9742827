"""CM2 checkpoint I/O: save, load, list, RNG state, and the map geometry a checkpoint was trained for.

A checkpoint (``ckpt.<id>.pth``, habitat-baselines naming) is a dict:

- ``state_dict``: the trainable weights and buffers, *without* the frozen part of the instruction encoder (its
  pretrained transformer, which training never changes): 22.7M of 32.3M parameters of the default model;
- ``text_encoder``: ``{"name", "sha256", "keys"}``, the frozen encoder's name and a hash of its weights, checked
  against the encoder built from that name when the checkpoint is loaded;
- ``geometry``: the map geometry (``size``, ``cell_size``, ``heatmap_downsample``) the model was trained on;
- ``config``: the whole resolved config of the run; ``extra_state``: update, samples seen, checkpoint id, RNG
  state of every rank (what resuming needs), world size, time;
- ``optimizer``: only in the latest checkpoint of a training run (what resuming needs; older ones drop it);
- ``content_sha256``: a hash of every tensor above (weights, optimizer state), written by
  :func:`save_checkpoint` and checked by :func:`load_checkpoint_file`, so a damaged file is an error naming it
  instead of a model that loads and evaluates with garbage weights.

Checkpoints written before this layout (full state dict, optimizer in every file, no geometry record) still
load: their frozen weights are checked against the built encoder's instead of a hash.
"""

from __future__ import annotations

import hashlib
import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from habitat import logger
from habitat_baselines.utils.common import get_checkpoint_id
from omegaconf import OmegaConf
from torch import nn

from cm2_habitat.configs import model_config
from cm2_habitat.models import CM2
from habitat_extensions.conventions import DEFAULT_MAP
from habitat_extensions.utils import atomic_path

CHECKPOINT_KEYS = ("state_dict", "config", "extra_state")
FROZEN_PREFIX = "text_encoder.transformer."
HASHED_KEYS = ("state_dict", "optimizer")  # the tensors of a checkpoint that content_sha256 covers


class CheckpointError(ValueError):
    """A checkpoint file that is missing its parts, unreadable, or whose content no longer matches its hash."""


# ---- atomic files, listing -----------------------------------------------------------------------------------
def atomic_torch_save(obj: Any, path: str | Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def list_checkpoints(folder: str) -> list[str]:
    """``ckpt.<id>.pth`` files of a folder, by id (habitat-baselines naming)."""
    if not os.path.isdir(folder):
        return []
    found = []
    for name in os.listdir(folder):
        if name.startswith("ckpt.") and name.endswith(".pth"):
            ckpt_id = get_checkpoint_id(name)
            if ckpt_id is not None:
                found.append((ckpt_id, os.path.join(folder, name)))
    return [p for _, p in sorted(found)]


# ---- RNG state -------------------------------------------------------------------------------------------------
def rng_state() -> dict:
    """This process's RNG states. On CUDA only its own GPU's (``cuda_device``): a rank draws on one GPU, and a run
    may resume with other GPUs visible."""
    # The legacy global numpy RNG is what third-party code draws from, so it is the state to keep.
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}  # noqa: NPY002
    if torch.cuda.is_available():
        state["cuda_device"] = torch.cuda.get_rng_state()
    return state


def set_rng_state(state: dict) -> None:
    """Restore :func:`rng_state`'s states. The GPU's: this process's current GPU gets ``cuda_device``, or its
    own entry of the list of every visible GPU's (``cuda``) that older checkpoints hold, when that has one."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])  # noqa: NPY002
    random.setstate(state["python"])
    if not torch.cuda.is_available():
        return
    if "cuda_device" in state:
        torch.cuda.set_rng_state(state["cuda_device"])
    elif "cuda" in state and torch.cuda.current_device() < len(state["cuda"]):
        torch.cuda.set_rng_state(state["cuda"][torch.cuda.current_device()])


def rank_rng_state(saved: Any, rank: int) -> dict | None:
    """Rank ``rank``'s RNG state in a checkpoint's ``extra_state["rng"]``: its entry of a distributed run's list,
    a single process's state for rank 0; None where the checkpoint has none for it (more ranks than saved)."""
    if isinstance(saved, list):
        return saved[rank] if rank < len(saved) else None
    return saved if rank == 0 else None


# ---- map geometry ----------------------------------------------------------------------------------------------
def checkpoint_geometry(checkpoint: dict) -> dict[str, Any]:
    """The geometry record of a checkpoint; older checkpoints name only ``cm2.model.map_size``."""
    if "geometry" in checkpoint:
        return dict(checkpoint["geometry"])
    model = checkpoint["config"].get("cm2", {}).get("model", {})
    return {
        "size": int(model.get("map_size", DEFAULT_MAP.size)),
        "cell_size": float(model.get("cell_size", DEFAULT_MAP.cell_size)),
        "heatmap_downsample": int(model.get("heatmap_downsample", DEFAULT_MAP.heatmap_downsample)),
    }


# ---- the frozen text encoder -----------------------------------------------------------------------------------
def frozen_keys(model: nn.Module) -> list[str]:
    """State-dict keys of the frozen instruction transformer (parameters that never train, and its buffers)."""
    trainable = {name for name, p in model.named_parameters() if p.requires_grad}
    return [k for k in model.state_dict() if k.startswith(FROZEN_PREFIX) and k not in trainable]


def tensors_sha256(state: dict[str, torch.Tensor], keys: list[str]) -> str:
    digest = hashlib.sha256()
    for key in sorted(keys):
        tensor = state[key].detach().cpu().contiguous()
        digest.update(f"{key}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
    return digest.hexdigest()


def text_encoder_record(model: CM2) -> dict[str, Any]:
    keys = frozen_keys(model)
    return {
        "name": model.config.text_encoder_name_or_path,
        "sha256": tensors_sha256(model.state_dict(), keys),
        "keys": len(keys),
    }


def trainable_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """The model's state dict without the frozen instruction transformer."""
    frozen = set(frozen_keys(model))
    return {k: v for k, v in model.state_dict().items() if k not in frozen}


# ---- save / load -----------------------------------------------------------------------------------------------
def _tensor_leaves(value: Any, prefix: str) -> dict[str, torch.Tensor]:
    """Every tensor inside nested dicts / lists (an optimizer state), keyed by its path."""
    if isinstance(value, torch.Tensor):
        return {prefix: value}
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    out: dict[str, torch.Tensor] = {}
    for key, child in items:
        out.update(_tensor_leaves(child, f"{prefix}/{key}"))
    return out


def _entries_sha256(checkpoint: dict, keys: tuple[str, ...]) -> str:
    """sha256 of the tensors under ``keys``, independent of how torch lays out the file."""
    leaves: dict[str, torch.Tensor] = {}
    for key in keys:
        if key in checkpoint:
            leaves.update(_tensor_leaves(checkpoint[key], key))
    return tensors_sha256(leaves, list(leaves))


def content_sha256(checkpoint: dict) -> str:
    """sha256 of the checkpoint's tensors (:data:`HASHED_KEYS`)."""
    return _entries_sha256(checkpoint, HASHED_KEYS)


def weights_sha256(checkpoint: dict) -> str:
    """sha256 of the weights alone: what an evaluation's numbers depend on (unlike :func:`content_sha256`, it
    stays the same when the next checkpoint drops this one's optimizer state)."""
    return _entries_sha256(checkpoint, ("state_dict",))


def _save_hashed(checkpoint: dict, path: str | Path) -> None:
    atomic_torch_save({**checkpoint, "content_sha256": content_sha256(checkpoint)}, path)


def save_checkpoint(path: str | Path, checkpoint: dict, previous: str | None = None) -> None:
    """Write ``checkpoint`` atomically with its content hash; then drop the optimizer state from ``previous``
    (the run's last checkpoint until now), which only the latest checkpoint needs. A kill in between leaves
    both with it."""
    _save_hashed(checkpoint, path)
    if previous is not None and os.path.isfile(previous):
        try:
            old = load_checkpoint_file(previous)
        except CheckpointError as err:  # a damaged earlier checkpoint must not stop training: leave it
            logger.warning(f"not slimming {previous}: {err}")
            return
        if old.pop("optimizer", None) is not None:
            _save_hashed(old, previous)


def load_checkpoint_file(path: str) -> dict:
    """A CM2 checkpoint, with an error that names the file and what is wrong with it."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint {path!r} does not exist")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:
        raise CheckpointError(f"checkpoint {path!r} is not a readable torch checkpoint: {err}") from err
    if not isinstance(checkpoint, dict) or any(k not in checkpoint for k in CHECKPOINT_KEYS):
        have = sorted(checkpoint) if isinstance(checkpoint, dict) else type(checkpoint).__name__
        raise CheckpointError(
            f"checkpoint {path!r} is not a CM2 checkpoint: needs keys {CHECKPOINT_KEYS}, has {have}"
        )
    recorded = checkpoint.pop("content_sha256", None)  # checkpoints written before the hash have none
    if recorded is not None and (actual := content_sha256(checkpoint)) != recorded:
        raise CheckpointError(
            f"checkpoint {path!r} is damaged: the sha256 of its tensors is {actual[:16]}..., but it was saved "
            f"with {recorded[:16]}... (a partial copy or corrupted bytes); use another checkpoint"
        )
    return checkpoint


def load_weights(model: CM2, checkpoint: dict, path: str) -> None:
    """Load a checkpoint's weights into ``model`` (built with the checkpoint's ``cm2.model``).

    The frozen encoder is the one ``model`` built from its name: its hash must be the recorded one. A checkpoint
    of the older layout holds the frozen weights too; they are loaded as saved. A mismatch of keys or shapes is
    a ValueError naming the file and ``cm2.model``.
    """
    state = checkpoint["state_dict"]
    record = checkpoint.get("text_encoder")
    if record is not None:
        built = text_encoder_record(model)
        if (record["name"], record["sha256"]) != (built["name"], built["sha256"]):
            raise ValueError(
                f"checkpoint {path!r} was trained with the frozen text encoder {record['name']!r} "
                f"({record['keys']} frozen tensors, sha256 {record['sha256'][:12]}), but the model of this "
                f"config (cm2.model) has {built['name']!r} ({built['keys']} frozen tensors, sha256 "
                f"{built['sha256'][:12]}): text_encoder_name_or_path or trainable_bert_layers differ"
            )
        state = {**model.state_dict(), **state}
        unknown = sorted(set(checkpoint["state_dict"]) - set(model.state_dict()))
        if unknown:
            raise ValueError(
                f"checkpoint {path!r} does not match the model of this config (cm2.model): unexpected keys "
                f"{unknown[:5]}"
            )
    try:
        model.load_state_dict(state)
    except RuntimeError as err:
        raise ValueError(
            f"checkpoint {path!r} does not match the model of this config (cm2.model): {err}"
        ) from err


def warm_start(model: CM2, path: str) -> dict[str, list[str]]:
    """Initialise ``model`` from the checkpoint ``path`` of another run: every trainable tensor whose name and
    shape match is copied in; the rest keep their initialisation (e.g. CM2's map predictor, warm-starting CM2's
    path predictor from a trained CM2-GT). The frozen encoder and the map geometry must be the same. Returns the
    top-level modules ``loaded`` and those left as they were (``kept``); a checkpoint that matches nothing is a
    ValueError naming it."""
    where = f"cm2.train.init_from {path!r}"
    try:
        checkpoint = load_checkpoint_file(path)
    except FileNotFoundError as err:
        raise FileNotFoundError(f"{where}: {err}") from err
    record, built = checkpoint.get("text_encoder"), text_encoder_record(model)
    if record is not None and (record["name"], record["sha256"]) != (built["name"], built["sha256"]):
        raise ValueError(
            f"{where} was trained with the frozen text encoder {record['name']!r}, this model has {built['name']!r}"
        )
    geometry = checkpoint_geometry(checkpoint)
    ours = {"size": model.config.map_size, "cell_size": model.config.cell_size}
    if (int(geometry["size"]), float(geometry["cell_size"])) != (ours["size"], ours["cell_size"]):
        raise ValueError(f"{where} has the map geometry {geometry}, this model {ours}")
    state = model.state_dict()
    frozen = set(frozen_keys(model))
    matching = {
        k: v
        for k, v in checkpoint["state_dict"].items()
        if k in state and k not in frozen and tuple(v.shape) == tuple(state[k].shape)
    }
    if not matching:
        raise ValueError(f"{where}: none of its tensors matches a tensor of this model by name and shape")
    model.load_state_dict({**state, **matching})
    loaded = sorted({k.split(".")[0] for k in matching})
    kept = sorted({k.split(".")[0] for k in state if k not in frozen and k not in matching} - set(loaded))
    return {"loaded": loaded, "kept": kept}


def shippable_checkpoint(checkpoint: dict, dtype: torch.dtype = torch.bfloat16) -> dict:
    """A checkpoint for distribution: the trainable weights with every floating tensor cast to ``dtype`` (integer
    buffers kept), no optimizer state and no RNG state; the config, geometry, text-encoder record and the rest of
    ``extra_state`` as they were. It loads like any checkpoint: :func:`load_weights` copies the weights into the
    model's own dtype."""
    state = {
        k: (v.detach().to(dtype) if v.is_floating_point() else v.detach()).clone()
        for k, v in checkpoint["state_dict"].items()
    }
    extra = {k: v for k, v in checkpoint["extra_state"].items() if k != "rng"}
    skipped = {"state_dict", "extra_state", "optimizer", "content_sha256"}
    return {
        **{k: v for k, v in checkpoint.items() if k not in skipped},
        "state_dict": state,
        "extra_state": {**extra, "weights_dtype": str(dtype).removeprefix("torch.")},
    }


def model_from_checkpoint(path: str) -> CM2:
    """The eval-mode :class:`~cm2_habitat.models.CM2` of a checkpoint, built with the checkpoint's own
    ``cm2.model`` settings (for offline analysis: map metrics, figures)."""
    checkpoint = load_checkpoint_file(path)
    model = CM2(model_config(OmegaConf.create(checkpoint["config"]["cm2"])))
    load_weights(model, checkpoint, path)
    return model.eval()


__all__ = [
    "CheckpointError",
    "atomic_torch_save",
    "checkpoint_geometry",
    "content_sha256",
    "list_checkpoints",
    "load_checkpoint_file",
    "load_weights",
    "model_from_checkpoint",
    "rank_rng_state",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
    "shippable_checkpoint",
    "text_encoder_record",
    "trainable_state_dict",
    "warm_start",
    "weights_sha256",
]
