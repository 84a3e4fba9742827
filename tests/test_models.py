"""CM2 networks: shapes, gradients, masking, ablation switches, overfitting, missing weights."""

from __future__ import annotations

import dataclasses

import pytest
import torch
import torchvision
from conftest import skip_where_bf16_is_emulated

from cm2_habitat.models import (
    CM2,
    CM2Loss,
    CM2ModelConfig,
    InstructionEncoder,
    MapEncoder,
    MapPredictor,
    RGBSegmentationUNet,
)
from cm2_habitat.models.map_encoder import one_hot_conv2d
from cm2_habitat.models.precision import autocast, resolve_precision
from cm2_habitat.models.unet import concat_at_bottleneck
from habitat_extensions.conventions import NUM_OCCUPANCY_CLASSES, NUM_WAYPOINTS
from habitat_extensions.semantics import NUM_CM2_CLASSES
from habitat_extensions.text import EMBEDDED_TEXT_MODEL, TextModelNotFoundError

# Small enough to train on one CPU core in seconds; every architectural piece is still there.
SMALL = CM2ModelConfig.from_preset(
    "cpu_small",
    text_encoder_name_or_path=EMBEDDED_TEXT_MODEL,
    feature_dim=32,
    num_heads=2,
    map_size=64,
    map_unet_widths=(8, 8, 16, 16),
    waypoint_unet_widths=(16, 16, 32, 32),
    dropout=0.0,
)
FULL = CM2ModelConfig(text_encoder_name_or_path=EMBEDDED_TEXT_MODEL)


def make_batch(
    config: CM2ModelConfig, batch_size: int, words: int = 7, seed: int = 0
) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    size, heatmap = config.map_size, config.geometry.heatmap_size
    mask = torch.ones(batch_size, words, dtype=torch.long)
    mask[0, words - 3 :] = 0  # the first instruction is shorter: three padding tokens
    batch = {
        "occupancy_input": torch.rand(batch_size, NUM_OCCUPANCY_CLASSES, size, size, generator=generator),
        "semantic_projection": torch.rand(batch_size, NUM_CM2_CLASSES, size, size, generator=generator),
        "instruction_ids": torch.randint(1000, 5000, (batch_size, words), generator=generator),
        "instruction_mask": mask,
        "start_heatmap": torch.rand(batch_size, 1, heatmap, heatmap, generator=generator),
    }
    # cm2_gt's input: class ids, as the one transform (observations.model_inputs) gives them.
    batch["semantic_map_gt"] = torch.randint(
        0, NUM_CM2_CLASSES, (batch_size, size, size), generator=generator
    )
    return batch


@pytest.fixture(scope="module")
def full_model() -> CM2:
    torch.manual_seed(0)
    return CM2(FULL).eval()


@pytest.mark.parametrize("batch_size", [1, 2])
def test_full_model_output_shapes(full_model: CM2, batch_size: int) -> None:
    batch = make_batch(FULL, batch_size)
    with torch.no_grad():
        outputs = full_model(batch)
    n_tokens, words = 12 * 12, batch["instruction_ids"].shape[1]
    assert {k: tuple(v.shape) for k, v in outputs.items()} == {
        "occupancy_logits": (batch_size, 3, 192, 192),
        "semantic_logits": (batch_size, 27, 192, 192),
        "map_attention": (batch_size, n_tokens, words),
        "path_attention": (batch_size, n_tokens, words),
        "waypoint_heatmaps": (batch_size, NUM_WAYPOINTS, 24, 24),
        "traversed_logits": (batch_size, NUM_WAYPOINTS),
    }
    assert all(torch.isfinite(v).all() for v in outputs.values())


def test_encoded_instruction_is_reused(full_model: CM2) -> None:
    batch = make_batch(FULL, 2)
    with torch.no_grad():
        direct = full_model(batch)
        features, mask = full_model.encode_instruction(batch["instruction_ids"], batch["instruction_mask"])
        assert features.shape == (2, 7, 128) and mask.dtype == torch.bool
        reused = dict(batch, instruction_features=features)
        del reused["instruction_ids"]
        cached = full_model(reused)
    for key in direct:
        torch.testing.assert_close(cached[key], direct[key])


def test_padded_tokens_are_masked() -> None:
    torch.manual_seed(0)
    model = CM2(SMALL).eval()
    batch = make_batch(SMALL, 2)
    changed = dict(batch, instruction_ids=batch["instruction_ids"].clone())
    changed["instruction_ids"][0, -3:] = torch.tensor([2000, 2001, 2002])  # only the padded positions
    with torch.no_grad():
        outputs, outputs_changed = model(batch), model(changed)
    for key in outputs:
        torch.testing.assert_close(outputs_changed[key], outputs[key], atol=1e-5, rtol=1e-5)
    for key in ("map_attention", "path_attention"):
        assert outputs[key][0, :, -3:].abs().max() == 0.0
        torch.testing.assert_close(outputs[key].sum(dim=-1), torch.ones(2, 16))
    # A real token does matter (the test would pass vacuously if the instruction were ignored).
    real_changed = dict(batch, instruction_ids=batch["instruction_ids"].clone())
    real_changed["instruction_ids"][0, 1] = 4321
    with torch.no_grad():
        diff = (model(real_changed)["waypoint_heatmaps"][0] - outputs["waypoint_heatmaps"][0]).abs().max()
    assert diff > 1e-4


def _train_step_gradients(model: CM2, batch: dict[str, torch.Tensor]) -> None:
    model.train()
    model.zero_grad()
    outputs = model(batch)
    # Every output, including the attention maps, so that every parameter has a path to the scalar.
    sum(v.float().square().mean() for v in outputs.values()).backward()


def test_gradients_reach_trainable_and_not_frozen_parameters() -> None:
    torch.manual_seed(0)
    model = CM2(SMALL)
    _train_step_gradients(model, make_batch(SMALL, 2))
    bert_layers = model.text_encoder.transformer.encoder.layer
    last_layer = {id(p) for p in bert_layers[-1].parameters()}
    for name, parameter in model.named_parameters():
        if name.startswith("text_encoder.transformer."):
            assert parameter.requires_grad == (id(parameter) in last_layer), name
        if parameter.requires_grad:
            assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name
        else:
            assert parameter.grad is None, name
    n_frozen = sum(not p.requires_grad for p in model.parameters())
    assert n_frozen > 50  # embeddings + 5 of the 6 MiniLM layers
    assert not bert_layers[0].training and bert_layers[-1].training


def test_zero_trainable_bert_layers_freezes_the_transformer() -> None:
    encoder = InstructionEncoder(EMBEDDED_TEXT_MODEL, feature_dim=16, trainable_layers=0)
    trainable = [n for n, p in encoder.named_parameters() if p.requires_grad]
    assert trainable == ["projection.weight", "projection.bias"]
    assert encoder.hidden_size == 384
    with pytest.raises(ValueError, match="trainable_layers"):
        InstructionEncoder(EMBEDDED_TEXT_MODEL, trainable_layers=7)


def test_without_map_attention_map_prediction_ignores_the_instruction() -> None:
    predictor = MapPredictor(feature_dim=32, map_size=64, unet_widths=(8, 8, 16, 16), use_map_attention=False)
    assert not hasattr(predictor, "attention") and not hasattr(predictor, "occupancy_encoder")
    assert predictor.occupancy_unet.bottleneck[0].in_channels == 16  # nothing concatenated at the bottleneck
    batch = make_batch(SMALL, 2)
    outputs = predictor(batch["occupancy_input"], batch["semantic_projection"])  # no instruction at all
    assert set(outputs) == {"occupancy_logits", "semantic_logits"}

    torch.manual_seed(0)
    model = CM2(dataclasses.replace(SMALL, use_map_attention=False))
    outputs = model(batch)
    assert "map_attention" not in outputs
    (outputs["occupancy_logits"].mean() + outputs["semantic_logits"].mean()).backward()
    assert all(p.grad is None for p in model.text_encoder.parameters())
    assert all(p.grad is not None for p in model.map_predictor.parameters())
    model.eval()
    other = dict(batch, instruction_ids=torch.randint(1000, 5000, batch["instruction_ids"].shape))
    with torch.no_grad():
        torch.testing.assert_close(model(other)["semantic_logits"], model(batch)["semantic_logits"])


def test_with_map_attention_map_prediction_uses_the_instruction() -> None:
    torch.manual_seed(0)
    model = CM2(SMALL)
    outputs = model(make_batch(SMALL, 2))
    (outputs["occupancy_logits"].mean() + outputs["semantic_logits"].mean()).backward()
    assert model.text_encoder.projection.weight.grad.abs().sum() > 0
    assert model.map_predictor.occupancy_unet.bottleneck[0].in_channels == 16 + 32


def test_without_start_heatmap_there_is_no_start_input_channel() -> None:
    with_start = CM2(SMALL)
    without_start = CM2(dataclasses.replace(SMALL, use_start_heatmap=False))
    first_conv = lambda m: m.waypoint_predictor.unet.encoder[0][0]  # noqa: E731
    assert first_conv(with_start).in_channels == SMALL.feature_dim + 1
    assert first_conv(without_start).in_channels == SMALL.feature_dim
    batch = make_batch(SMALL, 2)
    del batch["start_heatmap"]
    assert without_start(batch)["waypoint_heatmaps"].shape == (2, NUM_WAYPOINTS, 8, 8)
    with pytest.raises(ValueError, match="start heatmap"):
        with_start(batch)


def test_cm2_gt_predicts_the_path_from_the_ground_truth_map() -> None:
    model = CM2(dataclasses.replace(SMALL, variant="cm2_gt"))
    assert not hasattr(model, "map_predictor")
    batch = make_batch(SMALL, 2)
    for key in ("occupancy_input", "semantic_projection"):
        del batch[key]
    outputs = model(batch)
    assert set(outputs) == {"waypoint_heatmaps", "traversed_logits", "path_attention"}
    assert outputs["path_attention"].shape == (2, 16, 7)
    with pytest.raises(ValueError, match="variant"):
        CM2ModelConfig(variant="cm3")


@pytest.mark.parametrize(
    "conv",
    [
        torch.nn.Conv2d(5, 8, 7, stride=2, padding=3, bias=False),  # the ResNet's conv1
        torch.nn.Conv2d(5, 4, 3, stride=1, padding=1),  # with a bias
        torch.nn.Conv2d(5, 4, (3, 5), stride=(2, 1), padding=(0, 2)),
    ],
)
def test_one_hot_conv2d_is_the_convolution_of_the_one_hot_maps(conv: torch.nn.Conv2d) -> None:
    """The same function and weight gradient as the convolution of the one-hot maps (float64: to 1e-12)."""
    torch.manual_seed(0)
    conv = conv.double()
    ids = torch.randint(0, 5, (2, 13, 11))
    ids[0, :4] = 4  # a patch of one class, and every class somewhere
    one_hot = torch.nn.functional.one_hot(ids, 5).permute(0, 3, 1, 2).double()
    expected = conv(one_hot)
    weights = torch.randn_like(expected)
    expected_grads = torch.autograd.grad((expected * weights).sum(), list(conv.parameters()))
    got = one_hot_conv2d(ids, conv)
    assert got.shape == expected.shape and torch.allclose(got, expected, rtol=0, atol=1e-12)
    grads = torch.autograd.grad((got * weights).sum(), list(conv.parameters()))
    assert all(torch.allclose(g, e, rtol=0, atol=1e-10) for g, e in zip(grads, expected_grads))
    with pytest.raises(ValueError, match=r"class ids must lie in \[0, 5\) for this encoder, got \[0, 5\]"):
        one_hot_conv2d(torch.tensor([[[0, 5]]]), conv)


def test_cm2_gt_reads_class_ids_as_their_one_hot_maps() -> None:
    """The map encoder's fast path for class ids gives the outputs of their one-hot maps (eval and train)."""
    torch.manual_seed(0)
    model = CM2(dataclasses.replace(SMALL, variant="cm2_gt")).double()
    batch = {k: v.double() if v.is_floating_point() else v for k, v in make_batch(SMALL, 2).items()}
    one_hot = torch.nn.functional.one_hot(batch["semantic_map_gt"], NUM_CM2_CLASSES).permute(0, 3, 1, 2)
    for mode in (model.eval, model.train):
        mode()
        torch.manual_seed(1)  # the same dropout masks (the text encoder's) in train mode
        from_ids = model(batch)
        torch.manual_seed(1)
        from_one_hot = model({**batch, "semantic_map_gt": one_hot.double()})
        for key in ("waypoint_heatmaps", "traversed_logits"):
            assert torch.allclose(from_ids[key], from_one_hot[key], rtol=0, atol=1e-9), key


def _learnable_targets(batch: dict[str, torch.Tensor], config: CM2ModelConfig) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(1)
    batch_size, heatmap = batch["start_heatmap"].shape[0], config.geometry.heatmap_size
    centres = torch.rand(batch_size, config.num_waypoints, 2, generator=generator) * heatmap
    grid = torch.arange(heatmap) + 0.5
    heatmaps = torch.exp(
        -(
            (grid[:, None] - centres[..., 0, None, None]) ** 2
            + (grid[None, :] - centres[..., 1, None, None]) ** 2
        )
        / 2
    )
    return {
        "occupancy_target": batch["occupancy_input"].argmax(dim=1),
        "semantic_target": batch["semantic_projection"].argmax(dim=1),
        "waypoint_heatmaps": heatmaps,
        "waypoint_visible": torch.ones(batch_size, config.num_waypoints),
        "waypoint_traversed": (
            torch.rand(batch_size, config.num_waypoints, generator=generator) > 0.5
        ).float(),
    }


def overfit(
    config: CM2ModelConfig, batch_size: int, steps: int, dtype: torch.dtype = torch.float32
) -> tuple[dict[str, float], dict[str, float]]:
    """The loss terms of the first and the last of ``steps`` Adam steps (lr 3e-3) on one batch of learnable
    targets, the frozen transformer's features encoded once, under :func:`autocast` to ``dtype`` (outputs cast
    to fp32 for the loss, as the trainer does)."""
    torch.manual_seed(0)
    model, criterion = CM2(config), CM2Loss()
    batch = make_batch(config, batch_size)
    targets = _learnable_targets(batch, config)
    with torch.no_grad():
        batch["instruction_features"], _ = model.encode_instruction(
            batch["instruction_ids"], batch["instruction_mask"]
        )
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    model.train()
    losses: list[dict[str, float]] = []
    for _ in range(steps):
        optimizer.zero_grad()
        with autocast(dtype, "cpu"):
            outputs = model(batch)
        terms = criterion({k: v.float() for k, v in outputs.items()}, targets)
        terms["loss"].backward()
        optimizer.step()
        losses.append({k: v.item() for k, v in terms.items()})
    return losses[0], losses[-1]


EMULATED_BF16 = skip_where_bf16_is_emulated(
    "150 bf16 steps take ~110 s here against ~15 in fp32 (test_training_speedups still trains under bf16)"
)


@pytest.mark.parametrize("precision", ["float32", pytest.param("bfloat16", marks=EMULATED_BF16)])
def test_overfitting_a_few_samples_drives_every_loss_term_down(precision: str) -> None:
    """Every head learns from the one joint loss (L_m summed over pixels as in the paper): the waypoint,
    occupancy and traversed terms fall tenfold in 150 steps, the 27-class semantic term at least halves.
    Also under bf16 autocast, the trainer's mixed precision (outputs cast to fp32 for the loss)."""
    # 32 x 32 maps (2 x 2 tokens, 4 x 4 heatmaps) and a frozen transformer encoded once keep this at ~10 s.
    config = dataclasses.replace(SMALL, trainable_bert_layers=0, map_size=32)
    first, last = overfit(config, 2, 150, resolve_precision(precision, "cpu"))
    for term in ("loss_waypoint", "loss_occupancy", "loss_traversed"):
        assert last[term] < first[term] / 10, (term, first, last)
    assert last["loss_semantic"] < first["loss_semantic"] / 2, (first, last)
    assert last["loss"] < first["loss"] / 2, (first, last)


def test_map_encoder_token_grid() -> None:
    encoder = MapEncoder(NUM_CM2_CLASSES, feature_dim=128).eval()
    with torch.no_grad():
        tokens, grid = encoder(torch.rand(1, NUM_CM2_CLASSES, 192, 192))
        assert tokens.shape == (1, 144, 128) and grid == (12, 12)
        tokens, grid = MapEncoder(3, feature_dim=16).eval()(torch.rand(1, 3, 384, 384))
        assert tokens.shape == (1, 576, 16) and grid == (24, 24)


def test_map_encoder_loads_local_imagenet_weights(tmp_path) -> None:
    reference = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(reference.state_dict(), path)
    encoder = MapEncoder(5, feature_dim=8, imagenet_weights_path=str(path))
    expected = reference.conv1.weight.mean(dim=1, keepdim=True).repeat(1, 5, 1, 1)
    torch.testing.assert_close(encoder.backbone[0].weight, expected)
    torch.testing.assert_close(encoder.backbone[6][0].conv1.weight, reference.layer3[0].conv1.weight)


def test_missing_weights_raise_a_clear_error(tmp_path) -> None:
    with pytest.raises(TextModelNotFoundError, match="does not exist"):
        InstructionEncoder(str(tmp_path / "no-such-bert"))
    with pytest.raises(TextModelNotFoundError, match="not available locally"):
        InstructionEncoder("no-such-org/no-such-bert-model")
    with pytest.raises(FileNotFoundError, match="ImageNet ResNet18 weights"):
        MapEncoder(3, imagenet_weights_path=str(tmp_path / "missing.pth"))


@pytest.mark.parametrize("use_depth", [False, True])
def test_rgb_segmentation_unet_shapes(use_depth: bool) -> None:
    network = RGBSegmentationUNet(use_depth=use_depth, widths=(8, 8, 16, 16)).eval()
    with torch.no_grad():
        logits = network(torch.rand(2, 4 if use_depth else 3, 256, 256))
    assert logits.shape == (2, NUM_CM2_CLASSES, 256, 256)
    with pytest.raises(ValueError, match="input channels"):
        network(torch.rand(1, 5, 32, 32))


def test_bottleneck_features_are_resized_to_the_bottleneck_and_required() -> None:
    x = torch.zeros(2, 3, 4, 4)
    features = torch.arange(2 * 2 * 2 * 2, dtype=torch.float32).view(2, 2, 2, 2)
    joined = concat_at_bottleneck(x, features)
    assert joined.shape == (2, 5, 4, 4)
    # Bilinear 2 x 2 -> 4 x 4 (align_corners=False): corners keep their value, the mean is kept.
    assert joined[0, 3, 0, 0].item() == 0.0 and joined[1, 4, 3, 3].item() == 15.0
    assert torch.allclose(joined[:, 3:].mean(dim=(2, 3)), features.mean(dim=(2, 3)))
    with pytest.raises(ValueError, match="pass bottleneck_features"):
        concat_at_bottleneck(x, None)
