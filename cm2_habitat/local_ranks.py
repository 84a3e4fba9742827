"""Evaluation on a CPU machine as several local processes ("local ranks"), each with its own environments.

One process alternates between computing (the model and the planner, for all its environments) and waiting for
its env workers, so on a CPU-only machine a core idles half the time and the planner never runs beside the
model. Each local rank is the torchrun path (:mod:`cm2_habitat.episodes`: a block of the episodes per rank,
rank 0 merges and writes), started here from one ``python -m habitat_baselines.run``: ``cm2.eval.processes``
processes (0 = auto: one per environment up to the cores on a CPU-only machine, 1 on a GPU, where the model
batches across the environments), each with a share of ``habitat_baselines.num_environments`` and of the cores.
On 2 cores CM2-GT went from 21.5 to 24.7 steps/s in the episode loop in one run and from 18.9 to 22.6 (medians)
in a noisier one, with the same metrics (benchmarks/bench_eval_profile.py --processes 1 2).
"""

from __future__ import annotations

import math
import os
import signal
from collections.abc import Callable
from datetime import timedelta
from typing import Any

import torch
from habitat.config import read_write
from habitat_baselines.rl.ddppo.ddp_utils import find_free_port

# How long an evaluation rank that is done waits in the exchange of results for the others, which may still run
# their episodes for hours (MP3D): far past torch's collective timeouts (NCCL 10 min, gloo 30 min).
EXCHANGE_TIMEOUT = timedelta(days=7)

# What a process launched by torchrun or SLURM has (then it is a rank already and starts no others).
_LAUNCHER_VARIABLES = ("LOCAL_RANK", "SLURM_JOBID")


def available_cores() -> int:
    """The cores this process may run on: its CPU affinity (what SLURM's and docker's cpusets leave it), else the
    machine's."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def local_process_count(config: Any) -> int:
    """How many local ranks evaluation runs as: ``cm2.eval.processes`` when > 0, else (auto) one per
    environment up to the available cores on a CPU-only machine and 1 on a GPU. Always 1 in a process that
    torchrun or SLURM started, or inside a torch.distributed group."""
    requested = int(config.cm2.eval.processes)
    if requested < 0:
        raise ValueError(f"cm2.eval.processes must be >= 0 (0: auto), got {requested}")
    launched = any(v in os.environ for v in _LAUNCHER_VARIABLES)
    if launched or (torch.distributed.is_available() and torch.distributed.is_initialized()):
        return 1
    if requested > 0:
        return requested
    if torch.cuda.is_available():
        return 1
    return max(1, min(int(config.habitat_baselines.num_environments), available_cores()))


def rank_config(config: Any, processes: int) -> Any:
    """``config`` for one of ``processes`` local ranks: its share of the environments (at least 1)."""
    cfg = config.copy()
    with read_write(cfg):
        hb = cfg.habitat_baselines
        hb.num_environments = max(1, math.ceil(int(hb.num_environments) / processes))
    return cfg


def _rank_main(
    local_rank: int,
    target: Callable[[Any], Any],
    config: Any,
    processes: int,
    port: int,
    threads: int,
) -> None:
    # torch's spawn ends a rank with SIGINT when the parent dies; a parent started under nohup or in a background
    # job ignores SIGINT, and the rank would inherit that and outlive it.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    # torchrun's variables, for code that reads them (the trainer's device choice, the distributed helpers).
    os.environ.update({"LOCAL_RANK": str(local_rank), "RANK": str(local_rank), "WORLD_SIZE": str(processes)})
    # envs.use_all_cores / leave_cores_to_workers defer to OMP_NUM_THREADS: this rank's share of the cores.
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = str(threads)
    torch.set_num_threads(threads)
    # gloo whatever the device: the ranks exchange only finished episodes' results (all_gather_object).
    torch.distributed.init_process_group(
        "gloo",
        init_method=f"tcp://127.0.0.1:{port}",
        rank=local_rank,
        world_size=processes,
        timeout=EXCHANGE_TIMEOUT,
    )
    try:
        target(config)
    finally:
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def run_local_ranks(target: Callable[[Any], Any], config: Any, processes: int) -> None:
    """Run ``target(config_of_the_rank)`` (a picklable function) in ``processes`` spawned processes, each
    already in one gloo group (rank r = local rank r; torchrun's LOCAL_RANK / RANK / WORLD_SIZE set) with
    ``OMP_NUM_THREADS`` threads when that is set, else its share of the available cores. Returns when all are
    done; a rank that fails ends the others, and this raises naming the rank, with its traceback. The ranks
    end with this process (torch's spawn sets PR_SET_PDEATHSIG on Linux): a killed evaluation leaves no rank
    running on, holding the output folder's lock."""
    if processes < 2:
        raise ValueError(f"run_local_ranks needs at least 2 processes, got {processes}")
    threads = int(os.environ.get("OMP_NUM_THREADS", 0)) or max(1, available_cores() // processes)
    torch.multiprocessing.start_processes(
        _rank_main,
        args=(target, rank_config(config, processes), processes, find_free_port(), threads),
        nprocs=processes,
        join=True,
        start_method="spawn",
    )


__all__ = ["EXCHANGE_TIMEOUT", "available_cores", "local_process_count", "rank_config", "run_local_ranks"]
