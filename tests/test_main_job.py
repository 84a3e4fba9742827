"""The main job's shipped-model evaluation, short of running it: which model, the world check, the subsets, the
interval it prints. (The evaluation itself is the README's first command; its overrides compose in
``tests/test_readme.py``.)"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from cm2_habitat import main_job
from habitat_extensions.io import read_json_gz, write_json_gz
from habitat_extensions.utils import file_sha256


def _card(folder: Path, name: str) -> None:
    folder.mkdir(parents=True)
    (folder / "model.json").write_text(json.dumps({"name": name, "file": f"{name}.pth"}))


def test_the_shipped_cm2_is_preferred_to_cm2_gt_and_none_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match=r"no shipped model under .*cm2_gt/model\.json.*--train"):
        main_job.shipped_model(tmp_path)
    _card(tmp_path / "cm2_gt", "cm2_gt")
    assert main_job.shipped_model(tmp_path)[0].name == "cm2_gt"
    _card(tmp_path / "cm2", "cm2")
    folder, card = main_job.shipped_model(tmp_path)
    assert folder == tmp_path / "cm2" and card["file"] == "cm2.pth"


def test_the_world_must_be_the_one_of_the_model_card(tmp_path: Path) -> None:
    dataset = tmp_path / "datasets" / "R2R"
    write_json_gz(dataset / "val_unseen" / "val_unseen.json.gz", {"episodes": []})
    expected = {"val_unseen/val_unseen.json.gz": file_sha256(dataset / "val_unseen" / "val_unseen.json.gz")}
    main_job.check_world(dataset, expected)
    with pytest.raises(SystemExit, match=r"test/test\.json\.gz: sha256 missing"):
        main_job.check_world(dataset, {**expected, "test/test.json.gz": "0" * 64})
    write_json_gz(dataset / "val_unseen" / "val_unseen.json.gz", {"episodes": [{"episode_id": 1}]})
    with pytest.raises(SystemExit, match=r"val_unseen\.json\.gz: sha256 [0-9a-f]{16}, the model card's"):
        main_job.check_world(dataset, expected)


def test_the_subsets_spread_val_unseen_and_test_over_houses(tmp_path: Path) -> None:
    dataset, out = tmp_path / "dataset", tmp_path / "out"
    for split in ("val_unseen", "test"):
        episodes = [
            {"episode_id": i, "scene_id": f"h{i // 6}/h{i // 6}.glb", "trajectory_id": i // 2}
            for i in range(18)
        ]
        write_json_gz(dataset / split / f"{split}.json.gz", {"episodes": episodes})
    write_json_gz(
        dataset / "val_unseen" / "val_unseen_gt.json.gz", {str(i): {"actions": [0]} for i in range(18)}
    )
    main_job.write_eval_subsets(dataset, out, episodes=4, test_episodes=3)
    val = read_json_gz(out / "val_unseen" / "val_unseen.json.gz")["episodes"]
    assert [e["episode_id"] for e in val] == [0, 2, 6, 12]  # houses 0, 0, 1, 2: one wording per path
    assert sorted(read_json_gz(out / "val_unseen" / "val_unseen_gt.json.gz")) == ["0", "12", "2", "6"]
    assert [e["episode_id"] for e in read_json_gz(out / "test" / "test.json.gz")["episodes"]] == [0, 6, 12]
    assert not (out / "test" / "test_gt.json.gz").exists()


def test_the_success_rate_is_printed_with_its_wilson_interval() -> None:
    assert main_job.success_interval({"num_episodes": 24, "SR": 0.25}) == (
        "SR 25.0 % (12.0-44.9, 95 % Wilson), 6 of 24 episodes"
    )
    assert main_job.success_interval({"num_episodes": 3, "SR": 0.0}).startswith("SR 0.0 % (0.0-56.2,")


def test_episode_counts_below_one_are_a_usage_error(tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main_job.main(["--episodes", "0", "--workdir", str(tmp_path)])
    assert exit_info.value.code == 2


@pytest.mark.parametrize("card", sorted(main_job.MODELS.glob("*/model.json")), ids=lambda p: p.parent.name)
def test_each_shipped_model_is_what_its_model_json_says(card: Path) -> None:
    from cm2_habitat.checkpoints import load_checkpoint_file, model_from_checkpoint

    record = json.loads(card.read_text())
    weights = card.parent / record["file"]
    assert weights.stat().st_size <= 25e6 and file_sha256(weights) == record["weights_sha256"]
    assert (card.parent / "MODEL_CARD.md").is_file()
    shipped = load_checkpoint_file(str(weights))
    assert "optimizer" not in shipped
    assert {v.dtype for v in shipped["state_dict"].values() if v.is_floating_point()} == {torch.bfloat16}
    extra = shipped["extra_state"]
    assert (extra["update"], extra["samples_seen"], extra["checkpoint_id"]) == (
        record["update"],
        record["samples"],
        record["checkpoint_id"],
    )
    assert shipped["config"]["cm2"]["model"]["variant"] == record["name"].removesuffix("_no_map_attn")
    model_from_checkpoint(str(weights))  # builds the model of its own cm2.model and loads into it
