"""The authors' RGB segmenter as ``cm2.segmenter.architecture=resnet18``: the layer shapes of ggeorgak11/CM2's
``models/networks/resnetUnet.py`` (rebuilt here from their code's layer list), a local ``pretrained`` file,
checkpoints that name their architecture (and old ones that do not)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torchvision
from torch import nn

from cm2_habitat.checkpoints import atomic_torch_save
from cm2_habitat.models import RGBSegmentationUNet
from cm2_habitat.observations import load_segmenter


def _convrelu(cin: int, cout: int, kernel: int) -> nn.Module:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, padding=kernel // 2), nn.BatchNorm2d(cout), nn.ReLU())


def authors_segmenter_modules() -> dict[str, nn.Module]:
    """The modules of the authors' ``ResNetUNet(n_channel_in=3, n_class_out=27)`` (resnetUnet.py:13-43)."""
    base = torchvision.models.resnet18(weights=None)
    base.conv1 = nn.Conv2d(3, 64, kernel_size=7, stride=2, padding=3, bias=False)
    return {
        "base_model": base,  # registered whole, fc included (unused by the forward)
        "layer0_1x1": _convrelu(64, 64, 1),
        "layer1_1x1": _convrelu(64, 64, 1),
        "layer2_1x1": _convrelu(128, 128, 1),
        "layer3_1x1": _convrelu(256, 256, 1),
        "layer4_1x1": _convrelu(512, 512, 1),
        "conv_up3": _convrelu(256 + 512, 512, 3),
        "conv_up2": _convrelu(128 + 512, 256, 3),
        "conv_up1": _convrelu(64 + 256, 256, 3),
        "conv_up0": _convrelu(64 + 256, 128, 3),
        "conv_original_size0": _convrelu(3, 64, 3),
        "conv_original_size1": _convrelu(64, 64, 3),
        "conv_original_size2": _convrelu(64 + 128, 64, 3),
        "conv_last": nn.Conv2d(64, 27, 1),
    }


def count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_the_resnet18_segmenter_has_the_authors_layers() -> None:
    theirs = authors_segmenter_modules()
    registered = sum(count(m) for m in theirs.values())
    unused_fc = count(theirs["base_model"].fc)
    # Their convolutions before BatchNorm carry a bias (nn.Conv2d's default); ours do not.
    biases = sum(m[0].bias.numel() for k, m in theirs.items() if k not in ("base_model", "conv_last"))
    ours = RGBSegmentationUNet(architecture="resnet18")
    assert (registered, unused_fc, biases) == (18_319_235, 513_000, 2_368)
    assert count(ours) == registered - unused_fc - biases == 17_803_867
    plain = RGBSegmentationUNet(widths=(16, 32, 64, 128))
    assert count(plain) == 1_226_747  # the plugin's segmenter: 15x fewer
    with torch.no_grad():
        logits = ours.eval()(torch.rand(2, 3, 128, 128))
    assert logits.shape == (2, 27, 128, 128)
    depth = RGBSegmentationUNet(use_depth=True, architecture="resnet18")
    assert depth.unet.encoder[0][0].in_channels == 4


def test_pretrained_weights_come_from_a_local_file(tmp_path: Path) -> None:
    torch.manual_seed(1)
    weights = torchvision.models.resnet18(weights=None).state_dict()
    torch.save(weights, tmp_path / "resnet18.pth")
    net = RGBSegmentationUNet(architecture="resnet18", pretrained=str(tmp_path / "resnet18.pth"))
    assert torch.equal(net.unet.encoder[1][1][0].conv1.weight, weights["layer1.0.conv1.weight"])
    assert torch.equal(net.unet.encoder[4][1].conv2.weight, weights["layer4.1.conv2.weight"])
    with pytest.raises(FileNotFoundError, match=r"missing\.pth"):
        RGBSegmentationUNet(architecture="resnet18", pretrained=str(tmp_path / "missing.pth"))
    with pytest.raises(ValueError, match="resnet18 segmenter, not the 'plain' one"):
        RGBSegmentationUNet(pretrained=str(tmp_path / "resnet18.pth"))
    with pytest.raises(
        ValueError, match=r"architecture must be one of \('plain', 'resnet18'\), got 'resnet50'"
    ):
        RGBSegmentationUNet(architecture="resnet50")


def test_checkpoints_load_the_architecture_they_name(tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = RGBSegmentationUNet(architecture="resnet18").eval()
    state = {"state_dict": net.state_dict(), "use_depth": False, "widths": [16, 32, 64, 128]}
    atomic_torch_save({**state, "architecture": "resnet18"}, tmp_path / "resnet.pth")
    loaded = load_segmenter(str(tmp_path / "resnet.pth"), "float32", torch.device("cpu"))
    assert loaded.architecture == "resnet18"
    image = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(loaded(image), net(image), rtol=1e-4, atol=1e-4)  # BatchNorm folded
    # A checkpoint without the key holds the plain UNet.
    plain = RGBSegmentationUNet(widths=(4, 8, 8, 16))
    atomic_torch_save(
        {"state_dict": plain.state_dict(), "use_depth": False, "widths": [4, 8, 8, 16]}, tmp_path / "p"
    )
    assert load_segmenter(str(tmp_path / "p"), "float32", torch.device("cpu")).architecture == "plain"


def test_the_segmenter_stage_config_names_the_architecture() -> None:
    from cm2_habitat.registration import compose_config

    config = compose_config("rgb_segmentation", ["cm2.segmenter.architecture=resnet18"])
    assert (config.cm2.segmenter.architecture, config.cm2.segmenter.pretrained) == ("resnet18", None)
    assert compose_config("rgb_segmentation", []).cm2.segmenter.architecture == "plain"
