"""The "cm2" habitat-baselines trainer: segmenter pretraining, data collection, joint map + path training,
evaluation and leaderboard inference.

``python -m habitat_baselines.run --config-name=cm2`` trains (stage ``cm2.stage``: segmenter | collect | cm2),
``habitat_baselines.evaluate=True`` evaluates one checkpoint or every checkpoint of a folder, and with
``cm2.inference.enabled=True`` writes the VLN-CE leaderboard file.
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tqdm
from habitat import logger
from habitat_baselines.common.base_trainer import BaseTrainer
from habitat_baselines.common.baseline_registry import baseline_registry
from habitat_baselines.common.tensorboard_utils import TensorboardWriter, get_writer
from habitat_baselines.rl.ddppo.ddp_utils import get_distrib_size, init_distrib_slurm, rank0_only
from habitat_baselines.utils.common import get_checkpoint_id
from omegaconf import OmegaConf

from habitat_extensions.utils import atomic_path, atomic_write_text

CHECKPOINT_KEYS = ("state_dict", "config", "extra_state")


# ---- checkpoints -------------------------------------------------------------------------------------------
def atomic_torch_save(obj: Any, path: str | Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def load_checkpoint_file(path: str) -> dict:
    """A CM2 checkpoint, with an error that names the file and what is wrong with it."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint {path!r} does not exist")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:
        raise ValueError(f"checkpoint {path!r} is not a readable torch checkpoint: {err}") from err
    if not isinstance(checkpoint, dict) or any(k not in checkpoint for k in CHECKPOINT_KEYS):
        have = sorted(checkpoint) if isinstance(checkpoint, dict) else type(checkpoint).__name__
        raise ValueError(
            f"checkpoint {path!r} is not a CM2 checkpoint: needs keys {CHECKPOINT_KEYS}, has {have}"
        )
    return checkpoint


def model_from_checkpoint(path: str) -> Any:
    """The eval-mode :class:`~cm2_habitat.models.CM2` of a checkpoint, built with the checkpoint's own
    ``cm2.model`` settings (for offline analysis: map metrics, figures)."""
    from cm2_habitat.configs import model_config
    from cm2_habitat.models import CM2

    checkpoint = load_checkpoint_file(path)
    model = CM2(model_config(OmegaConf.create(checkpoint["config"]["cm2"])))
    model.load_state_dict(checkpoint["state_dict"])
    return model.eval()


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


def rng_state() -> dict:
    # The legacy global numpy RNG is what third-party code draws from, so it is the state to keep.
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}  # noqa: NPY002
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])  # noqa: NPY002
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _append_jsonl(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def _truncate_jsonl(path: Path, max_update: int) -> None:
    """Drop log lines past the checkpoint a run resumes from (they are recomputed)."""
    if not path.is_file():
        return
    keep = [
        line for line in path.read_text().splitlines() if line and json.loads(line)["update"] <= max_update
    ]
    atomic_write_text(path, "".join(line + "\n" for line in keep))


class NonFiniteLossError(FloatingPointError):
    pass


@baseline_registry.register_trainer(name="cm2")
class CM2Trainer(BaseTrainer):
    supported_tasks = ["VLN-v0"]

    def __init__(self, config: Any) -> None:
        super().__init__()
        if "cm2" not in config:
            raise KeyError("the config has no 'cm2' node: add '- /cm2: cm2_config_base' to its defaults list")
        self.config = config
        self.flush_secs = 30
        self.world_rank, self.world_size, self.local_rank = 0, 1, 0
        self.device = torch.device("cpu")

    # ---- helpers -----------------------------------------------------------------------------------------
    @property
    def cm2(self) -> Any:
        return self.config.cm2

    def _setup_device(self) -> None:
        if torch.cuda.is_available():
            gpu = self.local_rank if self.world_size > 1 else self.config.habitat_baselines.torch_gpu_id
            self.device = torch.device("cuda", gpu)
            torch.cuda.set_device(self.device)
        else:
            self.device = torch.device("cpu")

    def _init_distributed(self) -> None:
        """torch.distributed from torchrun (LOCAL_RANK/RANK/WORLD_SIZE) or SLURM variables, as DD-PPO does."""
        _, _, world_size = get_distrib_size()
        if world_size <= 1:
            return
        backend = self.cm2.train.ddp_backend
        if backend == "auto":
            backend = "nccl" if torch.cuda.is_available() else "gloo"
        # init_distrib_slurm reads MAIN_ADDR / MAIN_PORT; map torchrun's names so either launcher works.
        if "MAIN_ADDR" not in os.environ and "MASTER_ADDR" in os.environ:
            os.environ["MAIN_ADDR"] = os.environ["MASTER_ADDR"]
        if "MAIN_PORT" not in os.environ and "MASTER_PORT" in os.environ:
            os.environ["MAIN_PORT"] = str(int(os.environ["MASTER_PORT"]) + 1)
        os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
        os.environ.setdefault("NCCL_SOCKET_IFNAME", "lo")
        self.local_rank, _ = init_distrib_slurm(backend)
        self.world_rank = torch.distributed.get_rank()
        self.world_size = torch.distributed.get_world_size()

    def _seed(self, offset: int = 0) -> None:
        seed = int(self.cm2.seed) + offset
        random.seed(seed)
        np.random.seed(seed)  # noqa: NPY002
        torch.manual_seed(seed)

    def _writer(self) -> TensorboardWriter:
        if self.world_rank != 0:
            return TensorboardWriter("")  # a no-op writer on other ranks
        os.makedirs(self.config.habitat_baselines.tensorboard_dir, exist_ok=True)
        return get_writer(self.config, flush_secs=self.flush_secs)

    # ---- entry points ------------------------------------------------------------------------------------
    def train(self) -> None:
        stage = self.cm2.stage
        if stage == "segmenter":
            from cm2_habitat.data.collect import collect_frames

            collect_frames(self.config)
            self.train_segmenter()
        elif stage == "collect":
            from cm2_habitat.data.collect import collect_training_data

            collect_training_data(self.config)
        elif stage in ("cm2", "train"):
            self._init_distributed()
            if self.world_rank == 0 and stage == "cm2":
                from cm2_habitat.data.collect import collect_training_data

                collect_training_data(self.config)  # no-op when the store is complete
            if self.world_size > 1:
                torch.distributed.barrier()
            self.train_cm2()
        else:
            from cm2_habitat.configs import STAGES

            raise ValueError(f"cm2.stage must be one of {STAGES}, got {stage!r}")

    def eval(self) -> None:
        from cm2_habitat.evaluation import evaluate_checkpoints, run_inference

        self._setup_device()
        if self.cm2.inference.enabled:
            run_inference(self.config, self.device)
        else:
            evaluate_checkpoints(self.config, self.device)

    # ---- segmenter pretraining ---------------------------------------------------------------------------
    def train_segmenter(self) -> None:
        from cm2_habitat.data.frames import FrameDataset
        from cm2_habitat.models import RGBSegmentationUNet
        from cm2_habitat.models.precision import autocast, resolve_precision

        self._setup_device()
        self._seed()
        seg = self.cm2.segmenter
        dataset = FrameDataset(seg.frames_path, use_depth=seg.use_depth, downsample=seg.input_downsample)
        net = RGBSegmentationUNet(use_depth=seg.use_depth, widths=tuple(seg.widths)).to(self.device)
        optimizer = torch.optim.Adam(net.parameters(), lr=seg.lr)
        train_dtype = resolve_precision(self.cm2.train.precision, self.device, "cm2.train.precision")
        generator = torch.Generator().manual_seed(int(self.cm2.seed))
        with self._writer() as writer:
            for update in tqdm.trange(int(seg.num_updates), desc="segmenter", dynamic_ncols=True):
                idx = torch.randint(len(dataset), (int(seg.batch_size),), generator=generator).tolist()
                images, labels = dataset.batch(idx)
                with autocast(train_dtype, self.device):
                    logits = net(images.to(self.device))
                logits = logits.float()
                loss = torch.nn.functional.cross_entropy(logits, labels.to(self.device))
                if not torch.isfinite(loss):
                    raise NonFiniteLossError(f"segmenter loss is {loss.item()} at update {update}")
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                if update % max(1, self.config.habitat_baselines.log_interval) == 0:
                    accuracy = (logits.argmax(1) == labels.to(self.device)).float().mean().item()
                    writer.add_scalar("segmenter/loss", loss.item(), update)
                    writer.add_scalar("segmenter/pixel_accuracy", accuracy, update)
        atomic_torch_save(
            {
                "state_dict": net.state_dict(),
                "use_depth": bool(seg.use_depth),
                "widths": list(seg.widths),
                "num_updates": int(seg.num_updates),
            },
            seg.checkpoint,
        )
        logger.info(f"segmenter saved to {seg.checkpoint}")

    # ---- CM2 training ------------------------------------------------------------------------------------
    def _build_model(self):
        from cm2_habitat.configs import loss_config, model_config
        from cm2_habitat.models import CM2, CM2Loss

        model = CM2(model_config(self.cm2)).to(self.device)
        return model, CM2Loss(loss_config(self.cm2)).to(self.device)

    def save_checkpoint(self, file_name: str, state: dict) -> str:
        path = os.path.join(self.config.habitat_baselines.checkpoint_folder, file_name)
        atomic_torch_save(state, path)
        return path

    def train_cm2(self) -> None:
        from torch.nn.parallel import DistributedDataParallel

        from cm2_habitat.data.dataset import CM2SampleDataset, ResumableBatchSampler, collate
        from cm2_habitat.models import ConfusionMatrix, PCWMeter, decode_waypoints
        from cm2_habitat.models.precision import autocast, resolve_precision
        from habitat_extensions.conventions import NUM_OCCUPANCY_CLASSES
        from habitat_extensions.semantics import NUM_CM2_CLASSES

        hb, tc = self.config.habitat_baselines, self.cm2.train
        self._setup_device()
        self._seed(self.world_rank)
        if tc.deterministic:
            torch.use_deterministic_algorithms(True)
        model, criterion = self._build_model()
        train_dtype = resolve_precision(tc.precision, self.device, "cm2.train.precision")
        logger.info(f"training CM2 in {train_dtype} (cm2.train.precision={tc.precision!r})")
        geometry, variant = model.config.geometry, model.config.variant
        params = [p for p in model.parameters() if p.requires_grad]
        optimizer = torch.optim.Adam(params, lr=tc.lr, weight_decay=tc.weight_decay)
        dataset = CM2SampleDataset(self.cm2.data.store_path, geometry, variant)

        start_update, samples_seen = 0, 0
        checkpoints = list_checkpoints(hb.checkpoint_folder)
        next_ckpt_id = 0
        if checkpoints:
            resume = load_checkpoint_file(checkpoints[-1])
            model.load_state_dict(resume["state_dict"])
            optimizer.load_state_dict(resume["optimizer"])
            extra = resume["extra_state"]
            start_update, samples_seen = int(extra["update"]), int(extra["samples_seen"])
            next_ckpt_id = int(extra["checkpoint_id"]) + 1
            rng = extra["rng"]
            set_rng_state(
                rng[self.world_rank] if isinstance(rng, list) and len(rng) > self.world_rank else rng
            )
            logger.info(f"resuming from {checkpoints[-1]} at update {start_update}")
        log_path = Path(hb.tensorboard_dir) / "losses.jsonl"
        if self.world_rank == 0:
            log_path.parent.mkdir(parents=True, exist_ok=True)
            _truncate_jsonl(log_path, start_update - 1)

        ddp_model = model
        if self.world_size > 1:
            ddp_model = DistributedDataParallel(
                model, device_ids=[self.device] if self.device.type == "cuda" else None
            )
        sampler = ResumableBatchSampler(
            len(dataset),
            int(tc.batch_size),
            int(self.cm2.seed),
            self.world_rank,
            self.world_size,
            start_sample=samples_seen,
        )
        loader = torch.utils.data.DataLoader(
            dataset,
            batch_sampler=sampler,
            collate_fn=collate,
            num_workers=int(tc.num_workers),
            generator=torch.Generator().manual_seed(int(self.cm2.seed)),
        )
        num_updates = int(hb.num_updates)
        interval = int(hb.checkpoint_interval)
        if interval <= 0:
            interval = max(1, math.ceil(num_updates / max(1, int(hb.num_checkpoints))))
        occ_cm, sem_cm = ConfusionMatrix(NUM_OCCUPANCY_CLASSES), ConfusionMatrix(NUM_CM2_CLASSES)
        pcw = PCWMeter(model.config.num_waypoints, geometry)

        def state(update: int, ckpt_id: int) -> dict:
            rngs: Any = rng_state()
            if self.world_size > 1:
                gathered: list[Any] = [None] * self.world_size
                torch.distributed.all_gather_object(gathered, rngs)
                rngs = gathered
            return {
                "state_dict": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "config": OmegaConf.to_container(self.config, resolve=True),
                "extra_state": {
                    "update": update,
                    "samples_seen": samples_seen,
                    "checkpoint_id": ckpt_id,
                    "rng": rngs,
                    "world_size": self.world_size,
                    "time": time.time(),
                },
            }

        def checkpoint(update: int) -> None:
            nonlocal next_ckpt_id
            st = state(update, next_ckpt_id)  # collective on every rank
            if self.world_rank == 0:
                self.save_checkpoint(f"ckpt.{next_ckpt_id}.pth", st)
            next_ckpt_id += 1

        model.train()
        t0, samples_t0 = time.time(), 0
        progress = tqdm.tqdm(
            total=num_updates,
            initial=start_update,
            desc="cm2",
            dynamic_ncols=True,
            disable=self.world_rank != 0,
        )
        with self._writer() as writer:
            batches = iter(loader)
            for update in range(start_update, num_updates):
                batch = {k: v.to(self.device, non_blocking=True) for k, v in next(batches).items()}
                with autocast(train_dtype, self.device):
                    outputs = ddp_model(batch)
                outputs = {k: v.float() for k, v in outputs.items()}  # losses and metrics in fp32
                losses = criterion(outputs, batch)
                loss = losses["loss"]
                finite = torch.isfinite(loss).float()
                if self.world_size > 1:
                    torch.distributed.all_reduce(finite, op=torch.distributed.ReduceOp.MIN)
                if finite.item() < 1:
                    checkpoint(
                        update
                    )  # the state before this update, for inspection / resume with other settings
                    terms = {k: round(float(v.detach()), 4) for k, v in losses.items()}
                    raise NonFiniteLossError(
                        f"non-finite CM2 loss at update {update} (terms {terms}); state saved as checkpoint "
                        f"{next_ckpt_id - 1} in {hb.checkpoint_folder}. Lower cm2.train.lr or check the data."
                    )
                optimizer.zero_grad(set_to_none=True)
                loss.backward()  # one backward pass through map + path predictors: L = l_wp L_wp + l_m L_m
                if tc.max_grad_norm > 0:
                    torch.nn.utils.clip_grad_norm_(params, tc.max_grad_norm)
                optimizer.step()
                samples_seen += int(tc.batch_size)
                samples_t0 += int(tc.batch_size) * self.world_size

                with torch.no_grad():
                    values = torch.stack([v.detach().float() for v in losses.values()])
                    if self.world_size > 1:
                        torch.distributed.all_reduce(values)
                        values /= self.world_size
                    record = {"update": update, **{k: float(v) for k, v in zip(losses, values.tolist())}}
                    decoded = decode_waypoints(outputs["waypoint_heatmaps"].detach(), geometry)
                    pcw.update(
                        decoded.heatmap_rc.cpu(), batch["waypoint_rc"].cpu(), batch["waypoint_visible"].cpu()
                    )
                    if "occupancy_logits" in outputs:
                        occ_cm.update(outputs["occupancy_logits"].detach(), batch["occupancy_target"])
                        sem_cm.update(outputs["semantic_logits"].detach(), batch["semantic_target"])
                if self.world_rank == 0:
                    _append_jsonl(log_path, record)
                    for k, v in record.items():
                        if k != "update":
                            writer.add_scalar(f"train/{k}", v, update)
                    log_now = (update + 1) % max(1, int(hb.log_interval)) == 0 or update + 1 == num_updates
                    if log_now:
                        metrics = {"pcw": float(pcw.compute()["pcw"])}
                        if "occupancy_logits" in outputs:
                            occ, sem = occ_cm.compute(), sem_cm.compute()
                            metrics.update(
                                {
                                    "occupancy_iou": float(occ["mean_iou"]),
                                    "occupancy_f1": float(occ["mean_f1"]),
                                    "semantic_iou": float(sem["mean_iou"]),
                                    "semantic_f1": float(sem["mean_f1"]),
                                }
                            )
                        occ_cm.reset(), sem_cm.reset()
                        pcw = PCWMeter(model.config.num_waypoints, geometry)
                        elapsed = max(time.time() - t0, 1e-9)
                        metrics["samples_per_s"] = samples_t0 / elapsed
                        for k, v in metrics.items():
                            writer.add_scalar(f"train/{k}", v, update)
                        progress.set_postfix(loss=f"{record['loss']:.3f}", pcw=f"{metrics['pcw']:.2f}")
                    if tc.image_interval > 0 and update % int(tc.image_interval) == 0:
                        from cm2_habitat.evaluation import training_example_image

                        writer.add_image(
                            "train/example",
                            training_example_image(batch, outputs, geometry),
                            update,
                            dataformats="HWC",
                        )
                progress.update(1)
                if (update + 1) % interval == 0 or update + 1 == num_updates:
                    checkpoint(update + 1)
        progress.close()
        if self.world_size > 1:
            torch.distributed.barrier()
            torch.distributed.destroy_process_group()


__all__ = ["CM2Trainer", "NonFiniteLossError", "list_checkpoints", "load_checkpoint_file", "rank0_only"]
