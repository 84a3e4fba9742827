"""Model presets: the faithful (paper / authors' code) architecture by default, cpu_small = the original network.

The parameter counts are this code's (docs/fidelity.md compares them with the authors'); the cpu_small
reference numbers were measured on the network before presets existed, so any drift of the small preset fails.
"""

from __future__ import annotations

import dataclasses
import re

import pytest
import torch
import torchvision
from conftest import skip_where_bf16_is_emulated
from omegaconf import OmegaConf

from cm2_habitat.configs import CM2Config, model_config
from cm2_habitat.models import (
    CM2,
    MODEL_PRESETS,
    CM2Loss,
    CM2ModelConfig,
    CrossModalAttention,
    MapEncoder,
    ResNetUNet,
)
from cm2_habitat.models.precision import autocast, resolve_precision
from cm2_habitat.registration import compose_config, register_all
from habitat_extensions.conventions import NUM_WAYPOINTS
from habitat_extensions.text import EMBEDDED_TEXT_MODEL
from tests.test_models import _learnable_targets, make_batch, overfit

register_all()

FAITHFUL = CM2ModelConfig(text_encoder_name_or_path=EMBEDDED_TEXT_MODEL)
CPU_SMALL = CM2ModelConfig.from_preset("cpu_small", text_encoder_name_or_path=EMBEDDED_TEXT_MODEL)


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def _module_counts(model: CM2) -> dict[str, int]:
    counts = {
        name: _count(getattr(model, name))
        for name in ("text_encoder", "semantic_encoder", "path_attention", "waypoint_predictor")
    }
    if hasattr(model, "map_predictor"):
        for name in ("occupancy_encoder", "attention", "occupancy_unet", "semantic_unet"):
            counts[f"map_predictor.{name}"] = _count(getattr(model.map_predictor, name))
    counts["all"] = _count(model)
    return counts


def test_the_dataclass_defaults_are_the_faithful_preset() -> None:
    assert CM2ModelConfig() == CM2ModelConfig.from_preset("faithful")
    assert FAITHFUL.describe() == "faithful (random init)"
    hydra_default = model_config(OmegaConf.structured(CM2Config))
    assert hydra_default == CM2ModelConfig.from_preset(
        "faithful", text_encoder_name_or_path=EMBEDDED_TEXT_MODEL
    )
    with pytest.raises(ValueError, match="preset must be one of"):
        CM2ModelConfig.from_preset("huge")


@pytest.fixture(scope="module")
def faithful_model() -> CM2:
    torch.manual_seed(0)
    return CM2(FAITHFUL).eval()


def test_faithful_parameter_counts_per_module(faithful_model: CM2) -> None:
    assert _module_counts(faithful_model) == {
        "text_encoder": 22_762_496,  # MiniLM-L6 (22.7M) + the 384 -> 128 projection
        "semantic_encoder": 905_792,  # ResNet18 conv1 (27 ch) .. layer2 + 3x3 stride-2 conv to 128
        "path_attention": 933_376,  # 4 layers x (text + map branches), 8 heads, d_ff 64
        "waypoint_predictor": 1_795_940,  # ResNet18 stem .. layer2 UNet + traversed head
        "map_predictor.occupancy_encoder": 830_528,
        "map_predictor.attention": 933_376,
        "map_predictor.occupancy_unet": 5_048_387,  # ResNet18 .. layer3, decoder 256 / 256 / 128 / 64
        "map_predictor.semantic_unet": 5_150_171,
        "all": 38_360_066,
    }
    predictor = faithful_model.map_predictor
    assert [block[0].out_channels for block in predictor.occupancy_unet.decoder] == [256, 256, 128, 64]
    assert predictor.occupancy_unet.bottleneck[0].in_channels == 256 + 128  # layer3 + H^o
    assert predictor.semantic_unet.encoder[0][0].in_channels == 3 + 27
    assert len(faithful_model.path_attention.layers) == 4
    layer = faithful_model.path_attention.layers[0]
    assert layer.cross_attention.num_heads == 8 and layer.map_feed_forward[0].out_features == 64
    waypoint_unet = faithful_model.waypoint_predictor.unet
    assert isinstance(waypoint_unet, ResNetUNet) and len(waypoint_unet.encoder) == 3
    assert [block[0].out_channels for block in waypoint_unet.decoder] == [128, 128, 64]


@pytest.mark.parametrize("variant", ["cm2", "cm2_gt"])
def test_faithful_output_shapes(faithful_model: CM2, variant: str) -> None:
    model = faithful_model
    if variant == "cm2_gt":
        torch.manual_seed(0)
        model = CM2(dataclasses.replace(FAITHFUL, variant="cm2_gt")).eval()
        assert not hasattr(model, "map_predictor")
        assert _count(model) == 22_762_496 + 905_792 + 933_376 + 1_795_940
    batch = make_batch(FAITHFUL, 2)
    with torch.no_grad():
        outputs = model(batch)
    shapes = {k: tuple(v.shape) for k, v in outputs.items()}
    expected = {
        "path_attention": (2, 144, 7),
        "waypoint_heatmaps": (2, NUM_WAYPOINTS, 24, 24),
        "traversed_logits": (2, NUM_WAYPOINTS),
    }
    if variant == "cm2":
        expected |= {
            "occupancy_logits": (2, 3, 192, 192),
            "semantic_logits": (2, 27, 192, 192),
            "map_attention": (2, 144, 7),
        }
    assert shapes == expected
    assert all(torch.isfinite(v).all() for v in outputs.values())
    # Padded words get no attention in any layer's output.
    assert outputs["path_attention"][0, :, -3:].abs().max() == 0.0


# Measured on the network before presets existed (seed 0, tests.test_models.make_batch(config, 2), fp32).
CPU_SMALL_REFERENCE = {
    "cm2": {
        "counts": {
            "text_encoder": 22_762_496,
            "semantic_encoder": 2_890_944,
            "path_attention": 465_920,
            "waypoint_predictor": 2_144_212,
            "map_predictor.occupancy_encoder": 2_815_680,
            "map_predictor.attention": 465_920,
            "map_predictor.occupancy_unet": 381_043,
            "map_predictor.semantic_unet": 383_203,
            "all": 32_309_418,
        },
        "sums": {
            "occupancy_logits": (8012.152102542575, 39847.76176328445),
            "semantic_logits": (-37946.246780276066, 312060.8310607576),
            "waypoint_heatmaps": (1025.8012012476102, 4743.6396290576085),
            "traversed_logits": (-0.9091554135084152, 4.42303179204464),
        },
    },
    "cm2_gt": {
        "counts": {
            "text_encoder": 22_762_496,
            "semantic_encoder": 2_890_944,
            "path_attention": 465_920,
            "waypoint_predictor": 2_144_212,
            "all": 28_263_572,
        },
        "sums": {
            "waypoint_heatmaps": (471.4150459502125, 3743.455606866977),
            "traversed_logits": (0.7382390573620796, 4.192396454513073),
        },
    },
}


@pytest.mark.parametrize("variant", ["cm2", "cm2_gt"])
def test_cpu_small_is_the_original_network(variant: str) -> None:
    torch.manual_seed(0)
    model = CM2(dataclasses.replace(CPU_SMALL, variant=variant)).eval()
    reference = CPU_SMALL_REFERENCE[variant]
    assert _module_counts(model) == reference["counts"]
    with torch.no_grad():
        outputs = model(make_batch(CPU_SMALL, 2))
    for key, (total, absolute) in reference["sums"].items():
        value = outputs[key].double()
        assert value.sum().item() == pytest.approx(total, rel=1e-5, abs=1e-3), key
        assert value.abs().sum().item() == pytest.approx(absolute, rel=1e-5), key


def test_presets_and_explicit_keys_compose() -> None:
    """The embedded CPU configs name cpu_small, the MP3D ones faithful; explicit keys override the preset."""
    embedded, mp3d = compose_config("cm2_gt", ()), compose_config("mp3d/cm2", ())
    assert model_config(embedded.cm2) == CM2ModelConfig.from_preset(
        "cpu_small", variant="cm2_gt", text_encoder_name_or_path=EMBEDDED_TEXT_MODEL
    )
    assert model_config(mp3d.cm2).preset == "faithful" and model_config(mp3d.cm2).map_unet == "resnet18"
    tiny = model_config(
        compose_config("cm2", ("cm2.model.map_unet_widths=[4,8,8,16]", "cm2.model.num_heads=2")).cm2
    )
    assert (tiny.preset, tiny.map_unet_widths, tiny.num_heads, tiny.attention_depth) == (
        "cpu_small",
        (4, 8, 8, 16),
        2,
        1,
    )
    assert tiny.describe() == "cpu_small + num_heads=2, map_unet_widths=(4, 8, 8, 16) (random init)"
    mixed = model_config(compose_config("mp3d/cm2", ("cm2.model.attention_depth=2",)).cm2)
    assert (mixed.attention_depth, mixed.num_heads, mixed.map_unet) == (2, 8, "resnet18")
    with pytest.raises(ValueError, match=r"map_unet_widths is set but cm2\.model\.map_unet is 'resnet18'"):
        model_config(compose_config("mp3d/cm2", ("cm2.model.map_unet_widths=[4,8,8,16]",)).cm2)


def test_the_full_budget_trains_the_faithful_preset_and_the_cpu_budgets_keep_their_hashes() -> None:
    from experiments.variants import BUDGETS, MODEL_SPECS, model_overrides, plan

    for name in ("smoke", "small", "medium"):
        assert BUDGETS[name].model_preset == "cpu_small"
        variants = plan(BUDGETS[name])
        for model, spec in MODEL_SPECS.items():
            # Exactly the spec's overrides, as before presets: the cached results' hashes are unchanged.
            assert variants[f"model_{model}"].config["overrides"] == spec["overrides"], (name, model)
    full = plan(BUDGETS["full"])
    for model in MODEL_SPECS:
        assert full[f"model_{model}"].config["overrides"]["cm2.model.preset"] == "faithful"
        assert model_overrides(BUDGETS["full"], model)["cm2.model.preset"] == "faithful"


def test_the_runner_compares_presets_on_the_same_stores(tmp_path, capsys) -> None:
    from experiments import run

    def plan_lines(*extra: str) -> dict[str, str]:
        args = ["--budget", "small", "--list", "--out", str(tmp_path), "--work", str(tmp_path), *extra]
        assert run.main([*args, "--data-root", str(tmp_path), "--only", "map_cm2_gt"]) == 0
        return {line.split()[0]: line.split()[2] for line in capsys.readouterr().out.splitlines()}

    small, faithful = plan_lines(), plan_lines("--model-preset", "faithful")
    assert small["store_cm2_gt"] == faithful["store_cm2_gt"]  # the same training samples
    assert small["model_cm2_gt"] != faithful["model_cm2_gt"]
    assert plan_lines("--model-preset", "cpu_small") == small


def test_a_checkpoint_config_from_before_presets_builds_cpu_small() -> None:
    old = OmegaConf.structured(CM2Config).model
    old = {k: v for k, v in OmegaConf.to_container(old).items() if k not in MODEL_PRESETS["faithful"]}
    del old["preset"], old["imagenet_weights"]
    old |= {"num_heads": 4, "attention_depth": 1, "dropout": 0.1, "map_encoder_weights": None}
    old |= {"map_unet_widths": [8, 16, 32, 64], "waypoint_unet_widths": [64, 64, 128, 128]}
    assert model_config(OmegaConf.create({"model": old})) == CPU_SMALL


def test_encoder_decoder_order_every_map_layer_reads_the_last_text_layer() -> None:
    torch.manual_seed(0)
    attention = CrossModalAttention(feature_dim=16, num_heads=2, depth=2, max_grid=2, dropout=0.0).eval()
    tokens, text = torch.randn(1, 4, 16), torch.randn(1, 5, 16)
    mask = torch.tensor([[1, 1, 1, 1, 0]])
    padding = ~mask.bool()
    with torch.no_grad():
        out, weights = attention(tokens, (2, 2), text, mask)
        first, second = attention.layers
        memory = second.encode_text(first.encode_text(text, padding), padding)
        expected, _ = first.attend_map(attention.positional_embedding(tokens, (2, 2)), memory, padding)
        expected, expected_weights = second.attend_map(expected, memory, padding)
        interleaved, _, _ = second(
            *first(attention.positional_embedding(tokens, (2, 2)), text, padding)[:2], padding
        )
    torch.testing.assert_close(out, expected)
    torch.testing.assert_close(weights, expected_weights)
    assert (out - interleaved).abs().max() > 1e-3  # the order matters, so the check above can fail


def test_overfitting_drives_every_loss_term_down_faithful() -> None:
    """The faithful architecture (ResNet18 UNets, 4 x 8-head attention) learns every head from the joint loss
    at a toy size (32 x 32 maps, d = 32), as the cpu_small test in test_models does: in 40 steps the waypoint
    and occupancy terms fall tenfold, the semantic term threefold, the traversed term by a fifth.

    Batch 8, not 2: at this size the waypoint UNet's deepest level and the traversed head are 1 x 1, so with
    2 samples their BatchNorm normalises 2 values and its gradient into the predicted map is ~10^4 x the
    map loss's (measured), which stalls the map terms; at 192 x 192 (3 x 3 there) it does not arise. For the
    same reason bf16 autocast overflows at this toy size (gradients ~1e31): bf16 is checked at full size below."""
    config = CM2ModelConfig(
        text_encoder_name_or_path=EMBEDDED_TEXT_MODEL, feature_dim=32, map_size=32, trainable_bert_layers=0
    )
    first, last = overfit(config, 8, 40)
    for term in ("loss_waypoint", "loss_occupancy"):
        assert last[term] < first[term] / 10, (term, first, last)
    assert last["loss_semantic"] < first["loss_semantic"] / 3, (first, last)
    assert last["loss_traversed"] < first["loss_traversed"] * 0.8, (first, last)
    assert last["loss"] < first["loss"] / 3, (first, last)


@skip_where_bf16_is_emulated("these 3 full-size steps take ~17 min here")
def test_faithful_bf16_training_steps_at_full_size_stay_finite() -> None:
    """Two Adam steps of the trainer's bf16 autocast at 192 x 192, batch 2: every gradient finite, loss falls."""
    torch.manual_seed(0)
    config = dataclasses.replace(FAITHFUL, trainable_bert_layers=0)
    model, criterion = CM2(config).train(), CM2Loss()
    batch = make_batch(config, 2)
    targets = _learnable_targets(batch, config)
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=2e-4)
    losses = []
    for _ in range(3):
        optimizer.zero_grad()
        with autocast(resolve_precision("bfloat16", "cpu"), "cpu"):
            outputs = model(batch)
        loss = criterion({k: v.float() for k, v in outputs.items()}, targets)["loss"]
        loss.backward()
        bad = [n for n, p in model.named_parameters() if p.grad is not None and not p.grad.isfinite().all()]
        assert not bad, bad
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0], losses


def test_imagenet_weights_initialise_every_resnet18_and_a_missing_file_is_named(tmp_path) -> None:
    reference = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(reference.state_dict(), path)
    config = dataclasses.replace(FAITHFUL, map_size=32, feature_dim=16, imagenet_weights=str(path))
    assert config.initialisation == "imagenet" and config.describe() == "faithful (imagenet init)"
    model = CM2(config)
    layer1 = reference.layer1[0].conv1.weight
    for unet in (
        model.map_predictor.occupancy_unet,
        model.map_predictor.semantic_unet,
        model.waypoint_predictor.unet,
    ):
        torch.testing.assert_close(unet.encoder[1][1][0].conv1.weight, layer1)
    for encoder in (model.map_predictor.occupancy_encoder, model.semantic_encoder):
        torch.testing.assert_close(encoder.backbone[4][0].conv1.weight, layer1)
    conv1 = model.waypoint_predictor.unet.encoder[0][0].weight  # 16 + 1 input channels from averaged RGB
    torch.testing.assert_close(conv1, reference.conv1.weight.mean(dim=1, keepdim=True).repeat(1, 17, 1, 1))

    missing = tmp_path / "nowhere" / "resnet18.pth"
    with pytest.raises(FileNotFoundError, match=re.escape(f"ImageNet ResNet18 weights {missing} not found")):
        CM2(dataclasses.replace(config, imagenet_weights=str(missing)))
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
        cfg = compose_config("mp3d/cm2", (f"cm2.model.imagenet_weights={missing}",))
        CM2(dataclasses.replace(model_config(cfg.cm2), text_encoder_name_or_path=EMBEDDED_TEXT_MODEL))
    with pytest.raises(ValueError, match="truncation"):
        MapEncoder(3, truncation="layer4")
