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
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(4)))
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
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(4)))
    torch.set_num_threads(4)
    assert leave_cores_to_workers(3) == 4


def test_the_policy_loop_takes_every_core(monkeypatch: pytest.MonkeyPatch, restore_threads: None) -> None:
    """Evaluation and inference (PolicyAgent) compute while their workers wait: every core, not one per worker;
    collection keeps leaving cores to its workers. OMP_NUM_THREADS still wins."""
    assert PolicyAgent.leaves_cores_to_workers is False and SampleCollector.leaves_cores_to_workers is True
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(2)))
    torch.set_num_threads(1)
    assert use_all_cores() == 2
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)
    assert use_all_cores() == 1


def test_scenes_are_split_so_the_workers_get_even_episode_counts() -> None:
    from cm2_habitat.envs import balanced_scene_splits

    scenes = ["a", "b", "c", "d"]
    episodes = ["a"] * 2 + ["b"] * 1 + ["c"] * 7 + ["d"] * 3  # round-robin would give 9 and 4
    splits = balanced_scene_splits(scenes, episodes, 2)
    assert splits == [["c"], ["a", "b", "d"]]  # 7 and 6, each in the given scene order
    assert balanced_scene_splits(scenes, episodes, 8) == [["c"], ["d"], ["a"], ["b"]]  # one scene per worker
    assert sorted(s for split in balanced_scene_splits(scenes, episodes, 3) for s in split) == scenes


def test_fewer_training_episodes_spread_over_the_houses(monkeypatch: pytest.MonkeyPatch) -> None:
    """cm2.data.num_episodes takes the first ids (numbered house by house) unless spread_over_scenes picks a
    round-robin over the houses; the store records the choice."""
    from types import SimpleNamespace

    import cm2_habitat.episodes as episodes
    from cm2_habitat.data.store_settings import store_settings
    from cm2_habitat.registration import compose_config

    houses = {"h1": range(0, 6), "h2": range(6, 9), "h3": range(9, 15)}  # ids numbered house by house
    fake = [SimpleNamespace(episode_id=i, scene_id=h) for h, ids in houses.items() for i in ids]
    monkeypatch.setattr(episodes, "dataset_episodes", lambda cfg: fake)
    scene_of = {str(e.episode_id): e.scene_id for e in fake}

    def pick(*overrides: str) -> list[str]:
        return [str(e.episode_id) for e in episodes.data_episodes(compose_config("cm2_gt", list(overrides)))]

    first = pick("cm2.data.num_episodes=6")
    assert first == sorted(str(i) for i in range(15))[:6]  # string order: 0, 1, 10, 11, 12, 13
    spread = pick("cm2.data.num_episodes=7", "cm2.data.spread_over_scenes=True")
    assert sorted(scene_of[e] for e in spread) == ["h1"] * 3 + ["h2"] * 2 + ["h3"] * 2  # round-robin
    assert spread == sorted(["0", "6", "10", "1", "7", "11", "2"])  # each house's ids in string order
    assert pick("cm2.data.spread_over_scenes=True") == sorted(scene_of)  # all of them either way
    assert store_settings(compose_config("cm2_gt", ["cm2.data.spread_over_scenes=True"]))[
        "spread_over_scenes"
    ]
