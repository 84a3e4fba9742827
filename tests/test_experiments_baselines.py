"""experiments.baselines on the tiny generated dataset: metrics in range, oracles at the top, VLN-CE's agents."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_dataset_world import tiny_dataset_root

from experiments import baselines as bl
from habitat_extensions.conventions import FORWARD_STEP_M, Action
from habitat_extensions.io import read_json_gz

SPLITS = ("val_seen", "val_unseen")


@pytest.fixture(scope="module")
def paths(tmp_path_factory: pytest.TempPathFactory) -> bl.DataPaths:
    return bl.DataPaths(tiny_dataset_root(tmp_path_factory))


@pytest.fixture(scope="module")
def results(paths: bl.DataPaths) -> dict[str, bl.BaselineResult]:
    stats = bl.train_statistics(paths)
    return {name: bl.run_baseline(name, paths, SPLITS, seed=0, stats=stats) for name in bl.BASELINES}


def test_train_statistics_match_the_gt_file(paths: bl.DataPaths) -> None:
    gt = read_json_gz(paths.gt_path().format(split="train"))
    actions = np.concatenate([np.asarray(v["actions"]) for v in gt.values()])
    lengths = [np.linalg.norm(np.diff(np.asarray(v["locations"]), axis=0), axis=1).sum() for v in gt.values()]
    stats = bl.train_statistics(paths)
    assert stats.action_probs[Action.STOP] == pytest.approx(len(gt) / len(actions))  # one STOP per episode
    assert stats.action_probs[Action.MOVE_FORWARD] == pytest.approx(np.mean(actions == 1))
    assert sum(stats.action_probs) == pytest.approx(1.0)
    assert stats.mean_path_length_m == pytest.approx(np.mean(lengths))
    assert stats.forward_steps == round(np.mean(lengths) / FORWARD_STEP_M)
    assert 15 <= stats.forward_steps <= 60  # 5-15 m paths


def test_every_episode_once_with_metrics_in_range(results: dict[str, bl.BaselineResult]) -> None:
    for name, res in results.items():
        assert [len(res.splits[s]["episodes"]) for s in SPLITS] == [3, 9], name
        for split in SPLITS:
            ids = [e["episode_id"] for e in res.splits[split]["episodes"]]
            assert len(set(ids)) == len(ids)
            agg = res.splits[split]["aggregate"]
            for m in ("OS", "SR", "SPL", "nDTW", "SDTW"):
                assert 0.0 <= agg[m] <= 1.0, (name, split, m, agg[m])
            assert agg["TL"] >= 0.0 and agg["NE"] >= 0.0
            assert agg["SR"] <= agg["OS"] + 1e-9  # stopping within 3 m implies having been within 3 m
            assert agg["SDTW"] <= agg["nDTW"] + 1e-9 and agg["SPL"] <= agg["SR"] + 1e-9


def test_oracles_are_the_upper_bound(results: dict[str, bl.BaselineResult]) -> None:
    for split in SPLITS:
        ref = results["oracle_reference"].splits[split]["aggregate"]
        short = results["oracle_shortest"].splits[split]["aggregate"]
        assert ref["SR"] == 1.0 and ref["OS"] == 1.0 and ref["SPL"] >= 0.9
        assert ref["nDTW"] >= 0.95  # it walks the reference path itself
        assert ref["NE"] < 0.5
        assert short["SR"] == 1.0 and short["SPL"] >= 0.9
        for weak in ("random", "handcrafted"):
            agg = results[weak].splits[split]["aggregate"]
            assert agg["SR"] <= ref["SR"] - 0.5, (weak, split, agg["SR"])
            assert agg["SPL"] < ref["SPL"] - 0.5
            assert agg["nDTW"] < ref["nDTW"]


def test_reference_oracle_replays_the_generator_ground_truth(
    paths: bl.DataPaths, results: dict[str, bl.BaselineResult]
) -> None:
    """The generator made {split}_gt with the same follower procedure: the path lengths must agree."""
    gt = read_json_gz(paths.gt_path().format(split="val_unseen"))
    for e in results["oracle_reference"].splits["val_unseen"]["episodes"]:
        loc = np.asarray(gt[e["episode_id"]]["locations"])
        expected = float(np.linalg.norm(np.diff(loc, axis=0), axis=1).sum())
        assert e["metrics"]["path_length"] == pytest.approx(expected, abs=1e-3)
        assert e["metrics"]["steps_taken"] == len(gt[e["episode_id"]]["actions"])


def test_handcrafted_walks_its_forward_budget(
    paths: bl.DataPaths, results: dict[str, bl.BaselineResult]
) -> None:
    stats = bl.train_statistics(paths)
    for split in SPLITS:
        for e in results["handcrafted"].splits[split]["episodes"]:
            steps = e["metrics"]["steps_taken"]
            # turns (0..24) + forward steps + STOP
            assert stats.forward_steps + 1 <= steps <= stats.forward_steps + 25
            assert e["metrics"]["path_length"] <= stats.forward_steps * FORWARD_STEP_M + 1e-6


def test_random_agent_is_seeded_per_episode(
    paths: bl.DataPaths, results: dict[str, bl.BaselineResult]
) -> None:
    """Same seed -> the same per-episode metrics, whatever subset or order the episodes are run in."""
    stats = bl.train_statistics(paths)
    env = bl.make_env(paths, "val_unseen")
    try:
        ids = [e["episode_id"] for e in results["random"].splits["val_unseen"]["episodes"]]
        again = bl.run_agent(env, bl.make_agent("random", stats), seed=0, episode_ids=list(reversed(ids))[:3])
        other_seed = bl.run_agent(env, bl.make_agent("random", stats), seed=1, episode_ids=ids)
    finally:
        env.close()
    first = {e["episode_id"]: e["metrics"] for e in results["random"].splits["val_unseen"]["episodes"]}
    for e in again:
        assert e["metrics"]["steps_taken"] == first[e["episode_id"]]["steps_taken"]
        assert e["metrics"]["path_length"] == pytest.approx(first[e["episode_id"]]["path_length"])
    assert [e["metrics"]["steps_taken"] for e in other_seed] != [first[i]["steps_taken"] for i in ids]


def test_aggregate_restricts_to_ids() -> None:
    eps = [
        {"episode_id": "1", "metrics": {"success": 1.0, "safe_spl": 0.8, "path_length": 4.0}},
        {
            "episode_id": "2",
            "metrics": {"success": 0.0, "spl": 0.0, "path_length": 2.0, "distance_to_goal": float("inf")},
        },
    ]
    full = bl.aggregate(eps)
    assert full["num_episodes"] == 2 and full["SR"] == 0.5 and full["TL"] == 3.0 and full["SPL"] == 0.4
    assert np.isnan(full["NE"])  # the only NE value is inf: excluded, not averaged in
    one = bl.aggregate(eps, ["1"])
    assert one["num_episodes"] == 1 and one["SR"] == 1.0 and one["SPL"] == 0.8


def test_data_paths(tmp_path: Path) -> None:
    p = bl.DataPaths(tmp_path)
    assert (
        p.data_path().format(split="val_seen").endswith("R2R_VLNCE_v1-3_embedded/val_seen/val_seen.json.gz")
    )
    assert not p.exists()


def test_cli_runs_reports_and_resumes(paths: bl.DataPaths, tmp_path: Path) -> None:
    """``python -m experiments.run --only ...`` on the tiny dataset: real numbers in the README, and a second
    run skips the finished variants (their result files are not rewritten)."""
    import json

    from experiments import run

    out, work = tmp_path / "results", tmp_path / "work"
    argv = ["--only", "oracle_reference", "eval_subset", "--out", str(out), "--work", str(work),
            "--data-root", str(paths.root)]  # fmt: skip
    assert run.main(argv) == 0
    result = out / "runs" / "small" / "oracle_reference.json"
    stored = json.loads(result.read_text())
    assert stored["status"] == "ok"
    assert stored["splits"]["val_unseen"]["aggregate"]["SR"] == 1.0
    readme = (out / "README.md").read_text()
    row = next(line for line in readme.splitlines() if line.startswith("| Oracle: reference path"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "1 / 3"  # the evaluation subset: one instruction per path (1 and 3 paths here)
    assert cells[4:6] == ["100.0", "100.0"]  # OS, SR on val_seen
    assert "succeeds everywhere (SR = 100%, SPL >= 90%)** — held: Val-Seen: SR 100.0%" in readme
    assert json.loads((out / "summary_small.json").read_text())["navigation"]["oracle_reference"]
    mtime = result.stat().st_mtime_ns
    assert run.main(argv) == 0
    assert result.stat().st_mtime_ns == mtime
