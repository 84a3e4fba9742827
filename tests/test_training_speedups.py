"""Training speed-ups keep the math: channels_last (cm2.train.channels_last, the default) trains to the losses of
contiguous tensors (float32: to float rounding; bf16 autocast: to bf16 rounding), and its map batches really
are channels_last."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import torch
from tiny_config import TINY_MODEL

from cm2_habitat.data.dataset import CM2SampleDataset, collate
from cm2_habitat.data.synthetic import write_synthetic_store
from cm2_habitat.models import CM2, CM2Loss, CM2ModelConfig
from cm2_habitat.registration import compose_config, register_all
from cm2_habitat.trainer import CM2Trainer
from cm2_habitat.training import to_device
from habitat_extensions.conventions import MapGeometry
from habitat_extensions.text import EMBEDDED_TEXT_MODEL

register_all()


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("synthetic") / "store"
    write_synthetic_store(str(path), episodes=3, steps=5, map_size=64)
    return path


def train_losses(work: Path, store: Path, *overrides: str) -> list[float]:
    config = compose_config(
        "cm2",
        [
            "cm2.stage=train",
            *TINY_MODEL,
            "cm2.train.batch_size=2",
            "cm2.train.image_interval=0",
            "habitat_baselines.num_updates=4",
            f"cm2.data.store_path={store}",
            f"habitat_baselines.checkpoint_folder={work / 'ckpt'}",
            f"habitat_baselines.tensorboard_dir={work / 'tb'}",
            *overrides,
        ],
    )
    CM2Trainer(config).train()
    return [json.loads(line)["loss"] for line in (work / "tb" / "losses.jsonl").read_text().splitlines()]


# (first update: same weights; later: Adam amplifies the last-bit gradient differences of near-zero gradients)
@pytest.mark.parametrize(
    ("precision", "first_rtol", "rtol"), [("float32", 1e-6, 1e-3), ("bfloat16", 1e-2, 2e-2)]
)
def test_channels_last_trains_to_the_contiguous_losses(
    tmp_path: Path, store: Path, precision: str, first_rtol: float, rtol: float
) -> None:
    runs = {
        flag: train_losses(
            tmp_path / flag, store, f"cm2.train.channels_last={flag}", f"cm2.train.precision={precision}"
        )
        for flag in ("false", "true")
    }
    contiguous, channels_last = runs["false"], runs["true"]
    assert len(contiguous) == 4 and len(set(contiguous)) > 1  # it trained
    assert channels_last[0] == pytest.approx(contiguous[0], rel=first_rtol)
    assert channels_last == pytest.approx(contiguous, rel=rtol)


@pytest.mark.parametrize("variant", ["cm2", "cm2_gt"])
def test_channels_last_forward_matches_and_its_gradients_are_other_subgradients(
    store: Path, variant: str
) -> None:
    """Same weights, same batch, float32: the loss agrees to float rounding; the gradients do not agree to
    rounding, because the max-pool after the map encoders' first convolution sees exact ties on one-hot maps
    and the two layouts' last-bit rounding breaks them differently (why channels_last is off by default)."""
    geometry = MapGeometry(size=64)
    dataset = CM2SampleDataset(str(store), geometry, variant)
    batch = collate([dataset[i] for i in range(3)])
    config = CM2ModelConfig.from_preset(
        "cpu_small",
        variant=variant, map_size=64, feature_dim=16, num_heads=2, map_unet_widths=(4, 8, 8, 16),
        waypoint_unet_widths=(8, 8, 16, 16), trainable_bert_layers=0, dropout=0.0,
        text_encoder_name_or_path=EMBEDDED_TEXT_MODEL,
    )  # fmt: skip
    torch.manual_seed(0)
    model = CM2(config).train()
    results = []
    for channels_last in (False, False, True):
        net = copy.deepcopy(model)
        if channels_last:
            net = net.to(memory_format=torch.channels_last)
        loss = CM2Loss()(net(to_device(batch, torch.device("cpu"), channels_last)), batch)["loss"]
        loss.backward()
        grads = torch.cat([p.grad.flatten() for p in net.parameters() if p.grad is not None])
        results.append((loss.item(), grads))
    (loss_a, grads_a), (loss_again, grads_again), (loss_b, grads_b) = results
    assert loss_again == loss_a and torch.equal(grads_again, grads_a)  # deterministic per layout
    assert loss_b == pytest.approx(loss_a, rel=1e-6)
    difference = float((grads_b - grads_a).norm() / grads_a.norm())
    assert 1e-4 < difference < 0.5  # far above float rounding (~1e-6), yet the same descent direction
    assert float(torch.nn.functional.cosine_similarity(grads_a, grads_b, dim=0)) > 0.9


def test_to_device_makes_maps_channels_last_and_leaves_the_rest() -> None:
    batch = {"semantic_map_gt": torch.rand(2, 27, 8, 8), "waypoint_heatmaps": torch.rand(2, 10, 3, 3).contiguous(),
             "instruction_ids": torch.ones(2, 5, dtype=torch.int64), "occupancy_target": torch.zeros(2, 8, 8)}  # fmt: skip
    moved = to_device(batch, torch.device("cpu"), channels_last=True)
    assert moved["semantic_map_gt"].is_contiguous(memory_format=torch.channels_last)
    assert not moved["semantic_map_gt"].is_contiguous()
    assert moved["instruction_ids"].is_contiguous() and moved["occupancy_target"].is_contiguous()
    assert all(torch.equal(moved[k], batch[k]) for k in batch)
    kept = to_device(batch, torch.device("cpu"), channels_last=False)
    assert all(kept[k].is_contiguous() for k in kept)
