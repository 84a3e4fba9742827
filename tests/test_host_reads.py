"""Training without a host read per update: the loss terms read every few updates are the losses read every
update, a non-finite loss between two reads still stops the run and names its update, the step's own code
reads nothing on the host between reads, and the instruction ids stay on the host for the text encoder; the
segmenter's pretraining reads its loss as rarely."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from tiny_config import logged_losses, tiny_training_config

from cm2_habitat.checkpoints import list_checkpoints
from cm2_habitat.data.synthetic import write_synthetic_store
from cm2_habitat.registration import register_all
from cm2_habitat.trainer import CM2Trainer
from cm2_habitat.training import HOST_KEYS, NonFiniteLossError, loss_read_interval, to_device

register_all()

STEP_CODE = (  # where the training step lives; the text encoder's cache works on host tensors by design
    "cm2_habitat/training.py",
    "cm2_habitat/models/metrics.py",
    "cm2_habitat/models/losses.py",
    "cm2_habitat/models/cm2.py",
    "cm2_habitat/models/inputs.py",
    "cm2_habitat/models/map_predictor.py",
    "cm2_habitat/models/map_encoder.py",
    "cm2_habitat/models/attention.py",
    "cm2_habitat/models/waypoint_predictor.py",
    "cm2_habitat/models/unet.py",
)
HOST_READS = ("item", "tolist", "numpy", "cpu", "__bool__", "__float__", "__int__")


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("synthetic") / "store"
    write_synthetic_store(str(path), episodes=3, steps=5, map_size=64)
    return path


def _run(tmp: Path, store: Path, *overrides: str) -> None:
    tmp.mkdir(exist_ok=True)
    (tmp / "store").symlink_to(store)
    CM2Trainer(
        tiny_training_config(
            tmp, "habitat_baselines.num_updates=8", "habitat_baselines.checkpoint_interval=100", *overrides
        )
    ).train()


def test_losses_read_every_four_updates_are_the_losses_read_every_update(tmp_path: Path, store: Path) -> None:
    _run(tmp_path / "every", store, "cm2.train.loss_read_interval=1")
    _run(tmp_path / "fourth", store, "cm2.train.loss_read_interval=4", "habitat_baselines.log_interval=4")
    every, fourth = logged_losses(tmp_path / "every"), logged_losses(tmp_path / "fourth")
    assert [r["update"] for r in fourth] == list(range(8))
    assert every == fourth  # bitwise: the reads move, the arithmetic does not
    assert len({r["loss"] for r in every}) > 1


def test_the_interval_is_every_update_on_the_cpu_and_the_log_interval_on_a_gpu() -> None:
    config = tiny_training_config(Path("/nonexistent"), "habitat_baselines.log_interval=25")
    assert loss_read_interval(config, torch.device("cpu")) == 1
    assert loss_read_interval(config, torch.device("cuda", 0)) == 25
    config = tiny_training_config(Path("/nonexistent"), "cm2.train.loss_read_interval=5")
    assert loss_read_interval(config, torch.device("cuda", 0)) == 5


def test_a_non_finite_loss_between_reads_names_its_update_and_saves_nothing(
    tmp_path: Path, store: Path, monkeypatch
) -> None:
    from cm2_habitat.models import losses as loss_module

    original, calls = loss_module.CM2Loss.forward, {"n": 0}

    def forward(self, outputs, targets):
        result = original(self, outputs, targets)
        calls["n"] += 1
        if calls["n"] == 2:  # update 1, read with updates 0..3
            result["loss"] = result["loss"] * float("inf")
        return result

    monkeypatch.setattr(loss_module.CM2Loss, "forward", forward)
    with pytest.raises(
        NonFiniteLossError,
        match=r"at update 1 .*updates 1 to 2 stepped on it, so resume from the last checkpoint",
    ):
        _run(tmp_path, store, "cm2.train.loss_read_interval=4", "habitat_baselines.log_interval=4")
    assert calls["n"] == 4  # found at the read after update 3, before update 3 stepped
    assert list_checkpoints(str(tmp_path / "ckpt")) == []  # no state past the non-finite update is kept


def test_a_non_finite_segmenter_loss_between_reads_names_its_update_and_saves_nothing(
    tmp_path: Path, monkeypatch
) -> None:
    import numpy as np

    from cm2_habitat.data.store import SampleStore
    from cm2_habitat.registration import compose_config
    from cm2_habitat.training import train_segmenter

    rng = np.random.default_rng(0)
    frames = [
        {
            "rgb": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
            "label": rng.integers(0, 27, (32, 32), dtype=np.uint8),
        }
        for _ in range(4)
    ]
    with SampleStore(tmp_path / "frames") as frame_store:
        frame_store.write_episodes([("e0", {}, frames, {})])
    config = compose_config(
        "rgb_segmentation",
        [
            f"cm2.segmenter.frames_path={tmp_path / 'frames'}",
            f"cm2.segmenter.checkpoint={tmp_path / 'segmenter.pth'}",
            "cm2.segmenter.num_updates=8",
            "cm2.segmenter.batch_size=2",
            "cm2.train.loss_read_interval=4",
            "habitat_baselines.log_interval=100",
            f"habitat_baselines.tensorboard_dir={tmp_path / 'tb'}",
        ],
    )
    original, calls = torch.nn.functional.cross_entropy, {"n": 0}

    def cross_entropy(*args, **kwargs):
        calls["n"] += 1
        loss = original(*args, **kwargs)
        return loss * float("nan") if calls["n"] == 2 else loss  # update 1, read with updates 0..3

    monkeypatch.setattr(torch.nn.functional, "cross_entropy", cross_entropy)
    with pytest.raises(
        NonFiniteLossError, match=r"segmenter loss is not finite at update 1 .*nothing was saved"
    ):
        train_segmenter(config, torch.device("cpu"))
    assert calls["n"] == 4  # found at the read of update 3 (update 0 is a log line, read too)
    assert not (tmp_path / "segmenter.pth").exists()


def test_the_step_reads_nothing_on_the_host_between_loss_reads(
    tmp_path: Path, store: Path, monkeypatch
) -> None:
    """Every host read (``.item()``, ``.tolist()``, ``.cpu()``, ``bool()``, ...) the training step's own code
    makes, by update: only the updates whose losses are read (3 and 7 of 8, every 4) have any. On a GPU each
    would wait for the device."""
    import cm2_habitat.training as training

    reads: dict[int, list[str]] = {}
    update = {"n": -1}
    original_to_device = training.to_device

    def counted_to_device(*args, **kwargs):
        update["n"] += 1
        return original_to_device(*args, **kwargs)

    def counting(name: str):
        method = getattr(torch.Tensor, name)

        def wrapper(self, *args, **kwargs):
            caller = sys._getframe(1).f_code.co_filename.replace("\\", "/")
            if update["n"] >= 0 and caller.endswith(STEP_CODE):
                line = sys._getframe(1).f_lineno
                reads.setdefault(update["n"], []).append(f"{name} {caller.rsplit('/', 1)[-1]}:{line}")
            return method(self, *args, **kwargs)

        return wrapper

    monkeypatch.setattr(training, "to_device", counted_to_device)
    for name in HOST_READS:
        monkeypatch.setattr(torch.Tensor, name, counting(name))
    _run(
        tmp_path,
        store,
        "cm2.train.loss_read_interval=4",
        "habitat_baselines.log_interval=4",
        "cm2.train.resume_interval=0",
    )
    assert update["n"] == 7
    assert set(reads) <= {3, 7}, {u: r for u, r in reads.items() if u not in (3, 7)}
    assert 3 in reads  # the counting sees the reads that are due


def test_instruction_ids_stay_on_the_host_and_maps_travel_compact() -> None:
    batch = {
        "instruction_ids": torch.ones(2, 5, dtype=torch.int64),
        "instruction_mask": torch.ones(2, 5, dtype=torch.int64),
        "occupancy_input": torch.zeros(2, 3, 8, 8, dtype=torch.uint8),
    }
    moved = to_device(batch, torch.device("cpu"), channels_last=True)
    assert set(HOST_KEYS) == {"instruction_ids", "instruction_mask"}
    assert all(moved[k] is batch[k] for k in HOST_KEYS)
    assert moved["occupancy_input"].dtype == torch.uint8
    assert moved["occupancy_input"].is_contiguous(memory_format=torch.channels_last)
