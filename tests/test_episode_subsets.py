"""Spread subsets of a split: which episodes, and the split files they are written as."""

from __future__ import annotations

from pathlib import Path

import pytest

from habitat_extensions.io import DatasetError, read_json_gz, write_json_gz
from habitat_extensions.task.episode_subsets import select_spread, write_split_subset


def _episode(i: int, scene: int, path: int) -> dict:
    return {"episode_id": i, "scene_id": f"s{scene}/s{scene}.glb", "trajectory_id": path, "instruction": {}}


EPISODES = [_episode(i, scene=i // 9, path=i // 3) for i in range(27)]  # 3 houses x 3 paths x 3 wordings


def test_the_spread_takes_one_wording_per_path_round_robin_over_houses() -> None:
    assert [e["episode_id"] for e in select_spread(EPISODES, 4)] == [0, 3, 9, 18]
    assert [e["episode_id"] for e in select_spread(EPISODES, 100)] == [0, 3, 6, 9, 12, 15, 18, 21, 24]
    assert len(select_spread(EPISODES, -1)) == 27
    # A smaller spread is part of a larger one: rows on N episodes pair with rows on more.
    assert {e["episode_id"] for e in select_spread(EPISODES, 5)} <= {
        e["episode_id"] for e in select_spread(EPISODES, 7)
    }


def test_a_written_subset_holds_the_chosen_episodes_and_their_ground_truth(tmp_path: Path) -> None:
    data, gt = tmp_path / "val.json.gz", tmp_path / "val_gt.json.gz"
    write_json_gz(data, {"episodes": EPISODES, "instruction_vocab": {"word_list": ["a"]}})
    write_json_gz(gt, {str(e["episode_id"]): {"locations": [[0, 0, e["episode_id"]]]} for e in EPISODES})
    out = write_split_subset(data, [18, "3"], tmp_path / "sub", "val_unseen", gt_path=gt)
    assert out == tmp_path / "sub" / "val_unseen" / "val_unseen.json.gz"
    written = read_json_gz(out)
    assert [e["episode_id"] for e in written["episodes"]] == [3, 18]
    assert written["instruction_vocab"] == {"word_list": ["a"]}
    assert read_json_gz(out.with_name("val_unseen_gt.json.gz")) == {
        "3": {"locations": [[0, 0, 3]]},
        "18": {"locations": [[0, 0, 18]]},
    }
    with pytest.raises(DatasetError, match=r"val\.json\.gz: no episodes \['99'\]"):
        write_split_subset(data, [3, 99], tmp_path / "bad", "val_unseen")
    assert not (tmp_path / "bad").exists()
