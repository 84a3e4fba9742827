"""The main process's torch threads beside its VectorEnv workers: collection leaves them a core each
(oversubscription made each torch op ~50x slower there); the policy loop, whose workers wait while it computes,
takes every core."""

from __future__ import annotations

import os

import pytest
import torch

from cm2_habitat.data.collect import SampleCollector
from cm2_habitat.envs import leave_cores_to_workers, use_all_cores
from cm2_habitat.evaluation import PolicyAgent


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


def test_the_policy_loop_takes_every_core(monkeypatch: pytest.MonkeyPatch, restore_threads: None) -> None:
    """Evaluation and inference (PolicyAgent) compute while their workers wait: every core, not one per worker;
    collection keeps leaving cores to its workers. OMP_NUM_THREADS still wins."""
    assert PolicyAgent.leaves_cores_to_workers is False and SampleCollector.leaves_cores_to_workers is True
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    torch.set_num_threads(1)
    assert use_all_cores() == 2
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)
    assert use_all_cores() == 1
