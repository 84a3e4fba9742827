"""Evaluation and leaderboard inference under torchrun: 2 gloo processes on the CPU each run their share of the
episodes and rank 0 writes the same stats file and predictions file, byte for byte, as one process; a rerun (with
another number of processes) skips every episode either run finished. The same from one process that starts its
own local ranks (``cm2.eval.processes``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import generate_world
from habitat_baselines.rl.ddppo.ddp_utils import find_free_port
from tiny_config import TINY_MODEL

from cm2_habitat.data.synthetic import write_synthetic_store
from cm2_habitat.episodes import episode_share
from cm2_habitat.local_ranks import local_process_count, rank_config, run_local_ranks
from cm2_habitat.registration import compose_config
from cm2_habitat.trainer import CM2Trainer

SENSORS = [
    f"habitat.simulator.agents.main_agent.sim_sensors.{s}_sensor.{d}=64"
    for s in ("rgb", "depth", "semantic")
    for d in ("width", "height")
]
TINY = [
    *TINY_MODEL,
    *SENSORS,
    "cm2.segmenter.use_gt_semantics=True",
    "cm2.eval.precision=float32",
    "cm2.train.batch_size=2",
    "habitat_baselines.num_environments=1",
    "habitat.environment.max_episode_steps=8",
    "habitat_baselines.eval.split=val_seen",
    "habitat_baselines.test_episode_count=3",
]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A generated dataset (3 houses) and a tiny checkpoint (2 updates on a synthetic store)."""
    work = tmp_path_factory.mktemp("dist_eval")
    generate_world(work / "data")
    write_synthetic_store(str(work / "store"), episodes=2, steps=4, map_size=64)
    config = compose_config(
        "cm2",
        [
            *TINY,
            "cm2.stage=train",
            "habitat_baselines.num_updates=2",
            "habitat_baselines.checkpoint_interval=2",
            f"cm2.data.store_path={work / 'store'}",
            f"habitat_baselines.checkpoint_folder={work / 'ckpt'}",
            f"habitat_baselines.tensorboard_dir={work / 'tb'}",
        ],
    )
    CM2Trainer(config).train()
    return work


def _run(work: Path, out: str, nproc: int, *overrides: str) -> subprocess.CompletedProcess:
    launcher = [sys.executable]
    if nproc > 1:
        launcher += [
            "-m",
            "torch.distributed.run",
            f"--nproc_per_node={nproc}",
            f"--master_port={find_free_port()}",
        ]
    cmd = [
        *launcher,
        "-m",
        "habitat_baselines.run",
        "--config-name=cm2",
        *TINY,
        "habitat_baselines.evaluate=True",
        "cm2.train.ddp_backend=gloo",
        f"habitat_baselines.eval_ckpt_path_dir={work / 'ckpt' / 'ckpt.0.pth'}",
        f"habitat_baselines.tensorboard_dir={work / out / 'tb'}",
        f"cm2.eval.output_dir={work / out}",
        f'cm2.inference.predictions_file="{work / out}/predictions_{{split}}.json"',  # hydra reads {...}
        *overrides,
    ]
    env = {**os.environ, "MAIN_PORT": str(find_free_port()), "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run(cmd, cwd=work, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-5000:]
    return proc


def test_episode_shares_cover_the_split_once() -> None:
    ids = [str(i) for i in range(7)]
    shares = [episode_share(ids, r, 3) for r in range(3)]
    assert shares == [["0", "3", "6"], ["1", "4"], ["2", "5"]]  # dealt out: each rank a share of every house
    assert episode_share(ids, 0, 1) == ids


def test_local_process_count_follows_the_environments_cores_and_launcher(monkeypatch) -> None:
    import cm2_habitat.local_ranks as local_ranks

    for name in ("LOCAL_RANK", "SLURM_JOBID"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(local_ranks, "available_cores", lambda: 2)
    monkeypatch.setattr(local_ranks.torch.cuda, "is_available", lambda: False)

    def count(envs: int, processes: int = 0) -> int:
        cfg = compose_config(
            "cm2", [f"habitat_baselines.num_environments={envs}", f"cm2.eval.processes={processes}"]
        )
        return local_process_count(cfg)

    assert [count(1), count(2), count(4)] == [1, 2, 2]  # auto: one per environment, up to the cores
    assert count(4, processes=3) == 3
    cfg = rank_config(compose_config("cm2", ["habitat_baselines.num_environments=5"]), 2)
    assert cfg.habitat_baselines.num_environments == 3  # each rank's share, rounded up
    monkeypatch.setattr(local_ranks.torch.cuda, "is_available", lambda: True)
    assert count(2) == 1  # on a GPU one process batches the environments
    assert count(2, processes=2) == 2
    monkeypatch.setenv("LOCAL_RANK", "0")
    assert count(2, processes=2) == 1  # torchrun started the ranks already
    with pytest.raises(ValueError, match=r"cm2\.eval\.processes"):
        count(2, processes=-1)


def _report_then_fail_on_rank_1(config) -> None:
    import torch

    rank = torch.distributed.get_rank()
    record = Path(config.cm2.eval.output_dir) / f"rank{rank}.txt"
    shares = (
        torch.distributed.get_world_size(),
        torch.get_num_threads(),
        config.habitat_baselines.num_environments,
    )
    record.write_text(" ".join(str(v) for v in shares))
    torch.distributed.barrier()  # both wrote before rank 1 fails (which ends rank 0)
    if rank == 1:
        raise FileNotFoundError("rank 1 found no missing.pth")


def test_local_ranks_share_the_environments_and_report_a_failing_rank(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    cfg = compose_config("cm2", ["habitat_baselines.num_environments=4", f"cm2.eval.output_dir={tmp_path}"])
    with pytest.raises(Exception, match=r"Process 1 terminated(.|\n)*rank 1 found no missing\.pth"):
        run_local_ranks(_report_then_fail_on_rank_1, cfg, 2)
    # Each rank ran in the group of 2 with one thread and half of the 4 environments.
    assert (tmp_path / "rank0.txt").read_text() == "2 1 2"
    with pytest.raises(ValueError, match="at least 2 processes"):
        run_local_ranks(_report_then_fail_on_rank_1, cfg, 1)


SLEEPING_RANKS = """
import os, sys, time
from pathlib import Path

def sleep_in_rank(config):
    Path(sys.argv[1], f"rank{os.environ['RANK']}.pid").write_text(str(os.getpid()))
    time.sleep(120)

if __name__ == "__main__":
    from cm2_habitat.local_ranks import run_local_ranks
    from cm2_habitat.registration import compose_config

    run_local_ranks(sleep_in_rank, compose_config("cm2", ["habitat_baselines.num_environments=2"]), 2)
"""


def test_local_ranks_end_when_their_parent_is_killed(tmp_path: Path) -> None:
    import signal
    import time

    script = tmp_path / "sleeping_ranks.py"
    script.write_text(SLEEPING_RANKS)
    parent = subprocess.Popen(
        [sys.executable, str(script), str(tmp_path)], env={**os.environ, "OMP_NUM_THREADS": "1"}
    )
    try:
        deadline = time.time() + 120
        while len(list(tmp_path.glob("rank*.pid"))) < 2:
            assert time.time() < deadline and parent.poll() is None, "the ranks did not start"
            time.sleep(0.5)
        pids = [int(p.read_text()) for p in sorted(tmp_path.glob("rank*.pid"))]
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        deadline = time.time() + 90  # a rank still starting up on a loaded machine ends later
        while any(_alive(pid) for pid in pids) and time.time() < deadline:
            time.sleep(0.2)
        assert not any(_alive(pid) for pid in pids)  # torch's spawn: SIGINT when the parent dies
    finally:
        parent.kill()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (ended, not yet reaped by init) counts as ended.
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split(")")[-1].split()[0] != "Z"


@pytest.mark.slow  # 6 habitat_baselines.run processes: ~2 min on 2 idle cores, 5 min on the shared machine
def test_two_gloo_ranks_write_the_single_process_files(workdir: Path) -> None:
    _run(workdir, "single", 1)
    _run(workdir, "two", 2)
    stats = "stats_ckpt0_val_seen.json"
    single, two = (workdir / "single" / stats).read_bytes(), (workdir / "two" / stats).read_bytes()
    assert b'"num_episodes": 3' in single
    assert two == single
    # Each rank appended its own share (episodes 1 and 3, then 2, of the 3) to its own file.
    parts = sorted((workdir / "two").glob("episodes_ckpt0_val_seen.rank*.jsonl"))
    assert [len(p.read_text().splitlines()) for p in parts] == [2, 1]

    # Resume: without the stats file, a single process finds every episode done in the ranks' files.
    (workdir / "two" / stats).unlink()
    proc = _run(workdir, "two", 1)
    assert "evaluated" not in proc.stdout + proc.stderr.replace("already evaluated", "")
    assert (workdir / "two" / stats).read_bytes() == single

    # Leaderboard inference (test split, no goals): the same predictions file.
    inference = ["cm2.inference.enabled=True", "cm2.inference.split=test"]
    _run(workdir, "single", 1, *inference)
    _run(workdir, "two", 2, *inference)
    name = "predictions_test.json"
    assert (workdir / "two" / name).read_bytes() == (workdir / "single" / name).read_bytes()
    assert not list((workdir / "two").glob("*.partial*"))  # rank 0 removed every rank's partial file

    # One habitat_baselines.run that starts 2 local ranks itself: the same files again.
    local = _run(workdir, "local", 1, "cm2.eval.processes=2")
    assert "(rank 1/2)" in local.stderr  # the second rank ran its share
    assert (workdir / "local" / stats).read_bytes() == single
    parts = sorted((workdir / "local").glob("episodes_ckpt0_val_seen.rank*.jsonl"))
    assert [len(p.read_text().splitlines()) for p in parts] == [2, 1]
    _run(workdir, "local", 1, "cm2.eval.processes=2", *inference)
    assert (workdir / "local" / name).read_bytes() == (workdir / "single" / name).read_bytes()
