"""Output folders are held by one run at a time: a second live run gets a clear error, a killed run's lock is
taken over by the next run, which also removes what the killed run left behind."""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch
from conftest import generate_command
from tiny_config import TINY_MODEL

from cm2_habitat.data.collect import collect_training_data
from cm2_habitat.evaluation import evaluate_checkpoints
from cm2_habitat.registration import compose_config
from cm2_habitat.training import Ranks, train_cm2
from habitat_extensions.embedded.datasets import generate as gen
from habitat_extensions.utils import FolderLockedError, folder_lock, lock_file_of


def _hold(lock_file: str, ready: mp.Event) -> None:
    with folder_lock(lock_file, "the test folder"):
        ready.set()
        time.sleep(60)


def test_second_holder_is_refused_and_a_killed_holders_lock_is_taken_over(tmp_path: Path, caplog) -> None:
    lock_file = tmp_path / "out" / ".lock"
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    holder = ctx.Process(target=_hold, args=(str(lock_file), ready))
    holder.start()
    try:
        assert ready.wait(60)
        with pytest.raises(FolderLockedError) as err:
            with folder_lock(lock_file, "the test folder"):
                pass
        assert f"pid {holder.pid}" in str(err.value) and "the test folder is in use by another run" in str(
            err.value
        )
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.join()
    with caplog.at_level(logging.WARNING, logger="habitat_extensions.utils"):
        with folder_lock(lock_file, "the test folder"):
            assert lock_file.read_text().startswith(f"pid {os.getpid()} ")
    assert "taking over the stale lock" in caplog.text and f"pid {holder.pid}" in caplog.text
    assert lock_file.read_text() == ""  # a clean end leaves no holder named
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="habitat_extensions.utils"):
        with folder_lock(lock_file, "the test folder"):
            pass
    assert "stale" not in caplog.text


def _generate_cmd(out: Path) -> list[str]:
    return generate_command(out, 4, 3)


def test_concurrent_generation_is_refused_and_a_killed_one_is_cleaned_up(tmp_path: Path) -> None:
    out = tmp_path / "data"
    layout = gen.Layout(out)
    first = subprocess.Popen(_generate_cmd(out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not (layout.lock_file.is_file() and layout.lock_file.read_text()):
            time.sleep(0.05)
        second = subprocess.run(_generate_cmd(out), capture_output=True, text=True, timeout=120)
        assert second.returncode == 2
        assert f"dataset {layout.dataset_dir} is in use by another run (pid {first.pid}" in second.stderr
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    layout.staging_dir.mkdir(
        parents=True, exist_ok=True
    )  # as a run killed while writing the splits leaves it
    (layout.staging_dir / "partial.json.gz").write_bytes(b"\x1f\x8b")
    third = subprocess.run(_generate_cmd(out), capture_output=True, text=True, timeout=300)
    assert third.returncode == 0, third.stderr[-2000:]
    assert (layout.dataset_dir / "manifest.json").is_file()
    assert not layout.staging_dir.exists() and not layout.work_dir.exists()
    assert layout.lock_file.read_text() == ""


def _hold_store_lock(store: str, ready: mp.Event) -> None:
    with folder_lock(lock_file_of(store), f"sample store {store} (cm2.data.store_path)"):
        ready.set()
        time.sleep(60)


def test_collection_and_training_refuse_a_folder_another_run_holds(tmp_path: Path) -> None:
    store, ckpts = tmp_path / "store", tmp_path / "ckpts"
    config = compose_config(
        "cm2",
        [*TINY_MODEL, f"cm2.data.store_path={store}", f"habitat_baselines.checkpoint_folder={ckpts}"],
    )
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    holder = ctx.Process(target=_hold_store_lock, args=(str(store), ready))
    holder.start()
    try:
        assert ready.wait(60)
        with pytest.raises(
            FolderLockedError, match=rf"sample store {store} .* is in use by another run \(pid {holder.pid}"
        ):
            collect_training_data(config)
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.join()
    with folder_lock(lock_file_of(ckpts), "a training"):
        with pytest.raises(FolderLockedError, match=rf"checkpoint folder {ckpts} .* is in use"):
            train_cm2(config, torch.device("cpu"), Ranks())
    assert not ckpts.exists() or not any(ckpts.iterdir())  # the lock lives beside the folder
    out = tmp_path / "eval"
    with folder_lock(lock_file_of(out), "an evaluation"):
        with pytest.raises(FolderLockedError, match=rf"evaluation output folder {out} .* is in use"):
            evaluate_checkpoints(compose_config("cm2", [f"cm2.eval.output_dir={out}"]), torch.device("cpu"))
    assert not out.exists()  # beside the folder too: the output folder holds only outputs
