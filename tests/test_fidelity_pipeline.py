"""CM2 end to end under the authors' projection rule (``cm2.model.projection=authors``) on a tiny generated world:
the collected store holds their o_t and chi_hat histograms, the same wherever the segmenter runs, and a CM2
trains on it (and refuses it under the other rule)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import generate_world
from tiny_config import TINY_MODEL

from cm2_habitat.checkpoints import atomic_torch_save
from cm2_habitat.data.collect import collect_training_data
from cm2_habitat.data.store import SampleStore, StoreError
from cm2_habitat.models import RGBSegmentationUNet
from cm2_habitat.registration import compose_config, register_all
from cm2_habitat.trainer import CM2Trainer

register_all()

CAMERAS = [
    f"habitat.simulator.agents.main_agent.sim_sensors.{n}_sensor.{d}=64"
    for n in ("rgb", "depth", "semantic")
    for d in ("width", "height")
]


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("authors_rule")
    generate_world(work / "data", scenes=2, episodes_per_scene=2, timeout=600)
    torch.manual_seed(0)
    segmenter = RGBSegmentationUNet(use_depth=False, widths=(4, 8, 8, 16))
    atomic_torch_save(
        {"state_dict": segmenter.state_dict(), "use_depth": False, "widths": [4, 8, 8, 16]},
        work / "segmenter.pth",
    )
    return work


def config(work: Path, store: str, *overrides: str):
    return compose_config(
        "cm2",
        [
            *TINY_MODEL,
            *CAMERAS,
            "cm2.model.projection=authors",
            "cm2.data.every_n_steps=3",
            f"cm2.data.store_path={work / store}",
            f"cm2.segmenter.checkpoint={work / 'segmenter.pth'}",
            "cm2.segmenter.widths=[4,8,8,16]",
            "habitat_baselines.num_environments=2",
            f"habitat_baselines.checkpoint_folder={work / store}_ckpt",
            f"habitat_baselines.tensorboard_dir={work / store}_tb",
            "cm2.train.batch_size=2",
            "cm2.train.image_interval=0",
            "habitat_baselines.log_interval=1",
            *overrides,
        ],
    )


@pytest.mark.slow
def test_cm2_collects_and_trains_on_the_authors_inputs(work: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(work)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    collect_training_data(config(work, "workers", "cm2.segmenter.runs_in=env_workers"))
    collect_training_data(config(work, "main", "cm2.segmenter.runs_in=main"))
    workers, main = (
        SampleStore(str(work / "workers"), readonly=True),
        SampleStore(str(work / "main"), readonly=True),
    )
    try:
        assert workers.index() == main.index() and len(workers.index()) > 10
        seen = 0
        for key, t in workers.index():
            a, b = workers.get_sample(key, t), main.get_sample(key, t)
            assert sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k]) for k in a), (key, t)
            chi, occupancy = a["semantic_projection"], a["occupancy_input"]
            assert chi.shape == (27, 64, 64) and chi.dtype == np.uint8
            assert occupancy.shape == (3, 64, 64) and occupancy.dtype == np.uint8
            unseen = (chi == 9).all(0)  # 1/27 quantized
            seen += int((~unseen).sum())
            # Quantized histograms of the seen cells sum to ~255; unseen o_t cells hold the uniform 85s.
            assert np.all(np.abs(chi[:, ~unseen].astype(int).sum(0) - 255) <= 14)
            assert (occupancy == 85).all(0).any()
        assert seen > 0
        assert workers.meta()["settings"]["projection"] == "authors"
    finally:
        workers.close()
        main.close()
    CM2Trainer(config(work, "main", "cm2.stage=train", "habitat_baselines.num_updates=2")).train()
    lines = (work / "main_tb" / "losses.jsonl").read_text().splitlines()
    assert len(lines) == 2 and all(np.isfinite(json.loads(line)["loss"]) for line in lines)
    with pytest.raises(StoreError, match=r"projection: store 'authors', config 'plugin'"):
        CM2Trainer(
            config(
                work,
                "main",
                "cm2.stage=train",
                "cm2.model.projection=plugin",
                "habitat_baselines.num_updates=1",
            )
        ).train()
