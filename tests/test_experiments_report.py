"""The report writer on fake result JSONs (exact cells), the expectation checks, and the runner's resume."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from experiments import cm2_runs, report
from experiments.common import atomic_write_json, config_hash
from experiments.reporting import tables, verdicts
from experiments.reporting.cells import fmt
from experiments.reporting.paper import PAPER_TABLE4
from experiments.reporting.results import Results
from experiments.variants import BUDGETS, closure, plan


def _eps(successes: list[float], spl: float = 0.5, tl: float = 8.0) -> list[dict]:
    return [
        {
            "episode_id": str(i + 1),
            "metrics": {
                "success": s,
                "oracle_success": max(s, 0.0),
                "safe_spl": s * spl,
                "path_length": tl,
                "navigation_error": 1.0 if s else 6.0,
                "ndtw": 0.5,
                "sdtw": 0.5 * s,
                "steps_taken": 40,
            },
        }
        for i, s in enumerate(successes)
    ]


def _nav(
    name: str, kind: str, sr: float, spl: float, n: int = 100, splits=("val_seen", "val_unseen")
) -> dict:
    agg = {
        "num_episodes": n,
        "TL": 9.876,
        "NE": 3.21,
        "OS": min(1.0, sr + 0.1),
        "SR": sr,
        "SPL": spl,
        "nDTW": 0.6,
        "SDTW": 0.3,
    }
    return {
        "name": name,
        "kind": kind,
        "status": "ok",
        "config_hash": "h",
        "splits": {s: {"aggregate": agg, "episodes": []} for s in splits},
    }


def fake_results() -> Results:
    runs = {
        "random": {
            "name": "random",
            "kind": "baseline",
            "status": "ok",
            "config_hash": "h",
            "splits": {
                s: {"aggregate": {}, "episodes": _eps([1.0, 0.0, 0.0, 0.0])}
                for s in ("val_seen", "val_unseen")
            },
            "train_statistics": {
                "action_probs": [0.015, 0.51, 0.24, 0.235],
                "mean_path_length_m": 8.46,
                "forward_steps": 34,
            },
        },
        "handcrafted": _nav("handcrafted", "baseline", 0.02, 0.02),
        "eval_subset": {
            "name": "eval_subset",
            "kind": "subset",
            "status": "ok",
            "config_hash": "h",
            "splits": {"val_seen": {"episode_ids": ["1", "2"]}, "val_unseen": {"episode_ids": ["1", "2"]}},
        },
        "cm2": _nav("cm2", "nav_eval", 0.40, 0.30),
        "cm2_gt": _nav("cm2_gt", "nav_eval", 0.55, 0.45),
        "cm2_no_language": _nav("cm2_no_language", "nav_eval", 0.10, 0.08),
        "cm2_tau1.5": _nav("cm2_tau1.5", "nav_eval", 0.35, 0.33),
        "cm2_gt_tau1.5": _nav("cm2_gt_tau1.5", "nav_eval", 0.50, 0.47, splits=("val_seen",)),
        "map_cm2": {
            "name": "map_cm2",
            "kind": "map_eval",
            "status": "ok",
            "split": "val_unseen",
            "metrics": {"IoU": 0.283, "F1": 0.4224, "PCW": 0.765, "num_samples": 77},
        },
        "map_cm2_no_map_attn": {
            "name": "map_cm2_no_map_attn",
            "kind": "map_eval",
            "status": "ok",
            "split": "val_unseen",
            "metrics": {"IoU": 0.30, "F1": 0.40, "PCW": 0.70, "num_samples": 77},
        },
        "cm2_gt_384": {"name": "cm2_gt_384", "kind": "nav_eval", "status": "failed", "error": "boom"},
        **{
            name: {
                "name": name,
                "kind": "map_eval",
                "status": "ok",
                "split": "val_seen",
                "metrics": {
                    "IoU": None,
                    "F1": None,
                    "PCW": pcw,
                    "per_waypoint_PCW": [1.0, goal],
                    "num_samples": 80,
                    "goal_confidence_near_goal": {
                        "count": 9,
                        "mean": 0.264,
                        "max": 0.455,
                        "above_gamma": 0.0,
                    },
                },
            }
            for name, pcw, goal in (
                ("map_cm2_gt", 0.61, 0.5),
                ("map_cm2_gt_no_p0", 0.55, 0.25),
                ("map_cm2_gt_no_xi", 0.62, 0.375),
            )
        },
    }
    labels = {
        "random": "Random",
        "handcrafted": "Hand-crafted",
        "cm2": "CM2",
        "cm2_gt": "CM2-GT",
        "cm2_no_language": "NoLang",
        "map_cm2": "CM2",
        "map_cm2_no_map_attn": "CM2-w/o-MapAttn",
        "cm2_tau1.5": "CM2, τ=1.5",
        "cm2_gt_tau1.5": "CM2-GT, τ=1.5",
        "map_cm2_gt": "CM2-GT",
        "map_cm2_gt_no_p0": "w/o P0",
        "map_cm2_gt_no_xi": "no xi",
    }
    return Results(runs, labels)


def _row(table: str, label: str) -> list[str]:
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[0] == label:
            return cells
    raise AssertionError(f"no row {label!r} in\n{table}")


def test_fmt_cells() -> None:
    assert fmt("SR", 0.4286) == "42.9" and fmt("TL", 12.049) == "12.05" and fmt("NE", 6.1) == "6.10"
    assert fmt("SR", float("nan")) == "–" and fmt("SR", None) == "–" and fmt("PCW", 1.0) == "100.0"


def test_table1_cells_subset_and_full() -> None:
    res = fake_results()
    t = tables.table1(res, on_subset=True)
    # Random on the subset {1, 2}: successes [1, 0] -> SR 50 %, SPL 25 %, TL 8.00, NE (1 + 6) / 2 = 3.50.
    r = _row(t, "Random")
    assert r[1] == "2 / 2"
    assert r[2:9] == ["8.00", "3.50", "50.0", "50.0", "25.0", "50.0", "25.0"]
    full = _row(tables.table1(res, on_subset=False, paper=False), "Random")
    assert full[1] == "4 / 4" and full[2:7] == ["8.00", "4.75", "25.0", "25.0", "12.5"]
    cm2 = _row(t, "CM2")
    assert cm2[1] == "100 / 100" and cm2[2:9] == ["9.88", "3.21", "50.0", "40.0", "30.0", "60.0", "30.0"]
    paper = _row(t, "*CM2 (paper, VLN-CE)*")
    assert paper[2:9] == ["*12.05*", "*6.10*", "*50.7*", "*42.9*", "*34.8*", "–", "–"]
    assert paper[9:14] == ["*11.54*", "*7.02*", "*41.5*", "*34.3*", "*27.6*"]
    gt = _row(t, "*CM2-GT (paper, VLN-CE)*")
    assert gt[5] == "*52.8*" and gt[12] == "*37.0*"
    assert _row(t, "oracle_reference")[2:] == ["–"] * 14  # not run


def test_a_partial_or_failed_row_shows_its_finished_split() -> None:
    res = fake_results()
    partial = _nav("cm2_gt_no_language", "nav_eval", 0.2, 0.1, splits=("val_unseen",))
    res.runs["cm2_gt_no_language"] = {**partial, "status": "partial"}
    row = _row(tables.table1(res, on_subset=True, paper=False), "cm2_gt_no_language")
    assert row[2:9] == ["–"] * 7  # val_seen: not evaluated yet
    assert row[9:14] == ["9.88", "3.21", "30.0", "20.0", "10.0"]  # val_unseen: TL, NE, OS, SR, SPL
    res.runs["cm2_gt_no_language"]["status"] = "failed"  # in val_seen, after val_unseen was done
    failed = _row(tables.table1(res, on_subset=True, paper=False), "cm2_gt_no_language")
    assert failed[2:9] == ["failed"] * 7 and failed[9:14] == ["9.88", "3.21", "30.0", "20.0", "10.0"]


def test_the_endings_table_sorts_each_episode_by_how_it_ended() -> None:
    from experiments.reporting.endings import count_endings, endings_section

    def episode(success: float, oracle: float, steps: float) -> dict:
        return {"metrics": {"success": success, "oracle_success": oracle, "steps_taken": steps}}

    # 2 successes (one at the budget: success comes first), 1 stop after passing the goal, 3 stops never near
    # it, 2 at the 500-step budget (one of which had passed the goal).
    episodes = [episode(1, 1, 80), episode(1, 1, 500), episode(0, 1, 120), *[episode(0, 0, 60)] * 3]
    episodes += [episode(0, 1, 500), episode(0, 0, 500)]
    counts = count_endings(episodes, max_steps=500)
    assert counts == {"success": 2, "passed_goal": 1, "never_near": 3, "out_of_steps": 2}
    assert count_endings(episodes, max_steps=1000)["out_of_steps"] == 0  # a larger budget: they stopped
    res = Results(
        {
            "cm2_gt": {
                "kind": "nav_eval",
                "status": "partial",
                "label": "CM2-GT",
                "splits": {"val_unseen": {"episodes": episodes}},
            },
            "random": {"kind": "baseline", "status": "ok", "splits": {"val_unseen": {"episodes": episodes}}},
        }
    )
    text = "\n".join(endings_section(res, max_steps=500))
    assert _row(text, "CM2-GT") == [
        "CM2-GT",
        "Val-Unseen",
        "8",
        "2 (25.0 %)",
        "1 (12.5 %)",
        "3 (37.5 %)",
        "2 (25.0 %)",
    ]
    assert "random" not in text  # baselines are not CM2 rows
    assert endings_section(Results({}), max_steps=500) == []


def test_table3_and_table4_cells() -> None:
    res = fake_results()
    t3 = tables.table3(res)
    assert _row(t3, "CM2")[1:8] == ["28.3", "42.2", "76.5", "28.3", "42.2", "76.5", "77"]
    assert _row(t3, "CM2-w/o-MapAttn")[1:7] == ["30.0", "40.0", "70.0", "21.2", "33.2", "71.1"]
    t4 = tables.split_table(res, ("cm2_gt_tau1.5", "cm2_gt", "cm2_gt_384"), "val_seen", PAPER_TABLE4)
    assert _row(t4, "CM2-GT, τ=1.5")[1:7] == ["100", "9.88", "3.21", "60.0", "50.0", "47.0"]
    assert _row(t4, "CM2-GT, τ=1.5")[9:14] == ["10.18", "5.01", "53.6", "49.5", "45.1"]
    assert _row(t4, "cm2_gt_384")[2:9] == ["failed"] * 7


def test_appendix_pcw_table_and_check() -> None:
    res = fake_results()
    table = tables.pcw_table(res)
    assert _row(table, "CM2-GT")[1:] == ["61.0", "50.0", "0.26", "0.46", "0.0", "9", "80", "val_seen"]
    assert _row(table, "w/o P0")[1:3] == ["55.0", "25.0"]
    assert _row(table, "map_cm2_gt_no_p0_no_xi")[1:] == ["–"] * 8  # not run
    # Runs from before the goal-confidence statistics: their cells are empty, the rest is shown.
    assert _row(tables.pcw_table(res, ("map_cm2",)), "CM2")[1:4] == ["76.5", "–", "–"]
    checks = {e["name"].split(" (")[0]: e for e in verdicts.check_expectations(res)}
    pcw = checks["Appendix: P⁰ and λξ help waypoint prediction"]
    # CM2-GT 61 % beats w/o P0 (55 %) but not lambda_xi = 0 (62 %).
    assert pcw["verdict"] == "not held"
    assert pcw["evidence"] == ["PCW: CM2-GT − w/o P0 = +6.0 pts", "PCW: CM2-GT − no xi = -1.0 pts"]
    del res.runs["map_cm2_gt_no_xi"]
    checks = {e["name"].split(" (")[0]: e for e in verdicts.check_expectations(res)}
    assert checks["Appendix: P⁰ and λξ help waypoint prediction"]["verdict"] == "held"


def test_expectations_verdicts() -> None:
    checks = {e["name"].split(" (")[0]: e for e in verdicts.check_expectations(fake_results())}
    assert checks["CM2-GT beats CM2"]["verdict"] == "held"
    # CM2 SR 40 % vs hand-crafted 2 % and random 50 % (subset of 2): random not beaten -> not held.
    assert checks["CM2 beats Random and Hand-crafted by a wide margin"]["verdict"].startswith("not held")
    assert checks["Map attention raises IoU, F1 and PCW"]["verdict"] == "not held"  # IoU is lower
    assert "IoU: CM2 − w/o-MapAttn = -1.7 pts" in checks["Map attention raises IoU, F1 and PCW"]["evidence"]
    assert checks["The no-language control is clearly worse than CM2"]["verdict"] == "held"
    assert checks["Larger τ trades SR for SPL"]["verdict"].startswith("held")
    assert checks["Paper Table 4: CM2-GT-384 beats CM2-GT"]["verdict"] == "not run"


def test_render_mentions_failures_and_comparability(tmp_path: Path) -> None:
    budget = BUDGETS["small"]
    text = report.render(fake_results(), budget, tmp_path, notes="hello notes")
    assert "## Table 1 analogue" in text and "## Table 3 analogue" in text and "## Table 4 analogue" in text
    assert "What is comparable and what is not" in text and "hello notes" in text
    assert "`cm2_gt_384` failed: `boom`" in text
    assert "STOP 0.015, FORWARD 0.510" in text


def test_results_load_marks_stale(tmp_path: Path) -> None:
    atomic_write_json(tmp_path / "a.json", {"name": "a", "status": "ok", "config_hash": "old"})
    atomic_write_json(tmp_path / "b.json", {"name": "b", "status": "ok", "config_hash": "new"})
    res = Results.load(tmp_path, {"a": "new", "b": "new"})
    assert res.status("a") == "stale" and res.ok("a") is None and res.ok("b") is not None
    assert not list(tmp_path.glob("*.tmp"))  # atomic writes leave no temp files


# ----------------------------------------------------------------------------------------------- runner
def test_resume_skips_finished_variants(tmp_path: Path) -> None:
    from experiments.run import Runner

    calls: list[str] = []
    runner = Runner(BUDGETS["small"], tmp_path / "results", tmp_path / "work", data_root=tmp_path / "data")
    runner.handlers["baseline"] = lambda v: calls.append(v.name) or {"splits": {}}
    runner.run("random")
    runner.run("random")
    assert calls == ["random"]
    stored = json.loads(runner.result_path("random").read_text())
    assert stored["status"] == "ok" and stored["config_hash"] == runner.full_hash("random")
    # A different config (seed) is a different hash: the cached result no longer counts.
    other = Runner(
        BUDGETS["small"], tmp_path / "results", tmp_path / "work", seed=1, data_root=tmp_path / "data"
    )
    other.handlers["baseline"] = lambda v: calls.append(v.name) or {"splits": {}}
    assert other.cached("random") is None
    other.run("random")
    assert calls == ["random", "random"]
    # --force reruns a cached variant; a failure is recorded and does not count as finished.
    forced = Runner(
        BUDGETS["small"],
        tmp_path / "results",
        tmp_path / "work",
        seed=1,
        force=["random"],
        data_root=tmp_path / "data",
    )

    def boom(v):
        assert not forced.workdir(v.name).exists()  # a forced rerun does not resume from old outputs
        raise RuntimeError("exploded")

    stale = forced.workdir("random")
    stale.mkdir(parents=True)
    (stale / "episodes.jsonl").write_text("old\n")

    forced.handlers["baseline"] = boom
    with pytest.raises(RuntimeError):
        forced.run("random")
    assert json.loads(forced.result_path("random").read_text())["status"] == "failed"
    assert forced.cached("random") is None
    assert (stale.with_name(stale.name + ".previous") / "episodes.jsonl").read_text() == "old\n"


def test_a_result_made_on_another_dataset_is_stale(tmp_path: Path) -> None:
    """A world generated again with the same parameters (another generator version) has other episodes: results
    record the dataset they ran on, and a cached one made on another is run again and reported stale."""
    from experiments.baselines import DataPaths
    from experiments.run import Runner

    paths = DataPaths(tmp_path / "data")
    (paths.dataset_dir / "val_unseen").mkdir(parents=True)
    split = paths.dataset_dir / "val_unseen" / "val_unseen.json.gz"
    split.write_bytes(b"episodes, first world")
    manifest = {"files": ["val_unseen/val_unseen.json.gz"], "params": BUDGETS["small"].dataset.to_dict()}
    atomic_write_json(paths.dataset_dir / "manifest.json", manifest)

    def runner() -> Runner:
        r = Runner(BUDGETS["small"], tmp_path / "results", tmp_path / "work", data_root=paths.root)
        r.handlers["baseline"] = lambda v: calls.append(v.name) or {"splits": {}}
        return r

    calls: list[str] = []
    first = runner()
    first.run("random")
    recorded = json.loads(first.result_path("random").read_text())["data_sha256"]
    assert recorded == first.data_sha256() and len(recorded) == 64
    assert runner().cached("random") is not None  # the same files: still cached

    split.write_bytes(b"episodes, second world")  # same manifest and parameters, other episodes
    second = runner()
    assert second.full_hash("random") == first.full_hash("random") and second.data_sha256() != recorded
    assert second.cached("random") is None
    hashes = {"random": second.full_hash("random")}
    assert (
        Results.load(first.result_path("random").parent, hashes, None, second.data_sha256()).status("random")
        == "stale"
    )
    second.run("random")
    assert calls == ["random", "random"] and second.cached("random") is not None
    # Results from before the record existed still count (the small and medium reports' cached rows).
    legacy = json.loads(second.result_path("random").read_text())
    del legacy["data_sha256"]
    atomic_write_json(second.result_path("random"), legacy)
    assert runner().cached("random") is not None


def test_dependencies_resolve_in_a_moved_work_folder(tmp_path: Path) -> None:
    from experiments.run import Runner

    old = Runner(BUDGETS["small"], tmp_path / "results", tmp_path / "old_work", data_root=tmp_path / "data")
    ckpt = old.workdir("segmenter") / "checkpoints" / "segmenter.pth"
    template = str(old.workdir("segmenter") / "subset" / "{split}.json.gz")
    old.handlers["segmenter"] = lambda v: {"checkpoint": str(ckpt), "data": {"subset": template}, "n": 3}
    old.run("segmenter")
    assert old.dep("segmenter")["checkpoint"] == str(ckpt)  # no copy anywhere: left as stored
    # The work folder moved (another checkout): paths into it, templates too, point at the new one.
    new = Runner(BUDGETS["small"], tmp_path / "results", tmp_path / "new_work", data_root=tmp_path / "data")
    moved = new.workdir("segmenter") / "checkpoints" / "segmenter.pth"
    moved.parent.mkdir(parents=True)
    moved.write_bytes(b"w")
    dep = new.dep("segmenter")
    assert dep["checkpoint"] == str(moved) and dep["n"] == 3
    assert dep["data"]["subset"] == str(new.workdir("segmenter") / "subset" / "{split}.json.gz")
    assert json.loads(new.result_path("segmenter").read_text())["checkpoint"] == str(ckpt)  # not rewritten


def test_dependency_hashes_chain() -> None:
    from experiments.run import Runner

    a = Runner(BUDGETS["small"], Path("/nonexistent/r"), Path("/nonexistent/w"))
    b = Runner(BUDGETS["full"], Path("/nonexistent/r"), Path("/nonexistent/w"))
    assert a.full_hash("random") != b.full_hash("random")  # other dataset
    assert a.full_hash("cm2") != b.full_hash("cm2")  # other model upstream
    assert a.full_hash("cm2_tau1.0") != a.full_hash("cm2_tau1.5")
    v = plan(BUDGETS["small"])
    assert closure(v, ["cm2_no_language"]) == [
        "eval_subset",
        "segmenter",
        "store_cm2",
        "model_cm2",
        "cm2_no_language",
    ]
    assert config_hash({"a": 1, "b": 2}) == config_hash({"b": 2, "a": 1})


def test_budgets_sample_counts() -> None:
    full = BUDGETS["full"]
    assert full.cm2_updates * full.batch_size == 700_000
    assert full.cm2_gt_updates * full.batch_size == 500_000
    small = plan(BUDGETS["small"])
    assert small["model_cm2"].config["samples"] == BUDGETS["small"].cm2_updates * BUDGETS["small"].batch_size


# ----------------------------------------------------------------------------------------------- datasets
def _episode(i: int, scene: int, traj: int) -> dict:
    return {
        "episode_id": i,
        "trajectory_id": traj,
        "scene_id": f"s/{scene}.glb",
        "instruction": {"instruction_text": f"text {traj}", "instruction_tokens": [traj]},
        "info": {},
    }


def test_select_spread_and_shuffle() -> None:
    eps = [_episode(i, scene=i // 9, traj=i // 3) for i in range(27)]  # 3 scenes x 3 paths x 3 instructions
    chosen = cm2_runs.select_spread(eps, 4)
    assert [e["episode_id"] for e in chosen] == [0, 3, 9, 18]  # scenes 0, 0, 1, 2: round robin, one per path
    assert len({e["trajectory_id"] for e in cm2_runs.select_spread(eps, 100)}) == 9
    assert len(cm2_runs.select_spread(eps, -1)) == 27
    shuffled = cm2_runs.shuffle_instructions(chosen, eps, seed=0)
    for orig, new in zip(chosen, shuffled):
        assert new["episode_id"] == orig["episode_id"] and new["trajectory_id"] == orig["trajectory_id"]
        src = eps[new["info"]["instruction_from_episode"]]
        assert src["trajectory_id"] != orig["trajectory_id"]
        assert new["instruction"]["instruction_text"] == src["instruction"]["instruction_text"]


def test_hydra_values_parse_back() -> None:
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    for value in ("/x/{split}/{split}.json.gz", "it's", 0.5, 384, True):
        text = cm2_runs.overrides_list({"a.b": value})[0]
        assert parser.parse_override(text).value() == value


def test_learning_curves_keep_one_colour_per_model(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from experiments import figures

    drawn = {}

    def keep(fig: object) -> bytes:
        drawn["fig"] = fig
        return b"png"

    monkeypatch.setattr(figures, "_figure_bytes", keep)
    curves = {
        "cm2_gt": {"train/loss": [[8, 30.0], [16, 20.0]]},  # no map loss: absent from the semantic panel
        "cm2": {"train/loss": [[8, 9e4], [16, 8e4]], "train/loss_semantic": [[8, 3.0], [16, 2.5]]},
    }
    assert figures.learning_curves_png(curves, tmp_path / "curves.png") == str(tmp_path / "curves.png")
    total, semantic = drawn["fig"].axes
    colour = {line.get_label(): line.get_color() for line in total.get_lines()}
    assert len(set(colour.values())) == 2
    assert [(line.get_label(), line.get_color()) for line in semantic.get_lines()] == [("cm2", colour["cm2"])]


def test_scaling_section_and_checks() -> None:
    res = fake_results()
    res.runs["cm2_gt_scaled"] = _nav("cm2_gt_scaled", "nav_eval", 0.30, 0.20)
    res.runs["cm2_gt_scaled_tau1.5"] = _nav(
        "cm2_gt_scaled_tau1.5", "nav_eval", 0.20, 0.25, splits=("val_seen",)
    )
    res.runs["cm2_gt_scaled_no_language"] = _nav("cm2_gt_scaled_no_language", "nav_eval", 0.28, 0.20)
    res.labels.update(
        {
            "cm2_gt_scaled": "GT scaled",
            "cm2_gt_scaled_tau1.5": "GT scaled, τ=1.5",
            "map_cm2_gt_scaled": "GT scaled",
        }
    )
    res.runs["map_cm2_gt_scaled"] = {
        **res.runs["map_cm2_gt"],
        "name": "map_cm2_gt_scaled",
        "metrics": {
            **res.runs["map_cm2_gt"]["metrics"],
            "PCW": 0.7,
            "goal_confidence_near_goal": {"count": 11, "mean": 0.55, "max": 0.81, "above_gamma": 0.4545},
        },
    }
    budget = BUDGETS["medium"]
    text = "\n".join(report.scaling_section(res, budget))
    assert "on 600 collected train episodes (CM2-GT: 120) for 8,000 updates × 8 = 64,000 samples" in text
    assert "(CM2-GT: 16,000)" in text
    assert _row(text, "GT scaled")[1:7] == ["100 / 100", "9.88", "3.21", "40.0", "30.0", "20.0"]
    # The tau table carries the paper's CM2-GT rows of Table 4.
    assert _row(text, "GT scaled, τ=1.5")[9:14] == ["10.18", "5.01", "53.6", "49.5", "45.1"]
    pcw = [line for line in text.splitlines() if line.startswith("| GT scaled |") and "val_seen" in line]
    assert [c.strip() for c in pcw[0].strip("|").split("|")][1:] == [
        "70.0", "50.0", "0.55", "0.81", "45.5", "11", "80", "val_seen",
    ]  # fmt: skip
    checks = {e["name"].split(" (")[0]: e for e in verdicts.check_expectations(res)}
    # Scaled SR 30 % < CM2-GT 55 % by 25 pts, beyond the noise of 100 episodes per side.
    assert checks["Data scaling: CM2-GT on scaled data beats CM2-GT"]["verdict"] == "not held"
    assert checks["Data scaling: larger τ trades SR for SPL"]["verdict"].startswith("held")
    # 30 % vs 28 %: not the 5-point margin, and within noise.
    assert (
        checks["Data scaling: the no-language control is clearly worse than CM2-GT on scaled data"]["verdict"]
        == "not held (within noise)"
    )
    assert "## Data scaling" in report.render(res, budget, Path("."))


def test_large_budget_plan() -> None:
    """R2R-CE scale: the default world plus train-only houses, whole splits at 500 steps, CM2-GT without a store."""
    large = BUDGETS["large"]
    assert large.dataset.total_scenes - round(0.12 * 30) * 2 >= 150  # train houses: 22 base + 130 extra
    assert large.dataset.extra_train_scenes == 130 and large.dataset.scenes == 30
    assert large.cm2_gt_updates * large.batch_size >= 300_000
    # After the warm start from CM2-GT: ~4 h of CM2 training here, two carried pieces each (docs/fidelity.md).
    assert large.cm2_updates * large.batch_size == 32_000
    assert (large.eval_episodes_per_split, large.max_episode_steps) == (-1, 500)
    v = plan(large)
    assert v["model_cm2_gt"].depends == () and v["model_cm2_gt"].config["data_source"] == "ground_truth"
    assert "store_cm2_gt" not in v
    # CM2 and its ablation start from the trained CM2-GT (cm2.train.init_from), so they follow it.
    for model in ("model_cm2", "model_cm2_no_map_attn"):
        assert v[model].depends == ("store_cm2", "segmenter", "model_cm2_gt"), model
        assert v[model].config["warm_start_from"] == "model_cm2_gt" and "data_source" not in v[model].config
    assert "warm_start_from" not in plan(BUDGETS["small"])["model_cm2"].config
    assert v["store_cm2"].config["episodes"] == large.cm2_train_episodes == 2000
    assert v["store_cm2"].config["spread_over_scenes"] is True  # from every house, not the first 26
    for name in large.default_variants or ():
        assert name in v, name
    # Both CM2 trainings navigate the whole splits (the paper shows only CM2-w/o-MapAttn's maps).
    for name, model in (("cm2", "model_cm2"), ("cm2_no_map_attn", "model_cm2_no_map_attn")):
        assert name in large.default_variants and v[name].depends == (model, "eval_subset"), name
        assert v[name].splits == ("val_seen", "val_unseen")
    assert "cm2_no_map_attn" in tables.TABLE1_ROWS
    # The older budgets keep their stores and their hashes (cached results stay valid).
    medium = plan(BUDGETS["medium"])
    assert medium["model_cm2_gt"].depends == ("store_cm2_gt",)
    assert medium["store_cm2"].config["episodes"] == BUDGETS["medium"].train_episodes
    assert "cm2_train_episodes" not in BUDGETS["medium"].to_dict()
    assert "spread_store_episodes" not in BUDGETS["medium"].to_dict()
    assert "spread_over_scenes" not in medium["store_cm2"].config
    assert "extra_train_scenes" not in BUDGETS["medium"].dataset.to_dict()


def test_the_large_cm2_gt_run_keeps_its_work_folder() -> None:
    """The carried training state of the large CM2-GT run is restored by its work folder's name: a change to
    its variant's config (or anything it depends on) would start it over."""
    from experiments.run import Runner

    runner = Runner(BUDGETS["large"], Path("/nonexistent/r"), Path("/nonexistent/w"))
    assert runner.workdir("model_cm2_gt").name == "model_cm2_gt-101c9eafb16d4910"


def test_a_navigation_row_evaluates_val_unseen_first(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A run cut off between the splits of a row has val_unseen, the split the checks and the model cards read,
    in a partial result."""
    from experiments.run import Runner

    runner = Runner(BUDGETS["large"], tmp_path / "out", tmp_path / "work", data_root=tmp_path / "data")
    deps = {
        "eval_subset": {
            "data_path": {"subset": "d/{split}.json.gz"},
            "gt_path": {"subset": "g/{split}.json.gz"},
        },
        "model_cm2_gt": {"checkpoint": str(tmp_path / "ckpt.5.pth")},
    }
    monkeypatch.setattr(runner, "dep", lambda name: deps[name])
    order: list[str] = []
    episode = {"episode_id": "7", "metrics": {"success": 1.0}}

    def stage(config_name: str, overrides: dict, log: Path) -> float:
        order.append(overrides["habitat_baselines.eval.split"])
        if len(order) == 2:  # the first split is recorded before the second starts
            partial = json.loads(runner.result_path("cm2_gt").read_text())
            assert partial["status"] == "partial" and list(partial["splits"]) == ["val_unseen"]
            assert partial["splits"]["val_unseen"]["episodes"] == [episode]
            assert runner.cached("cm2_gt") is None
        return 1.0

    monkeypatch.setattr(cm2_runs, "run_stage", stage)
    monkeypatch.setattr(
        cm2_runs, "read_eval_output", lambda out, split: {"episodes": [episode], "stats": {"PCW": 0.5}}
    )
    result = runner._nav_eval(runner.variants["cm2_gt"])
    assert order == ["val_unseen", "val_seen"]
    assert list(result["splits"]) == ["val_unseen", "val_seen"]
    assert runner._nav_eval(runner.variants["cm2_gt_tau1.5"])["splits"].keys() == {"val_seen"}


def test_a_row_failing_in_its_second_split_keeps_the_first(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from experiments.run import Runner

    runner = Runner(BUDGETS["large"], tmp_path / "out", tmp_path / "work", data_root=tmp_path / "data")
    for dep in ("model_cm2_gt", "eval_subset"):
        atomic_write_json(runner.result_path(dep), {"status": "ok", "config_hash": runner.full_hash(dep)})
    deps = {
        "eval_subset": {"data_path": {"subset": "d"}, "gt_path": {"subset": "g"}},
        "model_cm2_gt": {"checkpoint": "ckpt.5.pth"},
    }
    monkeypatch.setattr(runner, "dep", lambda name: deps[name])

    def stage(config_name: str, overrides: dict, log: Path) -> float:
        if overrides["habitat_baselines.eval.split"] == "val_seen":
            raise cm2_runs.StageError("val_seen broke")
        return 1.0

    episodes = [{"episode_id": "1", "metrics": {"success": 1.0}}]
    monkeypatch.setattr(cm2_runs, "run_stage", stage)
    monkeypatch.setattr(cm2_runs, "read_eval_output", lambda out, split: {"episodes": episodes, "stats": {}})
    with pytest.raises(cm2_runs.StageError):
        runner.run("cm2_gt")
    failed = json.loads(runner.result_path("cm2_gt").read_text())
    assert failed["status"] == "failed" and list(failed["splits"]) == ["val_unseen"]
    assert runner.cached("cm2_gt") is None  # not finished: the next run evaluates it again
    results = Results({"cm2_gt": failed})
    assert (
        results.nav("cm2_gt", "val_unseen")["num_episodes"] == 1 and results.nav("cm2_gt", "val_seen") is None
    )


def test_eval_output_reads_every_local_rank_and_only_the_stats_settings(tmp_path: Path) -> None:
    # A 2-rank evaluation (cm2.eval.processes): its records are in the ranks' files, none in the main one;
    # a record of other settings (an earlier run in the same folder) is left out.
    (tmp_path / "stats_ckpt3_val_unseen.json").write_text(
        json.dumps({"SR": 0.5, "checkpoint_id": 3, "settings_key": "new"})
    )

    def record(episode: str, success: float, key: str = "new") -> str:
        return json.dumps({"episode_id": episode, "metrics": {"success": success}, "settings_key": key})

    rank0 = tmp_path / "episodes_ckpt3_val_unseen.rank0.jsonl"
    rank0.write_text(record("1", 1.0) + "\n" + record("9", 1.0, key="old") + "\n")
    (tmp_path / "episodes_ckpt3_val_unseen.rank1.jsonl").write_text(record("2", 0.0) + "\n")
    out = cm2_runs.read_eval_output(tmp_path, "val_unseen")
    assert out["stats"]["SR"] == 0.5
    assert out["episodes"] == [
        {"episode_id": "1", "metrics": {"success": 1.0}},
        {"episode_id": "2", "metrics": {"success": 0.0}},
    ]
    with pytest.raises(cm2_runs.StageError, match="no stats_ckpt"):
        cm2_runs.read_eval_output(tmp_path, "val_seen")


def test_a_cached_subset_whose_files_are_gone_is_made_again(tmp_path: Path) -> None:
    """On a new machine the results stay in the repository but the work folder is empty: the evaluation subset
    (cheap, read by later stages from the work folder) is written again, a baseline's result is kept."""
    from experiments.run import Runner

    calls: list[str] = []

    def runner() -> Runner:
        r = Runner(BUDGETS["small"], tmp_path / "results", tmp_path / "work", data_root=tmp_path / "data")

        def subset(v):
            calls.append(v.name)
            target = r.workdir(v.name) / "subset" / "val_unseen" / "val_unseen.json.gz"
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(b"episodes")
            return {
                "splits": {"val_unseen": {}},
                "data_path": {"subset": str(target).replace("val_unseen", "{split}")},
            }

        r.handlers["subset"] = subset
        r.handlers["baseline"] = lambda v: calls.append(v.name) or {"splits": {}}
        return r

    first = runner()
    first.run("eval_subset")
    first.run("random")
    runner().run("eval_subset")
    assert calls == ["eval_subset", "random"]  # both cached, the files are there
    shutil.rmtree(tmp_path / "work")
    again = runner()
    again.run("eval_subset")
    again.run("random")
    assert calls == ["eval_subset", "random", "eval_subset"]
    assert (again.workdir("eval_subset") / "subset" / "val_unseen" / "val_unseen.json.gz").is_file()


def test_the_whole_split_checks_read_intervals_paired_on_the_same_episodes() -> None:
    from experiments.reporting.whole_split_checks import interval_verdict, whole_split_checks

    assert interval_verdict(0.35, 0.31, 0.40, 0.30) == "held"
    assert interval_verdict(0.25, 0.20, 0.29, 0.30) == "not held"
    assert interval_verdict(0.283, 0.239, 0.332, 0.30) == "not held (within the interval)"
    assert interval_verdict(0.103, 0.047, 0.158, 0.10) == "held (within the interval)"

    # CM2-GT's whole val_unseen as it ran: 102 / 360 as given, 65 / 360 with shuffled instructions; 71 episodes
    # solved only as given, 34 only shuffled. Episodes come in paths of three wordings.
    ids = [str(2000 + i) for i in range(360)]
    given = [i < 102 for i in range(360)]
    shuffled = [71 <= i < 136 for i in range(360)]  # 31 shared successes, 34 of its own
    assert sum(shuffled) == 65 and sum(g and not s for g, s in zip(given, shuffled)) == 71
    assert sum(s and not g for g, s in zip(given, shuffled)) == 34

    def row(name: str, label: str, successes: list[bool]) -> dict:
        episodes = [{"episode_id": e, "metrics": {"success": float(s)}} for e, s in zip(ids, successes)]
        return {
            "name": name,
            "kind": "nav_eval",
            "status": "ok",
            "label": label,
            "splits": {"val_unseen": {"episodes": episodes}},
        }

    res = Results(
        {
            "cm2_gt": row("cm2_gt", "CM2-GT", given),
            "cm2_gt_no_language": row("cm2_gt_no_language", "shuffled", shuffled),
        }
    )
    checks = {c["name"]: c for c in whole_split_checks(res)}
    floor = checks["CM2-GT reaches SR >= 30 % on the whole val_unseen"]
    assert floor["verdict"] == "not held (within the interval)"
    assert floor["evidence"] == ["SR 28.3 % (102 / 360, 95 % CI 23.9-33.2)"]
    margin = checks["CM2-GT is >= 10 SR points above its no-language control (val_unseen, paired)"]
    assert margin["verdict"] == "held (within the interval)"
    assert margin["evidence"][0].startswith(
        "SR 28.3 % against 18.1 % on the 360 episodes both ran: +10.3 pts (95 % CI +"
    )
    assert "360 episodes resampled" in margin["evidence"][0]
    assert (
        margin["evidence"][1]
        == "solved only as given / only with the shuffled words: 71 / 34, McNemar p < 0.001"
    )
    assert checks["cm2 reaches SR >= 20 % on the whole val_unseen"]["verdict"] == "not run"
    # With the controls' facts the interval resamples the 120 paths instead.
    facts = [{"episode_id": e, "trajectory_id": i // 3} for i, e in enumerate(ids)]
    res.runs["instruction_controls"] = {"status": "ok", "kind": "controls_data", "facts": facts}
    margin = {c["name"]: c for c in whole_split_checks(res)}[
        "CM2-GT is >= 10 SR points above its no-language control (val_unseen, paired)"
    ]
    assert "120 paths resampled" in margin["evidence"][0]
