"""The main process leaves CPU cores to its VectorEnv workers (oversubscription made each torch op ~50x slower)."""

from __future__ import annotations

import os

import pytest
import torch

from cm2_habitat.envs import leave_cores_to_workers


@pytest.fixture
def restore_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_threads_fit_beside_the_workers(monkeypatch: pytest.MonkeyPatch, restore_threads: None) -> None:
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    torch.set_num_threads(4)
    assert leave_cores_to_workers(1) == 3
    torch.set_num_threads(4)
    assert leave_cores_to_workers(3) == 1
    torch.set_num_threads(4)
    assert leave_cores_to_workers(8) == 1  # never below one thread
    torch.set_num_threads(2)
    assert leave_cores_to_workers(1) == 2  # never raises the count


def test_omp_num_threads_wins(monkeypatch: pytest.MonkeyPatch, restore_threads: None) -> None:
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    torch.set_num_threads(4)
    assert leave_cores_to_workers(3) == 4
