"""Training loops: the RGB segmenter's pretraining and CM2's joint map + path training.

:func:`train_cm2` reads top to bottom: build, resume, then one update per loop turn (forward, the loss terms read
on the host when due with their finite check, backward, step, log, checkpoint). The pieces with state of their
own are small classes: :class:`CheckpointWriter` (checkpoint ids and the optimizer state that only the latest
checkpoint keeps), :class:`TrainMeters` (map and waypoint metrics between two log lines, on the device),
:class:`LossReader` (the loss terms between two host reads) and :class:`LossLog` (``losses.jsonl``, truncated on
resume).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tqdm
from habitat import logger
from habitat_baselines.common.tensorboard_utils import TensorboardWriter, get_writer
from habitat_baselines.utils.common import get_checkpoint_id
from omegaconf import OmegaConf
from torch.nn.parallel import DistributedDataParallel

from cm2_habitat.checkpoints import (
    CheckpointError,
    atomic_torch_save,
    checkpoint_geometry,
    list_checkpoints,
    load_checkpoint_file,
    load_weights,
    rank_rng_state,
    rng_state,
    save_checkpoint,
    set_rng_state,
    text_encoder_record,
    trainable_state_dict,
    warm_start,
)
from cm2_habitat.configs import (
    check_geometry,
    check_sensor_geometry,
    data_source,
    geometry_record,
    loss_config,
    model_config,
)
from cm2_habitat.data.dataset import CM2SampleDataset, ResumableBatchSampler, collate
from cm2_habitat.data.frames import FrameDataset
from cm2_habitat.data.ground_truth import GroundTruthSampleDataset
from cm2_habitat.data.store_settings import check_store_for_training
from cm2_habitat.models import CM2, CM2Loss, ConfusionMatrix, PCWMeter, RGBSegmentationUNet, decode_waypoints
from cm2_habitat.models.precision import autocast, grad_scaler, resolve_precision
from cm2_habitat.pictures import training_example_image
from habitat_extensions.conventions import NUM_OCCUPANCY_CLASSES, MapGeometry
from habitat_extensions.semantics import NUM_CM2_CLASSES
from habitat_extensions.utils import atomic_write_text, folder_lock, lock_file_of


class NonFiniteLossError(FloatingPointError):
    pass


@dataclass(frozen=True)
class Ranks:
    """This process's place in a (possibly single-process) distributed run."""

    rank: int = 0
    world_size: int = 1


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002
    torch.manual_seed(seed)


def open_writer(config: Any, ranks: Ranks) -> TensorboardWriter:
    if ranks.rank != 0:
        return TensorboardWriter("")  # a no-op writer on other ranks
    os.makedirs(config.habitat_baselines.tensorboard_dir, exist_ok=True)
    return get_writer(config, flush_secs=30)


# ---- segmenter pretraining -----------------------------------------------------------------------------------
def train_segmenter(config: Any, device: torch.device) -> None:
    """Pretrain the RGB segmentation UNet on the collected frames; writes ``cm2.segmenter.checkpoint``."""
    seg = config.cm2.segmenter
    seed_everything(int(config.cm2.seed))
    dataset = FrameDataset(seg.frames_path, use_depth=seg.use_depth, downsample=seg.input_downsample)
    net = RGBSegmentationUNet(
        use_depth=seg.use_depth,
        widths=tuple(seg.widths),
        architecture=str(seg.get("architecture", "plain")),
        pretrained=seg.get("pretrained"),
    ).to(device)
    optimizer = torch.optim.Adam(net.parameters(), lr=seg.lr)
    train_dtype = resolve_precision(config.cm2.train.precision, device, "cm2.train.precision")
    scaler = grad_scaler(train_dtype, device)
    generator = torch.Generator().manual_seed(int(config.cm2.seed))
    log_every = max(1, config.habitat_baselines.log_interval)
    read_every, num_updates = loss_read_interval(config, device), int(seg.num_updates)
    # The first update with a non-finite loss, kept on the device and read every read_every updates (-1: none).
    first_bad = torch.tensor(-1, device=device)
    with open_writer(config, Ranks()) as writer:
        for update in tqdm.trange(num_updates, desc="segmenter", dynamic_ncols=True):
            idx = torch.randint(len(dataset), (int(seg.batch_size),), generator=generator).tolist()
            images, labels = dataset.batch(idx)
            labels = labels.to(device)
            with autocast(train_dtype, device):
                logits = net(images.to(device))
            logits = logits.float()
            loss = torch.nn.functional.cross_entropy(logits, labels)
            bad_now = ~torch.isfinite(loss) & (first_bad < 0)
            first_bad = torch.where(bad_now, torch.tensor(update, device=device), first_bad)
            if (update + 1) % read_every == 0 or update + 1 == num_updates or update % log_every == 0:
                if int(first_bad) >= 0:
                    raise NonFiniteLossError(
                        f"segmenter loss is not finite at update {int(first_bad)} (now {loss.item()}); "
                        f"nothing was saved to {seg.checkpoint}"
                    )
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(optimizer)
            scaler.update()
            if update % log_every == 0:
                accuracy = (logits.argmax(1) == labels).float().mean().item()
                writer.add_scalar("segmenter/loss", loss.item(), update)
                writer.add_scalar("segmenter/pixel_accuracy", accuracy, update)
    state = {
        "state_dict": net.state_dict(),
        "use_depth": bool(seg.use_depth),
        "widths": list(seg.widths),
        "num_updates": int(seg.num_updates),
    }
    if net.architecture != "plain":  # a plain segmenter's file stays as it was (stores record its sha256)
        state["architecture"] = net.architecture
    atomic_torch_save(state, seg.checkpoint)
    logger.info(f"segmenter saved to {seg.checkpoint}")


# ---- CM2 training: the pieces with state ---------------------------------------------------------------------
@dataclass
class Progress:
    """Where training stands: the next update, samples this rank has consumed, samples every rank together has
    trained, the next checkpoint id and the checkpoint it resumed from (None: a fresh run)."""

    update: int = 0
    samples_seen: int = 0
    next_checkpoint_id: int = 0
    last_checkpoint: str | None = None
    samples_total: int = 0


RESUME_POINT = "resume.pth"  # beside the numbered checkpoints; list_checkpoints never lists it


def resume_source(folder: str) -> tuple[str, dict] | None:
    """The file a run in ``folder`` resumes from, loaded: its resume point when that is further on than the latest
    numbered checkpoint, else that checkpoint; None for a fresh run."""
    checkpoints = list_checkpoints(folder)
    latest = checkpoints[-1] if checkpoints else None
    point = os.path.join(folder, RESUME_POINT)
    if os.path.isfile(point):
        try:
            candidate = load_checkpoint_file(point)
        except CheckpointError as err:  # a damaged resume point costs its updates, not the run
            logger.warning(f"ignoring the resume point {point}: {err}")
        else:
            # A resume point holds the id the next numbered checkpoint gets, which removes it: a numbered one
            # with that id or later (a kill between its save and the removal) is further on. Only one file loads.
            if latest is None or int(get_checkpoint_id(latest) or 0) < int(
                candidate["extra_state"]["checkpoint_id"]
            ):
                return point, candidate
    return (latest, load_checkpoint_file(latest)) if latest is not None else None


def resume(
    folder: str,
    model: CM2,
    optimizer: torch.optim.Optimizer,
    ranks: Ranks,
    scaler: torch.amp.GradScaler | None = None,
) -> Progress:
    """Load the newest state of ``folder`` (:func:`resume_source`: weights, optimizer, gradient scaler, this
    rank's RNG state), if there is one. A rank the checkpoint has no RNG state for (a run resumed on more ranks
    than it was saved with) keeps the state its seed gave it."""
    source = resume_source(folder)
    if source is None:
        return Progress()
    path, checkpoint = source
    checkpoints = list_checkpoints(folder)
    check_geometry(
        checkpoint_geometry(checkpoint), model.config.geometry, f"checkpoint {path!r}", "cm2.model's"
    )
    load_weights(model, checkpoint, path)
    if "optimizer" not in checkpoint:
        raise ValueError(f"checkpoint {path!r} has no optimizer state to resume from (not a run's latest)")
    optimizer.load_state_dict(checkpoint["optimizer"])
    extra = checkpoint["extra_state"]
    if scaler is not None and scaler.is_enabled() and "grad_scaler" in checkpoint:
        scaler.load_state_dict(checkpoint["grad_scaler"])
    state = rank_rng_state(extra["rng"], ranks.rank)
    if state is not None:
        set_rng_state(state)
    else:
        logger.warning(f"{path} has no RNG state for rank {ranks.rank}: it keeps the one its seed gave it")
    logger.info(f"resuming from {path} at update {int(extra['update'])}")
    # A resume point records the id the next numbered checkpoint gets; a numbered checkpoint its own.
    next_id = int(extra["checkpoint_id"]) + (0 if os.path.basename(path) == RESUME_POINT else 1)
    samples_seen = int(extra["samples_seen"])
    # Checkpoints without the total were written by ranks that all trained samples_seen each.
    samples_total = int(extra.get("samples_total", samples_seen * int(extra.get("world_size", 1))))
    return Progress(
        int(extra["update"]), samples_seen, next_id, checkpoints[-1] if checkpoints else None, samples_total
    )


class CheckpointWriter:
    """Writes ``ckpt.<id>.pth`` (rank 0; the RNG states are gathered from every rank): the trainable weights, the
    frozen encoder's record, the geometry, the config, the optimizer (dropped from the previous checkpoint)."""

    def __init__(
        self,
        config: Any,
        model: CM2,
        optimizer: torch.optim.Optimizer,
        ranks: Ranks,
        progress: Progress,
        scaler: torch.amp.GradScaler | None = None,
    ):
        self.folder = config.habitat_baselines.checkpoint_folder
        self.config = OmegaConf.to_container(config, resolve=True)
        self.model, self.optimizer, self.ranks, self.scaler = model, optimizer, ranks, scaler
        self.next_id, self.previous = progress.next_checkpoint_id, progress.last_checkpoint
        self.text_encoder = text_encoder_record(model)  # the frozen weights never change: hash them once

    def _rng_states(self) -> Any:
        states: Any = rng_state()
        if self.ranks.world_size > 1:  # a collective: every rank calls save()
            gathered: list[Any] = [None] * self.ranks.world_size
            torch.distributed.all_gather_object(gathered, states)
            states = gathered
        return states

    def save(self, update: int, samples_seen: int, samples_total: int | None = None) -> str:
        """Checkpoint the state after ``update`` updates as ``ckpt.<id>.pth``; returns the path. The resume point,
        now behind it, is removed."""
        checkpoint = self._state(update, samples_seen, samples_total)
        path = os.path.join(self.folder, f"ckpt.{self.next_id}.pth")
        if self.ranks.rank == 0:
            save_checkpoint(path, checkpoint, previous=self.previous)
            Path(self.folder, RESUME_POINT).unlink(missing_ok=True)
        self.next_id, self.previous = self.next_id + 1, path
        return path

    def save_resume_point(self, update: int, samples_seen: int, samples_total: int | None = None) -> str:
        """The state after ``update`` updates as the folder's resume point (replaced atomically)."""
        checkpoint = self._state(update, samples_seen, samples_total)
        path = os.path.join(self.folder, RESUME_POINT)
        if self.ranks.rank == 0:
            save_checkpoint(path, checkpoint)
        return path

    def _state(self, update: int, samples_seen: int, samples_total: int | None = None) -> dict:
        """Everything a run resumes from (a collective under DDP: every rank calls it); the fp16 gradient
        scaler's state only when it is active."""
        state = {
            "state_dict": trainable_state_dict(self.model),
            "text_encoder": self.text_encoder,
            "geometry": geometry_record(self.model.config.geometry),
            "optimizer": self.optimizer.state_dict(),
            "config": self.config,
            "extra_state": {
                "update": update,
                "samples_seen": samples_seen,
                "checkpoint_id": self.next_id,
                "rng": self._rng_states(),
                "world_size": self.ranks.world_size,
                "time": time.time(),
            },
        }
        if samples_total is not None:  # every rank's samples together (a run may resume on other GPU counts)
            state["extra_state"]["samples_total"] = samples_total
        if self.scaler is not None and self.scaler.is_enabled():
            state["grad_scaler"] = self.scaler.state_dict()
        return state


class LossLog:
    """``losses.jsonl`` of the tensorboard folder: one line per update (rank 0)."""

    def __init__(self, folder: str, resume_update: int, ranks: Ranks) -> None:
        self.path, self.active = Path(folder) / "losses.jsonl", ranks.rank == 0
        if self.active:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._truncate(resume_update - 1)

    def _truncate(self, max_update: int) -> None:
        """Drop log lines past the checkpoint a run resumes from (they are recomputed)."""
        if not self.path.is_file():
            return
        lines = self.path.read_text().splitlines()
        keep = [line for line in lines if line and json.loads(line)["update"] <= max_update]
        atomic_write_text(self.path, "".join(line + "\n" for line in keep))

    def append(self, record: dict) -> None:
        if self.active:
            with open(self.path, "a") as f:
                f.write(json.dumps(record) + "\n")


class TrainMeters:
    """PCW of the decoded waypoints and, for CM2, occupancy / semantic IoU and F1, between two log lines."""

    def __init__(self, num_waypoints: int, geometry: MapGeometry) -> None:
        self.num_waypoints, self.geometry = num_waypoints, geometry
        self.occupancy, self.semantic = (
            ConfusionMatrix(NUM_OCCUPANCY_CLASSES),
            ConfusionMatrix(NUM_CM2_CLASSES),
        )
        self.pcw = PCWMeter(num_waypoints, geometry)

    @torch.no_grad()
    def update(self, outputs: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> None:
        decoded = decode_waypoints(outputs["waypoint_heatmaps"].detach(), self.geometry)
        self.pcw.update(decoded.heatmap_rc, batch["waypoint_rc"], batch["waypoint_visible"])
        if "occupancy_logits" in outputs:
            self.occupancy.update(outputs["occupancy_logits"].detach(), batch["occupancy_target"])
            self.semantic.update(outputs["semantic_logits"].detach(), batch["semantic_target"])

    def compute_and_reset(self, has_maps: bool) -> dict[str, float]:
        metrics = {"pcw": float(self.pcw.compute()["pcw"])}
        if has_maps:
            occ, sem = self.occupancy.compute(), self.semantic.compute()
            metrics.update(
                {
                    "occupancy_iou": float(occ["mean_iou"]),
                    "occupancy_f1": float(occ["mean_f1"]),
                    "semantic_iou": float(sem["mean_iou"]),
                    "semantic_f1": float(sem["mean_f1"]),
                }
            )
        self.occupancy.reset(), self.semantic.reset()
        self.pcw = PCWMeter(self.num_waypoints, self.geometry)
        return metrics


# ---- CM2 training: the steps ---------------------------------------------------------------------------------
def make_loader(
    dataset: torch.utils.data.Dataset,
    config: Any,
    ranks: Ranks,
    start_sample: int,
    device: torch.device | str = "cpu",
) -> torch.utils.data.DataLoader:
    """This rank's batches from ``start_sample`` on, made by ``cm2.train.num_workers`` worker processes (the same
    batches as in this process: the order is the sampler's, each sample a function of its index alone), in pinned
    memory when they go to a GPU (so that ``to_device``'s copies are asynchronous)."""
    seed, tc = int(config.cm2.seed), config.cm2.train
    sampler = ResumableBatchSampler(
        len(dataset), int(tc.batch_size), seed, ranks.rank, ranks.world_size, start_sample=start_sample
    )
    workers = int(tc.num_workers)
    return torch.utils.data.DataLoader(
        dataset,
        batch_sampler=sampler,
        collate_fn=collate,
        num_workers=workers,
        pin_memory=torch.device(device).type == "cuda",
        persistent_workers=workers > 0,
        generator=torch.Generator().manual_seed(seed),
    )


HOST_KEYS = ("instruction_ids", "instruction_mask")  # the text encoder's cache looks them up on the host


def to_device(
    batch: dict[str, torch.Tensor], device: torch.device, channels_last: bool
) -> dict[str, torch.Tensor]:
    """A collated batch on ``device`` (compact: the model widens its uint8 maps there), but for the instruction
    ids and mask, which stay on the host (the text encoder moves them); its maps (4-D) channels_last when the
    model is."""
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    return {
        k: v
        if k in HOST_KEYS
        else v.to(device, non_blocking=True, memory_format=fmt)
        if v.dim() == 4
        else v.to(device, non_blocking=True)
        for k, v in batch.items()
    }


def planned_updates(config: Any, world_size: int, progress: Progress | None = None) -> int:
    """How many updates the training runs. ``cm2.train.batch_size`` is per rank, so an update of ``world_size``
    ranks trains ``batch_size x world_size`` samples: ``habitat_baselines.num_updates`` updates, or, with
    ``cm2.train.num_samples`` set and ``num_updates: -1`` (habitat's convention for a length given another way),
    ``ceil(num_samples / (batch_size x world_size))``: the same samples on any number of GPUs. A run resumed
    (``progress``) trains the samples still missing, at its own number of ranks."""
    hb, tc = config.habitat_baselines, config.cm2.train
    updates, samples = int(hb.num_updates), int(tc.num_samples)
    if (updates > 0) == (samples > 0):
        raise ValueError(
            f"set one training length: habitat_baselines.num_updates ({updates}) or cm2.train.num_samples "
            f"({samples}), the other -1"
        )
    if updates > 0:
        return updates
    per_update = int(tc.batch_size) * world_size
    if progress is None:
        return max(1, math.ceil(samples / per_update))
    return progress.update + max(0, math.ceil((samples - progress.samples_total) / per_update))


def checkpoint_interval(hb: Any, num_updates: int | None = None) -> int:
    """Updates between checkpoints: ``checkpoint_interval``, or ``num_updates / num_checkpoints`` when <= 0
    (``num_updates``: :func:`planned_updates`; None: ``hb.num_updates``)."""
    interval = int(hb.checkpoint_interval)
    if interval <= 0:
        total = int(hb.num_updates) if num_updates is None else num_updates
        interval = max(1, math.ceil(total / max(1, int(hb.num_checkpoints))))
    return interval


class LossReader:
    """The updates' loss terms, kept on the device and read on the host (averaged over ranks: one collective)
    every few updates, so that the updates between two reads queue without waiting for the device.

    ``add(update, losses)`` after each forward; ``read(ranks)`` -> the records {"update", term: value} of every
    update added since the last read (a collective under DDP: every rank reads at the same updates)."""

    def __init__(self) -> None:
        self._updates: list[int] = []
        self._values: list[torch.Tensor] = []
        self._names: list[str] = []

    def add(self, update: int, losses: dict[str, torch.Tensor]) -> None:
        self._names = list(losses)
        self._updates.append(update)
        self._values.append(torch.stack([v.detach().float() for v in losses.values()]))

    @torch.no_grad()
    def read(self, ranks: Ranks) -> list[dict[str, float]]:
        values = torch.stack(self._values)
        if ranks.world_size > 1:
            torch.distributed.all_reduce(values)
            values /= ranks.world_size
        records = [
            {"update": update, **dict(zip(self._names, row))}
            for update, row in zip(self._updates, values.tolist())
        ]
        self._updates, self._values = [], []
        return records


def loss_read_interval(config: Any, device: torch.device) -> int:
    """Updates between host reads of the losses (``cm2.train.loss_read_interval``; 0: 1 on the CPU,
    ``habitat_baselines.log_interval`` elsewhere)."""
    every = int(config.cm2.train.loss_read_interval)
    if every > 0:
        return every
    return 1 if device.type == "cpu" else max(1, int(config.habitat_baselines.log_interval))


def _non_finite(record: dict[str, float]) -> bool:
    return not all(math.isfinite(v) for k, v in record.items() if k != "update")


def train_cm2(config: Any, device: torch.device, ranks: Ranks) -> None:
    """Joint map + path training on ``cm2.data.store_path`` (or on samples made from the ground truth,
    ``cm2.data.source``), resumed from the latest checkpoint if any. One run at a time per checkpoint folder:
    rank 0 holds its lock (a second run gets a clear error; a killed run's lock is taken over)."""
    folder = config.habitat_baselines.checkpoint_folder
    lock = (
        folder_lock(lock_file_of(folder), f"checkpoint folder {folder} (habitat_baselines.checkpoint_folder)")
        if ranks.rank == 0
        else contextlib.nullcontext()
    )
    with lock:
        _train_cm2(config, device, ranks)


def use_deterministic_algorithms(device: torch.device) -> None:
    """torch's deterministic algorithms (``cm2.train.deterministic``); on CUDA with cuBLAS's fixed workspace,
    without which cuBLAS is not deterministic and torch raises at the first matrix product (CUDA's docs)."""
    if device.type == "cuda":
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True)


def _train_cm2(config: Any, device: torch.device, ranks: Ranks) -> None:
    hb, tc = config.habitat_baselines, config.cm2.train
    seed_everything(int(config.cm2.seed) + ranks.rank)
    if tc.deterministic:
        use_deterministic_algorithms(device)
    model = CM2(model_config(config.cm2)).to(device)
    if tc.channels_last:
        model = model.to(memory_format=torch.channels_last)
    criterion = CM2Loss(loss_config(config.cm2)).to(device)
    train_dtype = resolve_precision(tc.precision, device, "cm2.train.precision")
    logger.info(f"training CM2 in {train_dtype} (cm2.train.precision={tc.precision!r})")
    scaler = grad_scaler(train_dtype, device)
    geometry = check_sensor_geometry(config)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=tc.lr, weight_decay=tc.weight_decay)
    if data_source(config.cm2) == "ground_truth":
        dataset: torch.utils.data.Dataset = GroundTruthSampleDataset(config, geometry, model.config.variant)
    else:
        dataset = CM2SampleDataset(config.cm2.data.store_path, geometry, model.config.variant)
        check_store_for_training(config, config.cm2.data.store_path)
    progress = resume(hb.checkpoint_folder, model, optimizer, ranks, scaler)
    if tc.init_from and progress.update == 0:  # a resumed run already has its own weights
        parts = warm_start(model, str(tc.init_from))
        logger.info(
            f"warm start from {tc.init_from}: {', '.join(parts['loaded'])} loaded; "
            f"{', '.join(parts['kept']) or 'nothing'} initialised afresh"
        )
    loss_log = LossLog(hb.tensorboard_dir, progress.update, ranks)
    saver = CheckpointWriter(config, model, optimizer, ranks, progress, scaler)
    ddp_model: torch.nn.Module = model
    if ranks.world_size > 1:
        # device_ids=None: the batch is already on the device, and DDP would move the host-kept ids too.
        ddp_model = DistributedDataParallel(model, device_ids=None)
    loader = make_loader(dataset, config, ranks, progress.samples_seen, device)
    num_updates = planned_updates(config, ranks.world_size, progress)
    interval, batch_size = checkpoint_interval(hb, num_updates), int(tc.batch_size)
    log_every, image_every = max(1, int(hb.log_interval)), int(tc.image_interval)
    resume_every = int(tc.resume_interval)
    meters = TrainMeters(model.config.num_waypoints, geometry)

    reader, read_every = LossReader(), loss_read_interval(config, device)

    model.train()
    t0, samples_since_t0 = time.time(), 0
    bar = tqdm.tqdm(
        total=num_updates, initial=progress.update, desc="cm2", dynamic_ncols=True, disable=ranks.rank != 0
    )
    with open_writer(config, ranks) as writer:
        batches = iter(loader)
        for update in range(progress.update, num_updates):
            batch = to_device(next(batches), device, bool(tc.channels_last))
            with autocast(train_dtype, device):
                outputs = ddp_model(batch)
            outputs = {k: v.float() for k, v in outputs.items()}  # losses and metrics in fp32
            losses = criterion(outputs, batch)
            reader.add(update, losses)
            checkpoint_due = (update + 1) % interval == 0 or update + 1 == num_updates
            resume_due = resume_every > 0 and (update + 1) % resume_every == 0
            log_due = (update + 1) % log_every == 0 or update + 1 == num_updates
            records: list[dict[str, float]] = []
            if (update + 1) % read_every == 0 or checkpoint_due or resume_due or log_due:
                # Before the step: a non-finite loss of this very update has stepped nothing yet.
                records = reader.read(ranks)
                bad = next((r for r in records if _non_finite(r)), None)
                if bad is not None:
                    terms = {k: round(v, 4) for k, v in bad.items() if k != "update"}
                    if bad["update"] == update:  # the state before this update, for inspection / resume
                        path = saver.save(update, progress.samples_seen, progress.samples_total)
                        saved = f"state saved as {path}"
                    else:  # later updates have stepped on it: the folder's last checkpoint is the good state
                        saved = (
                            f"updates {bad['update']} to {update - 1} stepped on it, so resume from the last "
                            "checkpoint"
                        )
                    raise NonFiniteLossError(
                        f"non-finite CM2 loss at update {bad['update']} (terms {terms}); {saved}. "
                        "Lower cm2.train.lr or check the data."
                    )
            optimizer.zero_grad(set_to_none=True)
            # One backward pass through map + path predictors: L = l_wp L_wp + l_m L_m (scaled for fp16 only).
            scaler.scale(losses["loss"]).backward()
            if tc.max_grad_norm > 0:
                scaler.unscale_(optimizer)
                torch.nn.utils.clip_grad_norm_(params, tc.max_grad_norm)
            scaler.step(optimizer)
            scaler.update()
            progress.samples_seen += batch_size
            progress.samples_total += batch_size * ranks.world_size
            samples_since_t0 += batch_size * ranks.world_size

            meters.update(outputs, batch)
            if ranks.rank == 0:
                for record in records:
                    loss_log.append(record)
                    for k, v in record.items():
                        if k != "update":
                            writer.add_scalar(f"train/{k}", v, record["update"])
                if log_due:
                    metrics = meters.compute_and_reset("occupancy_logits" in outputs)
                    metrics["samples_per_s"] = samples_since_t0 / max(time.time() - t0, 1e-9)
                    for k, v in metrics.items():
                        writer.add_scalar(f"train/{k}", v, update)
                    bar.set_postfix(loss=f"{records[-1]['loss']:.3f}", pcw=f"{metrics['pcw']:.2f}")
                if image_every > 0 and update % image_every == 0:
                    image = training_example_image(batch, outputs, geometry)
                    writer.add_image("train/example", image, update, dataformats="HWC")
            bar.update(1)
            if checkpoint_due:
                saver.save(update + 1, progress.samples_seen, progress.samples_total)
            elif resume_due:
                saver.save_resume_point(update + 1, progress.samples_seen, progress.samples_total)
    bar.close()


__all__ = [
    "NonFiniteLossError",
    "Ranks",
    "make_loader",
    "planned_updates",
    "to_device",
    "train_cm2",
    "train_segmenter",
]
