"""The instruction controls as rows of the experiment plan: their episodes made by the runner, each model's rows
evaluated on them, and the report's paired table of them."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import pytest
from test_instruction_controls import _episode, _house_with

from experiments.baselines import DataPaths
from experiments.instruction_controls import KINDS
from experiments.reporting.controls import controls_section, controls_summary, plans_controls
from experiments.reporting.results import Results
from experiments.run import Runner
from experiments.variants import BUDGETS, closure, plan
from habitat_extensions.embedded.worlds.scene_files import write_scene


def test_the_large_plan_evaluates_every_control_for_both_models() -> None:
    large = plan(BUDGETS["large"])
    for model in ("cm2_gt", "cm2"):
        for kind in KINDS:
            row = large[f"{model}_{kind}"]
            assert row.config["instructions"] == kind and row.splits == ("val_unseen",)
            assert row.depends == (f"model_{model}", "eval_subset", "instruction_controls")
        assert "instructions" not in large[model].config  # the rows as given keep their hashes
    assert large["instruction_controls"].depends == ("eval_subset",)
    assert plans_controls(BUDGETS["large"].default_variants)
    assert not plans_controls(BUDGETS["small"].default_variants)
    # The runner's order: the controls after the tables' rows, CM2-GT's before CM2's, which come last.
    order = closure(large, list(BUDGETS["large"].default_variants))
    assert order[-2 * len(KINDS) :] == [f"{m}_{kind}" for m in ("cm2_gt", "cm2") for kind in KINDS]
    assert order.index("qualitative") < order.index("cm2_gt_stop_only")


def test_the_large_rows_as_given_keep_their_work_folders() -> None:
    """Their evaluations resume (and are carried) by folder name: the controls must not rename them."""
    runner = Runner(BUDGETS["large"], Path("/nonexistent/r"), Path("/nonexistent/w"))
    assert runner.workdir("cm2_gt").name == "cm2_gt-c523670f0369b4e1"
    assert runner.workdir("cm2_gt_no_language").name == "cm2_gt_no_language-655a2531a515ddb1"
    assert runner.workdir("cm2").name == "cm2-f0c780a7607c8514"
    # CM2's store is collected once, for both CM2 trainings: a change of their schedule must not rename it.
    assert runner.workdir("store_cm2").name == "store_cm2-84a5b3cfe0782d03"


def write_world(root: Path) -> tuple[str, str]:
    """Two val_unseen episodes in one house, as the subset's files; returns their path templates."""
    house = _house_with(
        ("bed", (-0.9, 0.0, 3.5), (0.9, 0.6, 4.9)), ("sofa", (-0.9, 0.0, -1.0), (-0.5, 0.8, 0.0))
    )
    write_scene(house, root / "scene_datasets")
    words = ["<pad>", "<unk>", ".", "bed", "by", "forward", "left", "next", "sofa", "stop", "the", "to", "turn",
             "wait", "walk", "then"]  # fmt: skip
    vocab = {"word_list": words, "stoi": {w: i for i, w in enumerate(words)}, "itos": words,
             "num_vocab": len(words), "word2idx_dict": {w: i for i, w in enumerate(words)}, "UNK_INDEX": 1,
             "PAD_INDEX": 0}  # fmt: skip
    eps = [_episode(1, 10, "Walk forward. Turn left, then stop next to the bed."),
           _episode(2, 11, "Turn left. Wait by the sofa.", goal=(0.0, 0.0, -1.5))]  # fmt: skip
    paths = DataPaths(root)  # the whole split; the subset here is all of it
    folder = paths.dataset_dir / "val_unseen"
    folder.mkdir(parents=True)
    with gzip.open(folder / "val_unseen.json.gz", "wt") as f:
        json.dump({"episodes": eps, "instruction_vocab": vocab}, f)
    with gzip.open(folder / "val_unseen_gt.json.gz", "wt") as f:
        json.dump({"1": {"locations": []}, "2": {"locations": []}}, f)
    return paths.data_path(), paths.gt_path()


def test_the_runner_writes_the_controls_episodes_and_evaluates_a_row_on_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data, gt = write_world(tmp_path / "data")
    runner = Runner(BUDGETS["large"], tmp_path / "out", tmp_path / "work", data_root=tmp_path / "data")
    monkeypatch.setattr(
        runner, "dep", lambda name: {"data_path": {"subset": data}, "gt_path": {"subset": gt}}
    )
    result = runner._controls_data(runner.variants["instruction_controls"])
    assert [f["named_class"] for f in result["facts"]] == ["bed", "sofa"]
    assert [r["episode_id"] for r in result["object_search"]] == ["1", "2"]
    assert sorted(result["data_path"]) == sorted(KINDS)
    stop_only = result["data_path"]["stop_only"].format(split="val_unseen")
    with gzip.open(stop_only, "rt") as f:
        assert json.load(f)["episodes"][0]["instruction"]["instruction_text"] == "Stop next to the bed."
    deps = {
        "eval_subset": {"data_path": {"subset": data}, "gt_path": {"subset": gt}},
        "instruction_controls": result,
        "model_cm2_gt": {"checkpoint": "ckpt.5.pth"},
    }
    monkeypatch.setattr(runner, "dep", lambda name: deps[name])
    out = tmp_path / "eval"
    control = runner._eval_overrides("cm2_gt", "val_unseen", out, "stop_only", 0.5)
    assert control["habitat.dataset.data_path"] == result["data_path"]["stop_only"]
    assert control["habitat.task.measurements.ndtw.gt_path"] == result["gt_path"]["stop_only"]
    assert (
        runner._eval_overrides("cm2_gt", "val_unseen", out, "subset", 0.5)["habitat.dataset.data_path"]
        == data
    )


def nav_row(name: str, successes: list[int], status: str = "ok") -> dict:
    episodes = [{"episode_id": str(i), "metrics": {"success": float(s)}} for i, s in enumerate(successes)]
    return {
        "name": name,
        "kind": "nav_eval",
        "status": status,
        "splits": {"val_unseen": {"episodes": episodes}},
    }


def test_the_report_pairs_each_control_with_the_instructions_as_given() -> None:
    facts = [
        {"episode_id": str(i), "trajectory_id": str(i // 2), "house": f"h{i // 4}", "named_class": "bed",
         "unique_in_house": i < 4}
        for i in range(8)
    ]  # fmt: skip
    search = [{"episode_id": i, "success_nearest": i < 6, "success_random": i < 5} for i in range(8)]
    runs = {
        "instruction_controls": {"name": "instruction_controls", "status": "ok", "facts": facts,
                                 "object_search": search},
        "cm2_gt": nav_row("cm2_gt", [1, 1, 1, 1, 1, 0, 0, 0]),
        # cut off after val_unseen: still a row of the controls
        "cm2_gt_stop_only": nav_row("cm2_gt_stop_only", [1, 0, 0, 0, 0, 0, 0, 1], status="partial"),
        "cm2_gt_route_only": nav_row("cm2_gt_route_only", [1] * 8, status="failed"),
    }  # fmt: skip
    results = Results(runs)
    summary = controls_summary(results, "cm2_gt")
    assert list(summary["rows"]) == ["subset", "stop_only", "object_search_nearest", "object_search_random"]
    stop = summary["rows"]["stop_only"]
    assert (
        stop["successes"],
        stop["vs_reference"]["mcnemar"]["a_only"],
        stop["vs_reference"]["mcnemar"]["b_only"],
    ) == (
        2,
        4,
        1,
    )
    assert stop["by_named_object"]["unique"]["successes"] == 1
    assert summary["rows"]["object_search_nearest"]["successes"] == 6
    text = "\n".join(controls_section(results))
    # 2 of 8 with its Wilson interval, 1 of the 4 unique, 1 of the 4 with copies; McNemar 4 / 1: p = 0.375.
    assert (
        "| the stop clause alone | 8 | 25.0 (7.1-59.1) | 1 / 4 (25.0) | 1 / 4 (25.0) | 4 / 1 | 0.375 |"
        in text
    )
    assert "### CM2-GT" in text and "### CM2" not in text.replace("### CM2-GT", "")
    assert controls_summary(Results({k: v for k, v in runs.items() if k != "cm2_gt"}), "cm2_gt") is None
    assert controls_section(Results({}), planned=False) == []
