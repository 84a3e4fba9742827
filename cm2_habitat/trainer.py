"""The "cm2" habitat-baselines trainer: segmenter pretraining, data collection, joint map + path training,
evaluation and leaderboard inference.

``python -m habitat_baselines.run --config-name=cm2`` trains (stage ``cm2.stage``: segmenter | collect | cm2),
``habitat_baselines.evaluate=True`` evaluates one checkpoint or every checkpoint of a folder, and with
``cm2.inference.enabled=True`` writes the VLN-CE leaderboard file. This class only picks the device, sets up
torch.distributed and dispatches; the loops live in :mod:`cm2_habitat.training`, :mod:`cm2_habitat.data.collect`,
:mod:`cm2_habitat.evaluation` and :mod:`cm2_habitat.inference`.
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Callable, Mapping
from datetime import timedelta
from typing import Any

import torch
from habitat import logger
from habitat.config import read_write
from habitat_baselines.common.base_trainer import BaseTrainer
from habitat_baselines.common.baseline_registry import baseline_registry
from habitat_baselines.rl.ddppo.ddp_utils import (
    DEFAULT_MAIN_ADDR,
    DEFAULT_PORT,
    DEFAULT_PORT_RANGE,
    get_distrib_size,
    get_ifname,
)

from cm2_habitat.config_checks import check_cm2_config
from cm2_habitat.configs import STAGES, data_source
from cm2_habitat.data.collect import collect_frames, collect_training_data
from cm2_habitat.data.ground_truth import cached_reference_poses
from cm2_habitat.evaluation import evaluate_checkpoints
from cm2_habitat.inference import run_inference
from cm2_habitat.local_ranks import EXCHANGE_TIMEOUT, local_process_count, run_local_ranks
from cm2_habitat.training import Ranks, planned_updates, train_cm2, train_segmenter
from habitat_extensions.registration import register_all as register_habitat_extensions

# How long the other ranks of a launched run wait for rank 0 to prepare the training data (fill the sample store,
# replay the ground-truth poses into their cache) before the process group exists: on MP3D that takes hours, and
# torch's collectives would time out after 10 min (NCCL) or 30 (gloo).
COLLECTION_WAIT = timedelta(days=7)
_COLLECTED_KEY = "cm2/training_data"  # rank 0 sets it on the rendezvous store: "ok" or its error
_LOOPBACK = ("127.0.0.1", "localhost", "::1")
_STORE_TIMEOUT = timedelta(minutes=5)  # TCPStore's default, as in habitat's init_distrib_slurm


def first_slurm_host(nodelist: str) -> str:
    """The first host of a SLURM node list: ``"gpu[07-09,12],cpu1"`` -> ``"gpu07"``."""
    match = re.match(r"([^,\[]+)(?:\[([^\]]+)\])?([^,]*)", nodelist.strip())
    if match is None or not match.group(1):
        raise ValueError(f"SLURM_JOB_NODELIST {nodelist!r} is not a SLURM node list")
    prefix, ranges, suffix = match.groups()
    first = ranges.split(",")[0].split("-")[0] if ranges else ""
    return f"{prefix}{first}{suffix}"


def rendezvous_environment(env: Mapping[str, str]) -> dict[str, str]:
    """The variables to add to ``env`` (the process environment) before habitat's rendezvous: MAIN_ADDR /
    MAIN_PORT from torchrun's MASTER_ADDR / MASTER_PORT or, under SLURM on several nodes, the job's first host;
    and a loopback socket interface only when every rank runs on this host. Elsewhere habitat's own detection
    (``get_ifname``, the default route's interface) picks it."""
    out: dict[str, str] = {}
    if "MAIN_ADDR" not in env:
        if "MASTER_ADDR" in env:
            out["MAIN_ADDR"] = env["MASTER_ADDR"]
        elif (
            "SLURM_JOB_NODELIST" in env
            and int(env.get("SLURM_JOB_NUM_NODES", env.get("SLURM_NNODES", 1))) > 1
        ):
            out["MAIN_ADDR"] = first_slurm_host(env["SLURM_JOB_NODELIST"])
    if "MAIN_PORT" not in env and "MASTER_PORT" in env:
        out["MAIN_PORT"] = str(int(env["MASTER_PORT"]) + 1)  # torchrun's own store holds MASTER_PORT
    if out.get("MAIN_ADDR", env.get("MAIN_ADDR", DEFAULT_MAIN_ADDR)) in _LOOPBACK:
        for name in ("GLOO_SOCKET_IFNAME", "NCCL_SOCKET_IFNAME"):
            if name not in env:
                out[name] = "lo"
    return out


def init_distributed(
    backend: str, timeout: timedelta | None = None, before_group: Callable[[], Any] | None = None
) -> int:
    """habitat's ``init_distrib_slurm`` (same variables, port and TCPStore rendezvous) with a collective
    ``timeout`` (None: torch's default) and, when given, ``before_group`` run on rank 0 before the process group
    exists: the other ranks wait for it on the rendezvous store (up to :data:`COLLECTION_WAIT`, not a
    collective's timeout) and fail with rank 0's error if it fails. Returns the local rank."""
    os.environ.update(rendezvous_environment(os.environ))
    for name in ("GLOO_SOCKET_IFNAME", "NCCL_SOCKET_IFNAME"):
        if name not in os.environ:
            os.environ[name] = get_ifname()
    local_rank, rank, world_size = get_distrib_size()
    port = int(os.environ.get("MAIN_PORT", DEFAULT_PORT))
    if os.environ.get("SLURM_JOB_ID") is not None:
        port += int(os.environ["SLURM_JOB_ID"]) % int(os.environ.get("MAIN_PORT_RANGE", DEFAULT_PORT_RANGE))
    addr = os.environ.get("MAIN_ADDR", DEFAULT_MAIN_ADDR)
    # The store's own timeout (connecting, waiting for a key) is TCPStore's default unless ranks wait on it.
    waits = COLLECTION_WAIT if before_group is not None else _STORE_TIMEOUT
    store = torch.distributed.TCPStore(addr, port, world_size, rank == 0, timeout=waits)
    if before_group is not None:
        if rank == 0:
            try:
                before_group()
            except BaseException as err:
                store.set(_COLLECTED_KEY, f"{type(err).__name__}: {err}")
                # This process hosts the store: stay until the others have read why (or a minute passed).
                with contextlib.suppress(RuntimeError):
                    store.wait(
                        [f"{_COLLECTED_KEY}/read/{r}" for r in range(1, world_size)], timedelta(minutes=1)
                    )
                raise
            store.set(_COLLECTED_KEY, "ok")
        else:
            logger.info(f"rank {rank}: waiting for rank 0 to prepare the training data")
            store.wait([_COLLECTED_KEY])
            outcome = store.get(_COLLECTED_KEY).decode()
            store.set(f"{_COLLECTED_KEY}/read/{rank}", "1")
            if outcome != "ok":
                raise RuntimeError(
                    "rank 0 failed to prepare the training data (cm2.data.store_path or "
                    f"cm2.data.ground_truth_cache): {outcome}"
                )
    kwargs = {} if timeout is None else {"timeout": timeout}
    torch.distributed.init_process_group(backend, store=store, rank=rank, world_size=world_size, **kwargs)
    return local_rank


def launched_rank() -> int:
    """This process's global rank under torchrun / SLURM (0 when not launched)."""
    return get_distrib_size()[1]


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
        """This rank's GPU (its local rank, wrapped onto the visible GPUs: local ranks of one machine may share
        one), else ``habitat_baselines.torch_gpu_id``; habitat-sim renders on the same GPU, as habitat's DD-PPO
        trainer sets it."""
        if not torch.cuda.is_available():
            self.device = torch.device("cpu")
            return
        if self.ranks.world_size > 1:
            gpu = self.local_rank % max(1, torch.cuda.device_count())
            with read_write(self.config):
                self.config.habitat_baselines.torch_gpu_id = gpu
                self.config.habitat.simulator.habitat_sim_v0.gpu_device_id = gpu
        else:
            gpu = int(self.config.habitat_baselines.torch_gpu_id)
        self.device = torch.device("cuda", gpu)
        torch.cuda.set_device(self.device)

    def _init_distributed(
        self,
        backend: str | None = None,
        timeout: timedelta | None = None,
        before_group: Callable[[], Any] | None = None,
    ) -> None:
        """torch.distributed from torchrun (LOCAL_RANK/RANK/WORLD_SIZE) or SLURM variables, as DD-PPO does
        (:func:`init_distributed`); ``backend`` None: ``cm2.train.ddp_backend``. Without a launcher,
        ``before_group`` just runs."""
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            # A local rank (cm2_habitat.local_ranks) that joined its group before this trainer was built.
            self.local_rank = int(os.environ.get("LOCAL_RANK", 0))
            self.ranks = Ranks(torch.distributed.get_rank(), torch.distributed.get_world_size())
            return
        _, _, world_size = get_distrib_size()
        if world_size <= 1:
            if before_group is not None:
                before_group()
            return
        backend = backend or self.cm2.train.ddp_backend
        if backend == "auto":
            backend = "nccl" if torch.cuda.is_available() else "gloo"
        self.local_rank = init_distributed(backend, timeout, before_group)
        self.ranks = Ranks(torch.distributed.get_rank(), torch.distributed.get_world_size())

    # ---- entry points ------------------------------------------------------------------------------------
    def train(self) -> None:
        stage = self.cm2.stage
        if stage not in STAGES:
            raise ValueError(f"cm2.stage must be one of {STAGES}, got {stage!r}")
        if stage in ("segmenter", "collect"):
            # One process's work (it writes one store / one file): under a launcher rank 0 does it alone.
            if launched_rank() != 0:
                logger.info(
                    f"cm2.stage={stage} runs on rank 0 alone; rank {launched_rank()} has nothing to do"
                )
                return
            if stage == "segmenter":
                collect_frames(self.config)
                self._setup_device()
                train_segmenter(self.config, self.device)
            else:
                collect_training_data(self.config)
            return
        # cm2: collect what is missing, then train; train: train on the existing store only. What one process
        # prepares for all runs on rank 0 before the process group exists, so that no collective waits through it.
        planned_updates(self.config, 1)  # one training length is set, before any work
        source = data_source(self.cm2)
        prepare: Callable[[], Any] | None = None
        if stage == "cm2" and source == "store":
            prepare = lambda: collect_training_data(self.config)  # noqa: E731
        elif source == "ground_truth" and self.cm2.data.ground_truth_cache and get_distrib_size()[2] > 1:
            # One replay of the reference paths, into the cache the other ranks then read.
            prepare = lambda: cached_reference_poses(self.config)  # noqa: E731
        self._init_distributed(before_group=prepare)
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
        # The ranks exchange only finished episodes' results (objects, over gloo whatever the device), and a
        # rank that is done waits in that exchange while the others run theirs: hence the long timeout.
        self._init_distributed(backend="gloo", timeout=EXCHANGE_TIMEOUT)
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


__all__ = [
    "CM2Trainer",
    "evaluate_as_rank",
    "first_slurm_host",
    "init_distributed",
    "launched_rank",
    "rendezvous_environment",
]
