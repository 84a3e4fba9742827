"""The cm2 trainer on a synthetic sample store: resume reproduces the loss sequence, non-finite losses stop
after saving state, DDP over gloo with two CPU processes, and clear errors for bad checkpoints / configs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from habitat_baselines.rl.ddppo.ddp_utils import find_free_port
from hydra.errors import ConfigCompositionException
from tiny_config import TINY_TRAINING, logged_losses, tiny_training_config

from cm2_habitat.checkpoints import list_checkpoints, load_checkpoint_file, model_from_checkpoint
from cm2_habitat.data.synthetic import write_synthetic_store
from cm2_habitat.registration import register_all
from cm2_habitat.trainer import CM2Trainer
from cm2_habitat.training import NonFiniteLossError

register_all()

make_config = tiny_training_config


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("synthetic") / "store"
    write_synthetic_store(str(path), episodes=3, steps=5, map_size=64)
    return path


def _with_store(tmp: Path, store: Path) -> None:
    (tmp / "store").symlink_to(store)


@pytest.mark.slow  # ~30 s alone, ~80 s on the shared machine
def test_resume_after_interruption_reproduces_losses(tmp_path: Path, store: Path) -> None:
    full, interrupted = tmp_path / "full", tmp_path / "interrupted"
    for d in (full, interrupted):
        d.mkdir()
        _with_store(d, store)
    common = ["habitat_baselines.checkpoint_interval=2"]
    CM2Trainer(make_config(full, *common, "habitat_baselines.num_updates=6")).train()
    # An interrupted run: stopped after update 4 had been logged, but its last checkpoint is the one at 4;
    # a line for update 4 .. 5 of a half-finished run would be recomputed (simulated by a stale extra line).
    CM2Trainer(make_config(interrupted, *common, "habitat_baselines.num_updates=4")).train()
    with open(interrupted / "tb" / "losses.jsonl", "a") as f:
        f.write(json.dumps({"update": 4, "loss": -1.0}) + "\n")
    CM2Trainer(make_config(interrupted, *common, "habitat_baselines.num_updates=6")).train()
    a, b = logged_losses(full), logged_losses(interrupted)
    assert [r["update"] for r in b] == list(range(6))
    assert [r["loss"] for r in a] == [r["loss"] for r in b]  # bitwise identical, dropout included
    assert len({r["loss"] for r in a}) > 1  # it did train
    ckpt = load_checkpoint_file(list_checkpoints(str(interrupted / "ckpt"))[-1])
    assert ckpt["extra_state"]["update"] == 6 and ckpt["extra_state"]["samples_seen"] == 12
    assert {"torch", "numpy", "python"} <= set(ckpt["extra_state"]["rng"])
    assert "optimizer" in ckpt


def test_nonfinite_loss_saves_state_then_stops(tmp_path: Path, store: Path, monkeypatch) -> None:
    from cm2_habitat.models import losses as loss_module

    _with_store(tmp_path, store)
    original = loss_module.CM2Loss.forward
    calls = {"n": 0}

    def forward(self, outputs, targets):
        result = original(self, outputs, targets)
        calls["n"] += 1
        if calls["n"] == 3:
            result["loss"] = result["loss"] * float("nan")
        return result

    monkeypatch.setattr(loss_module.CM2Loss, "forward", forward)
    with pytest.raises(NonFiniteLossError, match=r"update 2"):
        CM2Trainer(
            make_config(
                tmp_path, "habitat_baselines.num_updates=10", "habitat_baselines.checkpoint_interval=100"
            )
        ).train()
    saved = list_checkpoints(str(tmp_path / "ckpt"))
    assert len(saved) == 1
    assert load_checkpoint_file(saved[0])["extra_state"]["update"] == 2


def test_model_from_checkpoint_uses_the_checkpoint_settings_and_weights(tmp_path: Path, store: Path) -> None:
    _with_store(tmp_path, store)
    config = make_config(tmp_path, "habitat_baselines.num_updates=1")
    CM2Trainer(config).train()
    path = list_checkpoints(str(tmp_path / "ckpt"))[-1]
    model = model_from_checkpoint(path)
    assert not model.training
    assert model.config.map_size == config.cm2.model.map_size != 192  # the tiny model, not the default
    saved = load_checkpoint_file(path)["state_dict"]  # the trainable weights (the frozen encoder is rebuilt)
    state = model.state_dict()
    assert all(torch.equal(state[k], v) for k, v in saved.items())


def test_bad_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"missing.pth"):
        load_checkpoint_file(str(tmp_path / "missing.pth"))
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"\x00not a torch file")
    with pytest.raises(ValueError, match=r"garbage.pth.*not a readable"):
        load_checkpoint_file(str(garbage))
    wrong = tmp_path / "wrong.pth"
    torch.save({"model": {}}, wrong)
    with pytest.raises(ValueError, match=r"wrong.pth.*state_dict"):
        load_checkpoint_file(str(wrong))


def test_checkpoint_of_another_model_is_a_clear_error(tmp_path: Path, store: Path) -> None:
    from cm2_habitat.policy import CM2Policy

    _with_store(tmp_path, store)
    CM2Trainer(make_config(tmp_path, "habitat_baselines.num_updates=1")).train()
    path = list_checkpoints(str(tmp_path / "ckpt"))[-1]
    cfg = make_config(tmp_path, "cm2.model.feature_dim=32", "cm2.segmenter.use_gt_semantics=True")
    policy = CM2Policy.from_config(cfg, num_envs=1)
    with pytest.raises(ValueError, match=r"ckpt\.0\.pth.*cm2\.model"):
        policy.load_checkpoint(path)


def test_bad_config_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigCompositionException, match=r"cm2.train.lrr"):
        make_config(tmp_path, "cm2.train.lrr=0.1")
    with pytest.raises(ValueError, match=r"cm2.stage"):
        CM2Trainer(make_config(tmp_path, "cm2.stage=bogus")).train()
    with pytest.raises(ValueError, match=r"variant"):
        CM2Trainer(make_config(tmp_path, "cm2.model.variant=cm3")).train()
    with pytest.raises(FileNotFoundError, match=r"segmenter checkpoint"):
        from cm2_habitat.policy import CM2Policy

        CM2Policy.from_config(
            make_config(tmp_path, f"cm2.segmenter.checkpoint={tmp_path / 'none.pth'}"), num_envs=1
        )


def test_ddp_two_cpu_processes_over_gloo(tmp_path: Path, store: Path) -> None:
    _with_store(tmp_path, store)
    port = find_free_port()
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        f"--master_port={port}",
        "-m",
        "habitat_baselines.run",
        "--config-name=cm2",
        *TINY_TRAINING,
        f"cm2.data.store_path={tmp_path / 'store'}",
        f"habitat_baselines.checkpoint_folder={tmp_path / 'ckpt'}",
        f"habitat_baselines.tensorboard_dir={tmp_path / 'tb'}",
        "habitat_baselines.num_updates=3",
        "habitat_baselines.checkpoint_interval=3",
        "cm2.train.ddp_backend=gloo",
    ]
    env = {**os.environ, "MAIN_PORT": str(find_free_port()), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-5000:]
    ckpt = load_checkpoint_file(list_checkpoints(str(tmp_path / "ckpt"))[-1])
    assert ckpt["extra_state"]["world_size"] == 2
    assert isinstance(ckpt["extra_state"]["rng"], list) and len(ckpt["extra_state"]["rng"]) == 2
    # Each rank consumed its own half of every epoch: 3 updates x batch 2 per rank.
    assert ckpt["extra_state"]["samples_seen"] == 6
    assert [r["update"] for r in logged_losses(tmp_path)] == [0, 1, 2]


def _run_ranks(d: Path, ranks: int, *overrides: str) -> None:
    """One CM2 training in ``d`` as ``habitat_baselines.run`` alone or under ``torchrun`` with ``ranks`` gloo ranks."""
    launcher = [sys.executable]
    if ranks > 1:
        launcher += [
            "-m",
            "torch.distributed.run",
            f"--nproc_per_node={ranks}",
            f"--master_port={find_free_port()}",
        ]
    cmd = [*launcher, *_train_cmd(d, "cm2.train.ddp_backend=gloo", *overrides)[1:]]
    env = {**os.environ, "MAIN_PORT": str(find_free_port()), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=d, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-5000:]


@pytest.mark.slow  # ~1 min: four tiny trainings
@pytest.mark.parametrize(("first", "then"), [(2, 1), (1, 2)])
def test_a_training_resumes_on_another_number_of_ranks(
    tmp_path: Path, store: Path, first: int, then: int
) -> None:
    """A checkpoint written by ``first`` gloo ranks resumes under ``then`` ranks (torchrun's world size changed
    between two pieces of a run): the RNG states are found per rank, and the samples count on from the checkpoint."""
    _with_store(tmp_path, store)
    _run_ranks(tmp_path, first, "habitat_baselines.num_updates=2", "habitat_baselines.checkpoint_interval=2")
    saved = load_checkpoint_file(list_checkpoints(str(tmp_path / "ckpt"))[-1])["extra_state"]
    assert (
        saved["world_size"] == first and saved["samples_total"] == 2 * 2 * first
    )  # 2 updates of batch 2 a rank
    _run_ranks(tmp_path, then, "habitat_baselines.num_updates=4", "habitat_baselines.checkpoint_interval=2")
    resumed = load_checkpoint_file(list_checkpoints(str(tmp_path / "ckpt"))[-1])["extra_state"]
    assert resumed["update"] == 4 and resumed["world_size"] == then
    assert len(resumed["rng"]) == then if then > 1 else isinstance(resumed["rng"], dict)
    assert resumed["samples_total"] == saved["samples_total"] + 2 * 2 * then
    assert [r["update"] for r in logged_losses(tmp_path)] == [0, 1, 2, 3]


def _train_cmd(d: Path, *overrides: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "habitat_baselines.run",
        "--config-name=cm2",
        *TINY_TRAINING,
        f"cm2.data.store_path={d / 'store'}",
        f"habitat_baselines.checkpoint_folder={d / 'ckpt'}",
        f"habitat_baselines.tensorboard_dir={d / 'tb'}",
        *overrides,
    ]


def _kill_when(proc: subprocess.Popen, path: Path) -> None:
    """kill -9 ``proc`` as soon as ``path`` exists."""
    import signal
    import time

    deadline = time.time() + 600
    while not path.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()


@pytest.mark.slow
def test_sigkill_then_resume_reproduces_losses(tmp_path: Path, store: Path) -> None:
    """A real kill -9 of `python -m habitat_baselines.run` mid-training, then a restart."""
    overrides = ("habitat_baselines.num_updates=10", "habitat_baselines.checkpoint_interval=2")
    full, killed = tmp_path / "full", tmp_path / "killed"
    for d in (full, killed):
        d.mkdir()
        _with_store(d, store)
    subprocess.run(_train_cmd(full, *overrides), cwd=full, check=True, capture_output=True, timeout=600)
    proc = subprocess.Popen(
        _train_cmd(killed, *overrides), cwd=killed, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    _kill_when(proc, killed / "ckpt" / "ckpt.1.pth")
    subprocess.run(_train_cmd(killed, *overrides), cwd=killed, check=True, capture_output=True, timeout=600)
    assert [r["loss"] for r in logged_losses(full)] == [r["loss"] for r in logged_losses(killed)]
    assert [r["update"] for r in logged_losses(killed)] == list(range(10))


@pytest.mark.slow
def test_sigkill_after_a_resume_point_resumes_from_it(tmp_path: Path, store: Path) -> None:
    """Numbered checkpoints far apart (one, at the end), a resume point every 3 updates: a kill -9 after the
    first resume point loses only the updates after it, and the run ends as an unbroken one does."""
    overrides = (
        "habitat_baselines.num_updates=8",
        "habitat_baselines.checkpoint_interval=8",
        "cm2.train.resume_interval=3",
    )
    full, killed = tmp_path / "full", tmp_path / "killed"
    for d in (full, killed):
        d.mkdir()
        _with_store(d, store)
    subprocess.run(_train_cmd(full, *overrides), cwd=full, check=True, capture_output=True, timeout=600)
    assert sorted(p.name for p in (full / "ckpt").iterdir()) == ["ckpt.0.pth"]  # the resume point is gone
    proc = subprocess.Popen(
        _train_cmd(killed, *overrides), cwd=killed, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    _kill_when(proc, killed / "ckpt" / "resume.pth")
    point = load_checkpoint_file(str(killed / "ckpt" / "resume.pth"))
    assert point["extra_state"]["update"] in (3, 6) and point["extra_state"]["checkpoint_id"] == 0
    assert not list_checkpoints(str(killed / "ckpt"))
    again = subprocess.run(
        _train_cmd(killed, *overrides), cwd=killed, check=True, capture_output=True, text=True, timeout=600
    )
    assert f"resuming from {killed / 'ckpt' / 'resume.pth'} at update {point['extra_state']['update']}" in (
        again.stdout + again.stderr
    )
    assert [r["loss"] for r in logged_losses(full)] == [r["loss"] for r in logged_losses(killed)]
    assert [r["update"] for r in logged_losses(killed)] == list(range(8))
    assert sorted(p.name for p in (killed / "ckpt").iterdir()) == ["ckpt.0.pth"]
    a = load_checkpoint_file(str(full / "ckpt" / "ckpt.0.pth"))["state_dict"]
    b = load_checkpoint_file(str(killed / "ckpt" / "ckpt.0.pth"))["state_dict"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
