"""The segmenter choice's scores on hand-made frames: a segmenter that reads the labels off the colours scores
mIoU 1, one that always says the same class scores the IoU that the class's share gives."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from cm2_habitat.data.store import SampleStore
from experiments import segmenter_choice

RED, OTHER = 3, 5  # the classes of the red and the blue pixels


@pytest.fixture
def frames(tmp_path: Path) -> Path:
    """Four 8 x 8 frames in 2 x 2 blocks (so the 2x downsampling keeps every block's colour exactly): red
    blocks labelled RED, blue ones OTHER, half of the pixels each."""
    rng = np.random.default_rng(0)
    out = []
    for _ in range(4):
        red = np.zeros((4, 4), dtype=bool)
        red.flat[rng.permutation(16)[:8]] = True
        red = red.repeat(2, 0).repeat(2, 1)
        rgb = np.zeros((8, 8, 3), dtype=np.uint8)
        rgb[red, 0], rgb[~red, 2] = 255, 255
        out.append({"rgb": rgb, "label": np.where(red, RED, OTHER).astype(np.uint8)})
    with SampleStore(tmp_path / "frames") as store:
        store.write_episodes([("e0", {}, out, {})])
    return tmp_path / "frames"


class _ColourReader(torch.nn.Module):
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        ids = torch.where(images[:, 0] > 0.5, RED, OTHER)
        return torch.nn.functional.one_hot(ids, 27).permute(0, 3, 1, 2).float()


class _AlwaysRed(torch.nn.Module):
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        logits = torch.zeros(images.shape[0], 27, *images.shape[-2:])
        logits[:, RED] = 1.0
        return logits


@pytest.mark.parametrize(
    ("net", "miou", "accuracy"), [(_ColourReader(), 1.0, 1.0), (_AlwaysRed(), 0.25, 0.5)]
)
def test_scores_are_the_iou_of_the_predictions_on_the_frames(
    frames: Path, monkeypatch, net: torch.nn.Module, miou: float, accuracy: float
) -> None:
    import cm2_habitat.observations as observations

    monkeypatch.setattr(observations, "load_segmenter", lambda *args, **kwargs: net)
    scores = segmenter_choice.score(Path("unused.pth"), frames, batch=3)
    assert scores["frames"] == 4
    # Always RED: IoU(RED) = its half of the pixels, IoU(OTHER) = 0, the mean over the two present classes.
    assert scores["miou"] == pytest.approx(miou) and scores["pixel_accuracy"] == pytest.approx(accuracy)
    assert scores["ms_per_frame"] > 0 and scores["parameters"] == 0


def test_a_missing_segmenter_folder_names_the_command_that_makes_it(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"large_run.sh --only segmenter"):
        segmenter_choice.segmenter_folder(tmp_path)
