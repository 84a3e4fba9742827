"""The instruction controls (experiments.instruction_controls) and the paired statistics (experiments.paired_stats):
stop clauses parsed as the generator writes them, each control's text, the object-search agent on a corridor of
known geometry, and McNemar / bootstrap / Wilson numbers worked out by hand."""

from __future__ import annotations

import dataclasses
import gzip
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import corridor_house

from experiments.instruction_controls import (
    KINDS,
    InstructionFormatError,
    control_texts,
    episode_facts,
    named_object,
    object_search,
    replace_object,
    split_stop_clause,
    stop_point,
    success_records,
    summarize,
    write_controls,
)
from experiments.paired_stats import cluster_bootstrap_difference, mcnemar_exact, split_rows, wilson
from habitat_extensions.embedded.worlds.model import SceneObject
from habitat_extensions.embedded.worlds.navigation import GridPathfinder
from habitat_extensions.embedded.worlds.scene_files import write_scene
from habitat_extensions.semantics import MPCAT40_ID

JOINED = (
    "Keep walking. Bear left and head into the dining room. Walk through the kitchen into the bathroom, "
    "after that wait by the bathtub in the bathroom."
)


def test_stop_clause_is_the_last_clause_as_the_generator_writes_it() -> None:
    assert split_stop_clause(JOINED) == (
        "Keep walking. Bear left and head into the dining room. Walk through the kitchen into the bathroom.",
        "Wait by the bathtub in the bathroom.",
    )
    assert split_stop_clause("Turn left. Stop next to the potted plant.") == (
        "Turn left.",
        "Stop next to the potted plant.",
    )
    assert split_stop_clause("Go forward, and then stop there.") == ("Go forward.", "Stop there.")
    assert split_stop_clause("Stop in the hall.") == ("", "Stop in the hall.")
    with pytest.raises(InstructionFormatError, match="Walk to the sofa"):
        split_stop_clause("Walk to the sofa. Turn left.")


def test_named_object_prefers_the_longest_word_and_ignores_rooms() -> None:
    assert named_object("Stop next to the potted plant.") == ("potted plant", "plant")
    assert named_object("Wait by the chest of drawers in the bedroom.") == (
        "chest of drawers",
        "chest_of_drawers",
    )
    assert named_object("Stop in front of the tv.") == ("tv", "tv_monitor")
    assert named_object("Wait in the middle of the living room.") is None
    assert named_object("Stop there.") is None
    assert replace_object("Wait by the bathtub in the bathroom.", "bathtub", "tv_monitor") == (
        "Wait by the tv in the bathroom."
    )
    with pytest.raises(InstructionFormatError):
        replace_object("Stop there.", "bed", "sofa")


def _house_with(*extra: tuple[str, tuple, tuple]):
    """The 2 m x 10 m corridor (walls at x = +-1, z = +-5) with extra objects (category, min, max)."""
    house = corridor_house(False, scene_id="corridor_controls")
    for i, (cat, lo, hi) in enumerate(extra):
        oid = 100 + i
        house.objects.append(SceneObject(oid, f"{cat}_{oid}", cat, MPCAT40_ID[cat], "hallway_0", lo, hi))
    return house


def _episode(eid: int, traj: int, text: str, start=(0.0, 0.0, -4.0), goal=(0.0, 0.0, 3.0)) -> dict:
    return {
        "episode_id": eid,
        "trajectory_id": traj,
        "scene_id": "corridor_controls/corridor_controls.glb",
        "start_position": list(start),
        "start_rotation": [0.0, 0.0, 0.0, 1.0],
        "info": {"geodesic_distance": 7.0},
        "goals": [{"position": list(goal), "radius": 3.0}],
        "reference_path": [list(start), list(goal)],
        "instruction": {"instruction_text": text, "instruction_tokens": [0] * 200},
    }


def test_each_control_changes_the_instruction_in_its_one_way() -> None:
    house = _house_with(
        ("bed", (-0.9, 0.0, 3.5), (0.9, 0.6, 4.9)), ("sofa", (-0.9, 0.0, -1.0), (-0.5, 0.8, 0.0))
    )
    a = _episode(1, 10, "Walk forward. Turn left, then stop next to the bed.")
    b = _episode(2, 11, "Go straight past the sofa and keep walking. Turn right. Wait by the sofa.")
    texts = control_texts([a, b], {"corridor_controls": house}, seed=0)
    assert set(texts) == set(KINDS)
    assert texts["stop_only"]["1"] == "Stop next to the bed."
    assert texts["route_only"]["1"] == "Walk forward. Turn left."
    # The only other nameable class of the house is the sofa (walls and floor are never named).
    assert texts["route_swapped_object"]["1"] == "Walk forward. Turn left. Stop next to the sofa."
    assert (
        texts["route_swapped_object"]["2"]
        == "Go straight past the sofa and keep walking. Turn right. Wait by the bed."
    )
    assert (
        texts["stop_on_other_route"]["1"]
        == "Go straight past the sofa and keep walking. Turn right. Stop next to the bed."
    )
    assert texts["same_house_wrong"]["1"] == b["instruction"]["instruction_text"]
    facts = episode_facts(a, house)
    assert (facts.named_class, facts.copies_in_house, facts.unique_in_house, facts.words) == (
        "bed",
        1,
        True,
        10,
    )
    with pytest.raises(ValueError, match="no other path in house corridor_controls"):
        control_texts([a], {"corridor_controls": house}, seed=0)


def test_object_search_stops_at_the_first_reached_side_of_the_named_object() -> None:
    # A bed across the corridor at z in [1, 2.5]: walking from z = -4 the agent meets its -z side first.
    house = _house_with(("bed", (-0.9, 0.0, 1.0), (0.3, 0.6, 2.5)))
    pf = GridPathfinder.from_house(house)
    start = np.array([0.0, 0.0, -4.0])
    stop = stop_point(house.objects[-1], house, pf, start)
    assert stop[2] < 1.0 and 0.5 < stop[2]  # in reach (0.5 m) before the bed, not beside or behind it
    near_goal = object_search(
        _episode(1, 10, "Stop next to the bed.", goal=(0.0, 0.0, -1.0)), house, pf, seed=0
    )
    far_goal = object_search(
        _episode(2, 10, "Stop next to the bed.", goal=(0.0, 0.0, -4.5)), house, pf, seed=0
    )
    assert (near_goal["copies"], near_goal["success_nearest"], near_goal["success_expected"]) == (
        1,
        True,
        1.0,
    )
    assert (far_goal["success_nearest"], far_goal["success_random"]) == (False, False)
    # Naming a class absent from the house: the agent stays at its start (3.5 m from the goal here).
    absent = object_search(
        _episode(3, 10, "Stop next to the sofa.", goal=(0.0, 0.0, -0.5)), house, pf, seed=0
    )
    assert (absent["copies"], absent["success_nearest"]) == (0, False)


def test_write_controls_writes_every_kind_with_tokens_from_the_vocabulary(tmp_path: Path) -> None:
    house = _house_with(
        ("bed", (-0.9, 0.0, 3.5), (0.9, 0.6, 4.9)), ("sofa", (-0.9, 0.0, -1.0), (-0.5, 0.8, 0.0))
    )
    scenes = tmp_path / "scenes"
    write_scene(house, scenes)
    words = ["<pad>", "<unk>", ".", "bed", "by", "forward", "left", "next", "sofa", "stop", "the", "to", "turn",
             "wait", "walk", "then"]  # fmt: skip
    vocab = {"word_list": words, "stoi": {w: i for i, w in enumerate(words)}, "itos": words, "num_vocab": len(words),
             "word2idx_dict": {w: i for i, w in enumerate(words)}, "UNK_INDEX": 1, "PAD_INDEX": 0}  # fmt: skip
    eps = [_episode(1, 10, "Walk forward. Turn left, then stop next to the bed."),
           _episode(2, 11, "Turn left. Wait by the sofa.", goal=(0.0, 0.0, -1.5))]  # fmt: skip
    data = tmp_path / "data" / "val_unseen"
    data.mkdir(parents=True)
    with gzip.open(data / "val_unseen.json.gz", "wt") as f:
        json.dump({"episodes": eps, "instruction_vocab": vocab}, f)
    with gzip.open(data / "val_unseen_gt.json.gz", "wt") as f:
        json.dump({"1": {"locations": []}, "2": {"locations": []}}, f)
    out = tmp_path / "controls"
    summary = write_controls(
        str(tmp_path / "data/{split}/{split}.json.gz"), str(tmp_path / "data/{split}/{split}_gt.json.gz"),
        scenes, "val_unseen", out,
    )  # fmt: skip
    assert (summary["episodes"], summary["naming_an_object"], summary["object_unique_in_house"]) == (2, 2, 2)
    with gzip.open(out / "stop_only" / "val_unseen" / "val_unseen.json.gz", "rt") as f:
        written = json.load(f)["episodes"][0]["instruction"]
    assert written["instruction_text"] == "Stop next to the bed."
    assert (
        written["instruction_tokens"][:6] == [9, 7, 11, 10, 3, 2]
        and len(written["instruction_tokens"]) == 200
    )
    facts = [json.loads(line) for line in (out / "facts_val_unseen.jsonl").read_text().splitlines()]
    assert [f["named_class"] for f in facts] == ["bed", "sofa"]
    with pytest.raises(FileNotFoundError, match="corridor_controls"):
        write_controls(
            str(tmp_path / "data/{split}/{split}.json.gz"), str(tmp_path / "data/{split}/{split}_gt.json.gz"),
            tmp_path / "nowhere", "val_unseen", tmp_path / "c2",
        )  # fmt: skip
    assert dataclasses.is_dataclass(episode_facts(eps[0], house))


def test_paired_statistics_match_hand_computed_numbers() -> None:
    # 8 episodes only a solved, 1 only b, 11 both or neither: p = 2 * (C(9,0) + C(9,1)) / 2**9.
    a = {str(i): i < 12 for i in range(20)}
    b = {str(i): (i < 4) or (i == 19) for i in range(20)}
    test = mcnemar_exact(a, b)
    assert (test["a_only"], test["b_only"]) == (8, 1)
    assert test["p"] == pytest.approx(20 / 512)
    assert mcnemar_exact(a, a)["p"] == 1.0
    lo, hi = wilson(13, 60)  # the interim row of 13 / 60
    assert (round(lo, 4), round(hi, 4)) == (0.1312, 0.3362)
    with pytest.raises(ValueError):
        wilson(0, 0)


def test_cluster_bootstrap_widens_with_correlated_clusters() -> None:
    # 30 paths x 3 wordings; within a path all wordings agree, so the path, not the episode, is the unit.
    a, b, path = {}, {}, {}
    rng = np.random.default_rng(3)
    wins = rng.random(30) < 0.5
    for p in range(30):
        for w in range(3):
            e = f"{p}_{w}"
            a[e], b[e], path[e] = bool(wins[p]), False, str(p)
    by_path = cluster_bootstrap_difference(a, b, path, resamples=4000)
    by_episode = cluster_bootstrap_difference(a, b, {e: e for e in a}, resamples=4000)
    assert by_path["difference"] == pytest.approx(wins.mean())
    assert by_path["clusters"] == 30 and by_episode["clusters"] == 90
    width = lambda r: r["ci95"][1] - r["ci95"][0]  # noqa: E731
    assert width(by_path) > 1.4 * width(by_episode)  # sqrt(3) in theory: three equal wordings a path
    assert by_path["ci95"][0] < wins.mean() < by_path["ci95"][1]
    with pytest.raises(KeyError, match="no cluster"):
        cluster_bootstrap_difference(a, b, {})
    rows = split_rows(a, {e: ("unique" if int(e.split("_")[0]) < 10 else "several") for e in a})
    assert rows["unique"]["episodes"] == 30 and rows["several"]["episodes"] == 60


def test_summarize_splits_rows_by_the_named_object_and_pairs_them_with_the_reference() -> None:
    facts = [
        {"episode_id": str(i), "trajectory_id": str(i // 3), "house": f"h{i // 6}",
         "named_class": None if i >= 10 else "bed", "unique_in_house": i < 6}
        for i in range(12)
    ]  # fmt: skip
    true_row = {str(i): i < 8 for i in range(12)}  # solves 0-7
    control = {str(i): i in (0, 9) for i in range(12)}  # solves 0 and 9
    summary = summarize({"subset": true_row, "stop_only": control}, facts, reference="subset")
    row = summary["rows"]["stop_only"]
    assert (row["successes"], row["episodes"]) == (2, 12)
    assert (
        row["by_named_object"]["unique"]["successes"] == 1
        and row["by_named_object"]["unique"]["episodes"] == 6
    )
    assert row["by_named_object"]["no object named"]["episodes"] == 2
    assert summary["rows"]["subset"]["by_named_object"]["several"]["successes"] == 2  # episodes 6, 7
    versus = row["vs_reference"]
    assert (versus["mcnemar"]["a_only"], versus["mcnemar"]["b_only"]) == (7, 1)
    assert versus["difference_by_path"]["difference"] == pytest.approx(6 / 12)
    assert versus["difference_by_path"]["clusters"] == 4 and versus["difference_by_house"]["clusters"] == 2
    assert "vs_reference" not in summary["rows"]["subset"]
    records = success_records({"stop_only": control})
    assert [r["episode_id"] for r in records][:3] == ["0", "1", "2"] and records[9]["success"] is True
    with pytest.raises(KeyError, match="no reference row"):
        summarize({"stop_only": control}, facts, reference="subset")
    with pytest.raises(KeyError, match="no facts"):
        summarize({"subset": {"99": True}}, facts, reference="subset")
