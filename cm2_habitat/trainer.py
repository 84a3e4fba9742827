"""The "cm2" habitat-baselines trainer: segmenter pretraining, data collection, joint map + path training,
evaluation and leaderboard inference.

``python -m habitat_baselines.run --config-name=cm2`` trains (stage ``cm2.stage``: segmenter | collect | cm2),
``habitat_baselines.evaluate=True`` evaluates one checkpoint or every checkpoint of a folder, and with
``cm2.inference.enabled=True`` writes the VLN-CE leaderboard file. This class only picks the device, sets up
torch.distributed and dispatches; the loops live in :mod:`cm2_habitat.training`, :mod:`cm2_habitat.data.collect`,
:mod:`cm2_habitat.evaluation` and :mod:`cm2_habitat.inference`.
"""

from __future__ import annotations

import os
from typing import Any

import torch
from habitat_baselines.common.base_trainer import BaseTrainer
from habitat_baselines.common.baseline_registry import baseline_registry
from habitat_baselines.rl.ddppo.ddp_utils import get_distrib_size, init_distrib_slurm

from cm2_habitat.config_checks import check_cm2_config
from cm2_habitat.configs import STAGES, data_source
from cm2_habitat.data.collect import collect_frames, collect_training_data
from cm2_habitat.evaluation import evaluate_checkpoints
from cm2_habitat.inference import run_inference
from cm2_habitat.local_ranks import local_process_count, run_local_ranks
from cm2_habitat.training import Ranks, train_cm2, train_segmenter
from habitat_extensions.registration import register_all as register_habitat_extensions


@baseline_registry.register_trainer(name="cm2")
class CM2Trainer(BaseTrainer):
    supported_tasks = ["VLN-v0"]

    def __init__(self, config: Any) -> None:
        super().__init__()
        if "cm2" not in config:
            raise KeyError("the config has no 'cm2' node: add '- /cm2: cm2_config_base' to its defaults list")
        check_cm2_config(config.cm2)  # unknown keys and out-of-range values stop here, before any work
        self.config = config
        self.ranks = Ranks()
        self.local_rank = 0
        self.device = torch.device("cpu")

    @property
    def cm2(self) -> Any:
        return self.config.cm2

    def _setup_device(self) -> None:
        if torch.cuda.is_available():
            gpu = self.local_rank if self.ranks.world_size > 1 else self.config.habitat_baselines.torch_gpu_id
            self.device = torch.device("cuda", gpu)
            torch.cuda.set_device(self.device)
        else:
            self.device = torch.device("cpu")

    def _init_distributed(self) -> None:
        """torch.distributed from torchrun (LOCAL_RANK/RANK/WORLD_SIZE) or SLURM variables, as DD-PPO does."""
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            # A local rank (cm2_habitat.local_ranks) that joined its group before this trainer was built.
            self.local_rank = int(os.environ.get("LOCAL_RANK", 0))
            self.ranks = Ranks(torch.distributed.get_rank(), torch.distributed.get_world_size())
            return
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
        self.ranks = Ranks(torch.distributed.get_rank(), torch.distributed.get_world_size())

    # ---- entry points ------------------------------------------------------------------------------------
    def train(self) -> None:
        stage = self.cm2.stage
        if stage not in STAGES:
            raise ValueError(f"cm2.stage must be one of {STAGES}, got {stage!r}")
        if stage == "segmenter":
            collect_frames(self.config)
            self._setup_device()
            train_segmenter(self.config, self.device)
        elif stage == "collect":
            collect_training_data(self.config)
        else:  # cm2 (collect what is missing, then train) | train
            self._init_distributed()
            if self.ranks.rank == 0 and stage == "cm2" and data_source(self.cm2) == "store":
                collect_training_data(self.config)  # no-op when the store is complete
            if self.ranks.world_size > 1:
                torch.distributed.barrier()
            self._setup_device()
            train_cm2(self.config, self.device, self.ranks)
            if self.ranks.world_size > 1:
                torch.distributed.barrier()
                torch.distributed.destroy_process_group()

    def eval(self) -> None:
        # Under torchrun / SLURM every rank evaluates its share of the episodes; rank 0 writes the results.
        # Started alone on a CPU-only machine it starts such ranks itself (cm2.eval.processes).
        processes = local_process_count(self.config)
        if processes > 1:
            run_local_ranks(evaluate_as_rank, self.config, processes)
            return
        self._init_distributed()
        self._setup_device()
        if self.cm2.inference.enabled:
            run_inference(self.config, self.device)
        else:
            evaluate_checkpoints(self.config, self.device)
        if self.ranks.world_size > 1:
            torch.distributed.barrier()
            torch.distributed.destroy_process_group()


def evaluate_as_rank(config: Any) -> None:
    """One local rank of :meth:`CM2Trainer.eval` (:func:`~cm2_habitat.local_ranks.run_local_ranks`), in a
    spawned process: the Habitat extensions' registrations come first (CM2's own come with this module's
    imports)."""
    register_habitat_extensions()
    CM2Trainer(config).eval()


__all__ = ["CM2Trainer", "evaluate_as_rank"]
