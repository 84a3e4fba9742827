"""End to end on habitat-sim: the embedded pipeline on Sim-v0 with one config switch (``+backend=habitat_sim``),
on the houses the dataset generator exported: segmenter pretraining, collection, a short training, evaluation
with every VLN-CE measure and PCW, the leaderboard file (tiny model, 64 x 64 cameras, one environment)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from conftest import generate_world

pytest.importorskip("habitat_sim", reason="habitat_sim is not installed: Sim-v0 cannot run")

from test_e2e import ROOT, run

ON_HABITAT_SIM = (
    "+backend=habitat_sim",
    "habitat.simulator.habitat_sim_v0.gpu_device_id=-1",  # Mesa's llvmpipe on this CPU machine
    "habitat_baselines.num_environments=1",
)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("e2e_hsim")
    assert not str(work).startswith(str(ROOT))
    generate_world(work / "data")
    scans = sorted((work / "data/scene_datasets_habitat_sim/cm2_embedded").iterdir())
    assert len(scans) == 3 and all((s / f"{s.name}.navmesh").is_file() for s in scans)
    return work


@pytest.mark.slow  # ~3 min alone (habitat-sim starts its CPU renderer in each of the four runs), ~6 shared
def test_pipeline_on_sim_v0(workdir: Path) -> None:
    run(workdir, *ON_HABITAT_SIM, "cm2.segmenter.num_frames=4", "cm2.segmenter.num_updates=2",
        "cm2.segmenter.batch_size=2", config="rgb_segmentation")  # fmt: skip
    assert (workdir / "data/cm2/segmenter.pth").is_file()
    run(workdir, *ON_HABITAT_SIM, "cm2.data.num_episodes=1", "cm2.data.every_n_steps=4",
        "habitat_baselines.num_updates=2", "habitat_baselines.checkpoint_interval=2",
        "habitat_baselines.log_interval=1")  # fmt: skip
    losses = [json.loads(x) for x in (workdir / "data/cm2/cm2/tb/losses.jsonl").read_text().splitlines()]
    assert [r["update"] for r in losses] == [0, 1]
    assert all(math.isfinite(r["loss"]) and r["loss_semantic"] > 0 for r in losses)
    run(workdir, *ON_HABITAT_SIM, "habitat_baselines.evaluate=True", "habitat_baselines.test_episode_count=1",
        "habitat.environment.max_episode_steps=8")  # fmt: skip
    stats = json.loads((workdir / "data/cm2/cm2/eval/stats_ckpt0_val_unseen.json").read_text())
    assert stats["num_episodes"] == 1 and stats["steps"] <= 8
    for key in ("TL", "NE", "OS", "SR", "SPL", "nDTW", "SDTW", "PCW"):
        assert math.isfinite(stats[key]), key
    run(workdir, *ON_HABITAT_SIM, "habitat_baselines.evaluate=True", "cm2.inference.enabled=True",
        "habitat_baselines.test_episode_count=1", "habitat.environment.max_episode_steps=6")  # fmt: skip
    predictions = json.loads((workdir / "data/cm2/cm2/predictions_test.json").read_text())
    assert len(predictions) == 1
    (path,) = predictions.values()
    assert 2 <= len(path) <= 7 and all(len(e["position"]) == 3 for e in path)
    # The agent stands on the exported navmesh, i.e. on the embedded floor (y = 0), not 0.2 m above it.
    assert all(abs(e["position"][1]) < 0.01 for e in path)
