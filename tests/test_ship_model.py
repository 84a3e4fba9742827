"""A trained checkpoint made into a shipped model: the bf16 file, model.json and the model card's rows."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from tiny_config import tiny_training_config

from cm2_habitat.checkpoints import load_checkpoint_file, model_from_checkpoint, weights_sha256
from cm2_habitat.data.synthetic import write_synthetic_store
from cm2_habitat.registration import register_all
from cm2_habitat.trainer import CM2Trainer
from experiments import ship_model
from habitat_extensions.io import write_json_gz

register_all()

INTERIM = {
    "what": "interim: ckpt.0 on 4 episodes",
    "rows": {
        "eval_ckpt.0_subset": {
            "episodes": 4, "success": 0.5, "SR_95ci": [0.15, 0.85], "oracle_success": 0.75, "spl": 0.4,
            "ndtw": 0.6, "distance_to_goal": 3.5, "path_length": 9.0,
        },
    },
}  # fmt: skip
CONTROLS = {
    "what": "controls of ckpt.0",
    "rows": {
        "subset": {"episodes": 4, "success": 0.5, "SR_95ci": [0.15, 0.85], "by_named_object": {}},
        "stop_only": {
            "episodes": 4, "success": 0.25, "SR_95ci": [0.05, 0.7],
            "by_named_object": {"unique": {"successes": 1, "episodes": 2}, "several": {"successes": 0, "episodes": 2}},
            "vs_reference": {
                "mcnemar": {"a_only": 2, "b_only": 1, "p": 0.0004},
                "difference_by_path": {"ci95": [-0.25, 0.75]},
            },
        },
    },
}  # fmt: skip


def episode(i: int, success: float, ndtw: float) -> dict:
    metrics = {
        "success": success, "oracle_success": 1.0, "spl": 0.8 * success, "ndtw": ndtw, "sdtw": ndtw * success,
        "distance_to_goal": 1.0 if success else 6.0, "path_length": 10.0, "steps_taken": 100.0,
    }  # fmt: skip
    return {"episode_id": str(i), "metrics": metrics}


def runner_result(label: str, weights: str, seen: int, unseen: int, model: str = "cm2") -> dict:
    """The experiment runner's result of a navigation row of ``model`` evaluating the weights of sha256
    ``weights``: val_seen's episodes all fail, val_unseen's succeed ``unseen`` of 4 times."""
    stats = {"settings": {"checkpoint": {"file": "ckpt.0.pth", "weights_sha256": weights}}}
    return {
        "name": "cm2", "label": label, "status": "ok", "budget": "large", "config": {"model": model, "max_steps": 500},
        "splits": {
            "val_seen": {"episodes": [episode(i, 0.0, 0.5) for i in range(seen)], "stats": stats},
            "val_unseen": {"episodes": [episode(i, float(i < unseen), 0.7) for i in range(4)], "stats": stats},
        },
    }  # fmt: skip


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("run")
    write_synthetic_store(str(run / "store"), episodes=2, steps=4, map_size=64)
    config = tiny_training_config(
        run, "habitat_baselines.num_updates=2", "habitat_baselines.checkpoint_interval=2",
        "cm2.segmenter.use_gt_semantics=True",
    )  # fmt: skip
    CM2Trainer(config).train()
    return run / "ckpt" / "ckpt.0.pth"


def test_a_shipped_model_holds_bf16_weights_its_world_and_its_card(checkpoint: Path, tmp_path: Path) -> None:
    world = tmp_path / "world"
    for rel in ship_model.SPLIT_FILES:
        write_json_gz(world / ship_model.DATASET / rel, {"file": rel})
    (tmp_path / "interim.json").write_text(json.dumps(INTERIM))
    (tmp_path / "controls.json").write_text(json.dumps(CONTROLS))
    folder = ship_model.ship(
        checkpoint,
        "cm2",
        [tmp_path / "interim.json"],
        world,
        "2 min",
        tmp_path / "models",
        tmp_path / "controls.json",
    )
    record = json.loads((folder / "model.json").read_text())
    assert (record["file"], record["config_name"], record["update"], record["samples"]) == (
        "cm2.pth",
        "cm2",
        2,
        4,
    )
    assert sorted(record["world"]["split_sha256"]) == sorted(ship_model.SPLIT_FILES)
    shipped = load_checkpoint_file(str(folder / "cm2.pth"))
    assert {v.dtype for v in shipped["state_dict"].values() if v.is_floating_point()} == {torch.bfloat16}
    assert "optimizer" not in shipped
    model_from_checkpoint(str(folder / "cm2.pth"))  # it loads
    card = (folder / "MODEL_CARD.md").read_text()
    assert "| instructions as given | 4 | 50.0 (15.0-85.0) | 75.0 | 40.0 | 60.0 | 3.50 | 9.00 |" in card
    assert (
        "| the stop clause alone | 4 | 25.0 (5.0-70.0) | 1 / 2 (50.0) | 0 / 2 (0.0) | 2 / 1 | < 0.001 | -25.0 to +75.0 |"
        in card
    )
    assert "| wall time | 2 min |" in card


def test_a_world_without_its_split_files_is_an_error_naming_them(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"no val_unseen/val_unseen\.json\.gz"):
        ship_model.split_hashes(tmp_path)


def test_a_model_card_takes_the_runners_whole_split_rows(checkpoint: Path, tmp_path: Path) -> None:
    world = tmp_path / "world"
    for rel in ship_model.SPLIT_FILES:
        write_json_gz(world / ship_model.DATASET / rel, {"file": rel})
    weights = weights_sha256(load_checkpoint_file(str(checkpoint)))
    rows = tmp_path / "cm2.json"
    rows.write_text(json.dumps(runner_result("CM2", weights, seen=2, unseen=3)))
    control = tmp_path / "cm2_no_language.json"
    partial = runner_result("CM2, shuffled instructions", weights, seen=2, unseen=1)
    partial["status"] = "partial"  # a row cut off after its first split: val_unseen's rows only
    del partial["splits"]["val_seen"]
    control.write_text(json.dumps(partial))
    folder = ship_model.ship(checkpoint, "cm2", [rows, control], world, "2 min", tmp_path / "models")
    record = json.loads((folder / "model.json").read_text())
    assert [(r["row"], r["episodes"], r["SR"]) for r in record["metrics"]["rows"]] == [
        ("CM2, val_unseen", 4, 0.75),
        ("CM2, val_seen", 2, 0.0),
        ("CM2, shuffled instructions, val_unseen", 4, 0.25),
    ]
    card = (folder / "MODEL_CARD.md").read_text()
    # SR 3 / 4 with its Wilson interval; SPL 0.8 x 0.75, NE (3 x 1 + 6) / 4.
    assert "| CM2, val_unseen | 4 | 75.0 (30.1-95.4) | 100.0 | 60.0 | 70.0 | 2.25 | 10.00 |" in card
    assert "the `large` run's rows on the whole val_unseen and val_seen splits at the 500-step budget" in card
    assert f"`{rows}`, `{control}`" in card
    # A failed row, rows of other weights or of another model than the one shipped are refused, and nothing
    # is written.
    control.write_text(json.dumps({**partial, "status": "failed"}))
    with pytest.raises(ValueError, match="holds no finished split"):
        ship_model.ship(checkpoint, "cm2", [control], world, "2 min", tmp_path / "models2")
    rows.write_text(json.dumps(runner_result("CM2", "0" * 64, seen=2, unseen=3)))
    with pytest.raises(
        ValueError, match=r"evaluate ckpt\.0\.pth \(weights 000000000000\.\.\.\), not the shipped"
    ):
        ship_model.ship(checkpoint, "cm2", [rows], world, "2 min", tmp_path / "models2")
    rows.write_text(json.dumps(runner_result("CM2-GT", weights, seen=2, unseen=3, model="cm2_gt")))
    with pytest.raises(ValueError, match="evaluate 'cm2_gt', not the shipped 'cm2'"):
        ship_model.ship(checkpoint, "cm2", [rows], world, "2 min", tmp_path / "models2")
    assert not (tmp_path / "models2").exists()
