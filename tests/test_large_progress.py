"""experiments.large_progress (the record of a training run that outlives sessions) and the interim looks at
its checkpoints (experiments.large_interim_eval, experiments.large_interim_summary)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from experiments import large_interim_eval, large_interim_summary, large_progress


def write_run(work: Path, updates: list[tuple[int, float]], checkpoints: tuple[str, ...]) -> Path:
    folder = work / "model_cm2_gt-0123456789abcdef"
    (folder / "tb").mkdir(parents=True, exist_ok=True)
    (folder / "checkpoints").mkdir(exist_ok=True)
    lines = [json.dumps({"update": u, "loss": loss, "loss_waypoint": loss / 2}) for u, loss in updates]
    (folder / "tb" / "losses.jsonl").write_text("\n".join(lines) + "\n")
    for name in checkpoints:
        (folder / "checkpoints" / name).write_bytes(b"")
    return folder


def test_progress_keeps_the_last_record_of_each_update_and_the_sessions(tmp_path: Path) -> None:
    work, out = tmp_path / "work", tmp_path / "out"
    out.mkdir()
    # Updates 0-249, then a resumed run that rewrote 200-249 and went on to 349.
    first = [(u, 100.0 - u / 10) for u in range(250)]
    write_run(work, first + [(u, 1.0 + u / 1000) for u in range(200, 350)], ("ckpt.0.pth", "resume.pth"))
    args = ["--work", str(work), "--out", str(out), "--machine", "m1"]
    assert large_progress.main([*args, "--session", "first: from 0"]) == 0
    path = out / "progress_model_cm2_gt.json"
    record = json.loads(path.read_text())
    assert record["updates_done"] == 350 and record["samples_done"] == 2800
    assert [r["update"] for r in record["losses_every_100_updates"]] == [0, 100, 200, 300]
    assert [r["loss"] for r in record["losses_every_100_updates"]] == [100.0, 90.0, 1.2, 1.3]
    assert record["checkpoint_files"] == ["ckpt.0.pth", "resume.pth"] and record["machine"] == "m1"

    # The same session again replaces its line; the next one adds a line.
    large_progress.main([*args, "--session", "first: from 0 to 350"])
    large_progress.main([*args, "--session", "second: resumed"])
    assert json.loads(path.read_text())["sessions"] == ["first: from 0 to 350", "second: resumed"]

    # A restart keeps the old run under previous_runs, with the reason, and begins a new session list.
    write_run(work, [(u, 50.0) for u in range(120)], ("resume.pth",))
    large_progress.main(
        ["--work", str(work), "--out", str(out), "--restarted", "new machine", "--session", "third"]
    )
    record = json.loads(path.read_text())
    (previous,) = record["previous_runs"]
    assert previous["why_it_ended"] == "new machine" and previous["updates_done"] == 350
    assert previous["sessions"] == ["first: from 0 to 350", "second: resumed"] and previous["machine"] == "m1"
    assert record["sessions"] == ["third"] and record["updates_done"] == 120
    assert [r["update"] for r in record["losses_every_100_updates"]] == [0, 100]


def test_progress_figure_plots_running_medians_of_every_run(tmp_path: Path) -> None:
    # 12 records: losses 0, 10, ..., 110 with one outlier at update 1000 that a median of 10 ignores.
    records = [{"update": 100 * i, "loss": 10.0 * i, "loss_waypoint": 1.0 * i} for i in range(12)]
    records[10]["loss"] = 1e6
    curves = large_progress.smoothed_curves(records, batch_size=8)
    assert curves["train/loss"] == [[7200.0, 45.0], [8000.0, 55.0], [8800.0, 65.0]]
    assert curves["train/loss_waypoint"] == [[7200.0, 4.5], [8000.0, 5.5], [8800.0, 6.5]]
    assert large_progress.smoothed_curves(records[:9], batch_size=8) == {
        "train/loss": [],
        "train/loss_waypoint": [],
    }

    work, out = tmp_path / "work", tmp_path / "out"
    out.mkdir()
    write_run(work, [(u, 100.0 - u / 100) for u in range(1500)], ("ckpt.0.pth",))
    assert large_progress.main(["--work", str(work), "--out", str(out)]) == 0
    png = (out / "figures" / "progress_model_cm2_gt.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def _interim(successes: int, control: int, random: int, **keys: int) -> dict:
    def row(k: int) -> dict:
        return {"episodes": 20, "successes": k, "SR_95ci": large_interim_summary.wilson(k, 20)}

    rows = {"eval_ckpt.0_subset": row(successes), "eval_ckpt.0_subset_shuffled": row(control)}
    return {**keys, "rows": rows, "baselines_on_the_same_episodes": {"random": row(random)}}


def test_interim_points_name_their_run_and_samples(tmp_path: Path) -> None:
    # Run 1's files carry no run key; a later run's carry it and their own name.
    (tmp_path / "interim_cm2_gt_50k.json").write_text(json.dumps(_interim(2, 1, 0)))
    assert large_interim_summary.run_number(tmp_path) == 1
    (tmp_path / "progress_model_cm2_gt.json").write_text(json.dumps({"previous_runs": [{}]}))
    assert large_interim_summary.run_number(tmp_path) == 2
    later = large_interim_summary.interim_file(tmp_path, 2, 50_000)
    assert later.name == "interim_cm2_gt_run2_50k.json"
    later.write_text(json.dumps(_interim(5, 2, 1, run=2, samples=50_000)))

    points = large_interim_summary.interim_points(tmp_path)
    assert [(p["run"], p["samples"]) for p in points] == [(1, 50_000), (2, 50_000)]
    sr, low, high = points[1]["rows"]["cm2_gt"]
    assert sr == 0.25 and low < 0.25 < high and points[1]["rows"]["control"][0] == 0.1
    assert points[0]["rows"]["random"][0] == 0.0

    png = Path(large_interim_summary.interim_figure(tmp_path)).read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert large_interim_summary.interim_figure(tmp_path / "nothing") is None


def test_interim_eval_writes_where_the_summary_reads(tmp_path: Path) -> None:
    large, interim = tmp_path / "large", tmp_path / "large" / "interim"
    checkpoint = tmp_path / "checkpoints" / "ckpt.1.pth"
    folder = large_interim_eval.eval_folder(checkpoint, "subset_shuffled", interim)
    assert folder == interim / "eval_ckpt.1_subset_shuffled"  # the summary's eval_<checkpoint stem>_<kind>
    command = large_interim_eval.eval_command(checkpoint, "subset", large, interim)
    assert command[1:4] == ["-m", "habitat_baselines.run", "--config-name=cm2_gt"]
    assert f"habitat.dataset.data_path='{interim}/subset/{{split}}/{{split}}.json.gz'" in command
    assert f"habitat_baselines.eval_ckpt_path_dir={checkpoint}" in command
    assert f"cm2.eval.output_dir={interim}/eval_ckpt.1_subset" in command
    with pytest.raises(FileNotFoundError, match=r"no eval_subset-\* folder under .*work"):
        large_interim_eval.eval_subset(large)
    for name in ("eval_subset-b", "eval_subset-a"):
        (large / "work" / name).mkdir(parents=True)
    assert large_interim_eval.eval_subset(large) == large / "work" / "eval_subset-a"
