"""experiments.carry: a training's resume state carried to a new machine through the repository."""

from __future__ import annotations

import gzip
import json
import shutil
import time
from pathlib import Path

import pytest
import torch

from cm2_habitat.checkpoints import load_checkpoint_file, save_checkpoint
from cm2_habitat.training import RESUME_POINT, resume_source
from experiments import carry, cm2_runs
from experiments.common import atomic_write_json
from experiments.run import Runner
from experiments.variants import BUDGETS
from habitat_extensions.utils import file_sha256

FOLDER = "model_cm2_gt-0123456789abcdef"


def write_state(folder: Path, name: str, update: int, checkpoint_id: int, num_updates: int = 10**6) -> Path:
    """A checkpoint file with what resuming reads (weights, optimizer, progress) and a loss log to ``update``."""
    checkpoint = {
        "state_dict": {"w": torch.full((1000,), float(update) + 1e-3)},
        "optimizer": {
            "state": {
                0: {
                    "step": torch.tensor(float(update)),
                    "exp_avg": torch.full((1000,), 0.5),
                    "exp_avg_sq": torch.linspace(1e-8, 1e-2, 1000),
                }
            },
            "param_groups": [{"lr": 1e-4, "params": [0]}],
        },
        "config": {"habitat_baselines": {"num_updates": num_updates}},
        "extra_state": {"update": update, "samples_seen": 8 * update, "checkpoint_id": checkpoint_id},
    }
    path = folder / "checkpoints" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(path, checkpoint)
    (folder / "tb").mkdir(exist_ok=True)
    lines = "".join(json.dumps({"update": u, "loss": 10.0 - u / 100}) + "\n" for u in range(update))
    (folder / "tb" / "losses.jsonl").write_text(lines)
    return path


def test_a_carried_state_restores_into_a_new_machines_empty_folder(tmp_path: Path) -> None:
    old_machine, new_machine, carried = (
        tmp_path / "old" / FOLDER,
        tmp_path / "new" / FOLDER,
        tmp_path / "carry",
    )
    point = write_state(old_machine, RESUME_POINT, 500, checkpoint_id=0)

    record = carry.save(old_machine, carried, "data-a")
    assert record == {
        "file": RESUME_POINT,
        "update": 500,
        "samples_seen": 4000,
        "data_sha256": "data-a",
        "work_folder": FOLDER,
        "state_sha256": file_sha256(carried / FOLDER / carry.STATE),
    }
    # Weights packed exactly, second moments in 1 byte, first moments none: under a third of the resume file.
    assert (carried / FOLDER / carry.STATE).stat().st_size < 0.3 * point.stat().st_size

    assert carry.restore(carried, new_machine, "data-a")["update"] == 500
    path, checkpoint = resume_source(str(new_machine / "checkpoints"))
    assert Path(path).name == RESUME_POINT and checkpoint["extra_state"]["update"] == 500
    assert torch.equal(checkpoint["state_dict"]["w"], torch.full((1000,), 500.001))  # exactly
    adam = checkpoint["optimizer"]["state"][0]
    assert float(adam["step"]) == 500.0 and torch.equal(adam["exp_avg"], torch.zeros(1000))
    assert adam["exp_avg_sq"].dtype == torch.float32
    # 8-bit codes over log2 1e-8 .. 1e-2 (19.9 octaves): steps of 0.078 octaves, within 2.8 % of each value.
    torch.testing.assert_close(adam["exp_avg_sq"], torch.linspace(1e-8, 1e-2, 1000), rtol=0.028, atol=0)
    log = (new_machine / "tb" / "losses.jsonl").read_text()
    assert log == (old_machine / "tb" / "losses.jsonl").read_text() and len(log.splitlines()) == 500
    # Once the folder holds that state, or a later one, nothing is restored over it.
    assert carry.restore(carried, new_machine, "data-a") is None


def test_weights_pack_bit_for_bit_and_smaller_and_second_moments_within_half_a_code() -> None:
    generator = torch.Generator().manual_seed(0)
    weights = torch.randn(256, 1024, generator=generator) * 0.02
    packed = carry.pack_exact(weights)
    assert torch.equal(carry.unpack(packed), weights) and carry.unpack(packed).dtype == torch.float32
    assert packed["data"].numel() < 0.9 * weights.numel() * 4  # the sign-and-exponent plane deflates
    halves = torch.randn(7, 3, generator=generator).half()
    assert torch.equal(carry.unpack(carry.pack_exact(halves)), halves)

    moments = torch.cat([torch.zeros(10), torch.rand(5000, generator=generator).pow(8) * 1e-3 + 1e-12])
    back = carry.unpack(carry.pack_log_codes(moments))
    assert torch.equal(back[:10], torch.zeros(10))  # zeros stay zeros (parameters that never had a gradient)
    octaves = float(torch.log2(moments[10:].max() / moments[10:].min()))
    worst = 2 ** (octaves / 254 / 2) - 1  # half a code step
    ratio = back[10:] / moments[10:]
    assert float((ratio - 1).abs().max()) <= worst * 1.0001 and worst < 0.07
    assert torch.equal(carry.unpack(carry.pack_log_codes(torch.zeros(4))), torch.zeros(4))
    for odd in (torch.tensor(1.5), torch.zeros(0, 3), torch.randn(4, 6, generator=generator).t()):
        back = carry.unpack(carry.pack_exact(odd))  # 0-d, empty, strided
        assert back.shape == odd.shape and back.dtype == odd.dtype and torch.equal(back, odd)
    same = torch.full((3,), 2e-5)  # one value: every code is 1, which is that value (to float rounding)
    torch.testing.assert_close(carry.unpack(carry.pack_log_codes(same)), same, rtol=1e-6, atol=0)
    with pytest.raises(carry.CarryError, match="NaN or inf"):
        carry.pack_log_codes(torch.tensor([1e-4, float("inf")]))


def test_a_finished_training_is_told_by_its_updates_or_by_its_samples() -> None:
    def checkpoint(update: int, samples: int, num_updates: int, num_samples: int) -> dict:
        config = {
            "habitat_baselines": {"num_updates": num_updates},
            "cm2": {"train": {"num_samples": num_samples}},
        }
        return {"config": config, "extra_state": {"update": update, "samples_seen": samples}}

    assert carry.finished_training(checkpoint(4_000, 32_000, 4_000, -1))
    assert not carry.finished_training(checkpoint(3_999, 31_992, 4_000, -1))
    # A length in samples (config/mp3d/): num_updates is -1, which every update would otherwise reach.
    assert not carry.finished_training(checkpoint(500, 4_000, -1, 500_000))
    assert carry.finished_training(checkpoint(62_500, 500_000, -1, 500_000))
    assert not carry.finished_training({"config": {}, "extra_state": {"update": 10}})


def test_a_state_carried_in_the_earlier_form_still_restores(tmp_path: Path) -> None:
    """Plain weights and bf16 second moments, as the large run's CM2-GT state is carried."""
    run, carried = tmp_path / "work" / FOLDER, tmp_path / "carry"
    write_state(run, RESUME_POINT, 500, checkpoint_id=0)
    record = carry.save(run, carried, "data-a")
    state = torch.load(carried / FOLDER / carry.STATE, weights_only=False)
    state["state_dict"] = carry.expand_weights(state["state_dict"])
    state["optimizer"]["state"][0]["exp_avg_sq"] = torch.linspace(1e-8, 1e-2, 1000).to(torch.bfloat16)
    torch.save(state, carried / FOLDER / carry.STATE)
    atomic_write_json(
        carried / FOLDER / carry.RECORD,
        {**record, "state_sha256": file_sha256(carried / FOLDER / carry.STATE)},
    )

    new_machine = tmp_path / "new" / FOLDER
    assert carry.restore(carried, new_machine, "data-a")["update"] == 500
    checkpoint = load_checkpoint_file(str(new_machine / "checkpoints" / RESUME_POINT))
    assert torch.equal(checkpoint["state_dict"]["w"], torch.full((1000,), 500.001))
    adam = checkpoint["optimizer"]["state"][0]
    assert adam["exp_avg_sq"].dtype == torch.float32 and torch.equal(adam["exp_avg"], torch.zeros(1000))
    torch.testing.assert_close(adam["exp_avg_sq"], torch.linspace(1e-8, 1e-2, 1000), rtol=4e-3, atol=0)


def test_the_carry_follows_the_run_from_its_resume_point_to_a_numbered_checkpoint(tmp_path: Path) -> None:
    run, carried = tmp_path / "work" / FOLDER, tmp_path / "carry"
    write_state(run, RESUME_POINT, 500, checkpoint_id=0)
    carry.save(run, carried, "data-a")
    # The run writes ckpt.0 at update 625, which removes its resume point.
    (run / "checkpoints" / RESUME_POINT).unlink()
    write_state(run, "ckpt.0.pth", 625, checkpoint_id=0)

    record = carry.save(run, carried, "data-a")
    assert record["file"] == "ckpt.0.pth" and record["update"] == 625
    assert sorted(p.name for p in (carried / FOLDER).iterdir()) == [
        "carry.json",
        "losses.jsonl.gz",
        "state.pt",
    ]
    assert len(gzip.decompress((carried / FOLDER / "losses.jsonl.gz").read_bytes()).splitlines()) == 625
    # A folder behind it (its own resume point at 500) takes the checkpoint, which resuming then prefers.
    behind = tmp_path / "new" / FOLDER
    write_state(behind, RESUME_POINT, 500, checkpoint_id=0)
    carry.restore(carried, behind, "data-a")
    path, checkpoint = resume_source(str(behind / "checkpoints"))
    assert Path(path).name == "ckpt.0.pth" and checkpoint["extra_state"]["update"] == 625


def test_a_state_of_another_world_or_with_damaged_bytes_is_refused(tmp_path: Path) -> None:
    run, carried = tmp_path / "work" / FOLDER, tmp_path / "carry"
    write_state(run, RESUME_POINT, 500, checkpoint_id=0)
    carry.save(run, carried, "a" * 64)
    with pytest.raises(
        carry.CarryError, match=r"dataset aaaaaaaaaaaaaaaa\.\.\., but .* bbbbbbbbbbbbbbbb\.\.\."
    ):
        carry.restore(carried, tmp_path / "new" / FOLDER, "b" * 64)
    state = carried / FOLDER / carry.STATE
    state.write_bytes(state.read_bytes()[:-100])
    with pytest.raises(carry.CarryError, match=r"state\.pt is damaged"):
        carry.restore(carried, tmp_path / "new" / FOLDER, "a" * 64)
    assert not (tmp_path / "new").exists()


def test_the_runner_restores_the_carried_state_before_its_training_stage(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    work, carried = tmp_path / "work", tmp_path / "carry"
    runner = Runner(BUDGETS["large"], tmp_path / "out", work, data_root=tmp_path / "data", carry_root=carried)
    variant = runner.variants["model_cm2_gt"]
    write_state(tmp_path / "old" / runner.workdir(variant.name).name, RESUME_POINT, 2, checkpoint_id=0)
    carry.save(tmp_path / "old" / runner.workdir(variant.name).name, carried, runner.data_sha256())

    seen = {}

    def stage(config_name: str, overrides: dict, log: Path) -> float:
        folder = overrides["habitat_baselines.checkpoint_folder"]
        seen["update"] = resume_source(folder)[1]["extra_state"]["update"]
        return 0.0

    monkeypatch.setattr(cm2_runs, "run_stage", stage)
    monkeypatch.setattr(cm2_runs, "latest_checkpoint", lambda folder: Path(folder) / RESUME_POINT)
    monkeypatch.setattr(cm2_runs, "learning_curves", lambda folder, batch: {})
    runner._train(variant)
    assert seen == {"update": 2}
    # --force starts again from nothing: the carried state stays where it is.
    runner.force = {variant.name}
    for path in (runner.workdir(variant.name) / "checkpoints").iterdir():
        path.unlink()
    seen.clear()
    monkeypatch.setattr(cm2_runs, "run_stage", lambda *a: seen.setdefault("ran", True) and 0.0)
    runner._train(variant)
    assert seen == {"ran": True}
    assert resume_source(str(runner.workdir(variant.name) / "checkpoints")) is None


def test_the_cli_carries_every_training_folder_but_forced_reruns_leftovers(tmp_path: Path) -> None:
    work, carried = tmp_path / "work", tmp_path / "carry"
    write_state(work / FOLDER, RESUME_POINT, 500, checkpoint_id=0)
    write_state(work / "model_cm2-fedcba9876543210", "ckpt.1.pth", 700, checkpoint_id=1)
    write_state(work / f"{FOLDER}.previous", RESUME_POINT, 100, checkpoint_id=0)  # what --force moved aside
    (work / "model_cm2_scaled-0000000000000000" / "checkpoints").mkdir(parents=True)  # nothing trained yet
    write_records(
        work / "cm2_gt-0123456789abcdef" / "val_unseen", "episodes_ckpt1_val_unseen.jsonl", range(3)
    )
    assert (
        carry.main(["--work", str(work), "--data-root", str(tmp_path / "data"), "--carry", str(carried)]) == 0
    )
    assert sorted(p.name for p in carried.iterdir()) == [
        "cm2_gt-0123456789abcdef",
        "model_cm2-fedcba9876543210",
        FOLDER,
    ]
    assert json.loads((carried / "model_cm2-fedcba9876543210" / "carry.json").read_text())["update"] == 700
    record = json.loads((carried / "cm2_gt-0123456789abcdef" / "val_unseen" / "carry.json").read_text())
    assert record["records"]["episodes_ckpt1_val_unseen.jsonl"]["records"] == 3


def test_a_state_without_optimizer_is_refused_by_name(tmp_path: Path) -> None:
    run = tmp_path / "work" / FOLDER
    path = write_state(run, "ckpt.0.pth", 625, checkpoint_id=0)
    checkpoint = load_checkpoint_file(str(path))
    del checkpoint["optimizer"]
    save_checkpoint(path, checkpoint)
    with pytest.raises(carry.CarryError, match=r"ckpt\.0\.pth has no optimizer state"):
        carry.save(run, tmp_path / "carry", "data-a")


def _wait_for(condition, what: str, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.02)


def test_a_running_training_is_carried_while_it_runs_and_when_it_ends(tmp_path: Path) -> None:
    run, carried = tmp_path / "work" / FOLDER, tmp_path / "carry"
    record = carried / FOLDER / carry.RECORD

    def carried_update() -> int:
        return json.loads(record.read_text())["update"] if record.is_file() else -1

    with carry.Keeper(run, carried, "data-a", every_s=0.05) as keeper:  # saves every 0.05 s, and at the end
        write_state(run, RESUME_POINT, 500, checkpoint_id=0)
        _wait_for(lambda: carried_update() == 500, "the resume point at 500 was not carried while running")
        # A state that cannot be carried is logged and kept as the error; the training goes on, and the carry
        # keeps the last good state.
        # (made aside and then written in one go, so the keeper never sees the good state at 750)
        broken = load_checkpoint_file(
            str(write_state(tmp_path / "aside", RESUME_POINT, 750, checkpoint_id=0))
        )
        del broken["optimizer"]
        save_checkpoint(run / "checkpoints" / RESUME_POINT, broken)
        _wait_for(lambda: isinstance(keeper.error, carry.CarryError), "the failed save was not reported")
        assert carried_update() == 500
        write_state(run, RESUME_POINT, 1000, checkpoint_id=0)
    assert carried_update() == 1000 and keeper.error is None and keeper.record["update"] == 1000
    assert carry.restore(carried, tmp_path / "new" / FOLDER, "data-a")["update"] == 1000
    with pytest.raises(ValueError, match="--carry-every-min"):
        carry.Keeper(run, carried, "data-a", every_s=0)


def test_the_runner_carries_what_its_training_stage_reached(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    carried = tmp_path / "carry"
    runner = Runner(
        BUDGETS["large"], tmp_path / "out", tmp_path / "work", data_root=tmp_path / "data", carry_root=carried
    )
    variant = runner.variants["model_cm2_gt"]

    def stage(config_name: str, overrides: dict, log: Path) -> float:  # a training that reaches update 7
        write_state(Path(overrides["habitat_baselines.checkpoint_folder"]).parent, RESUME_POINT, 7, 0)
        return 0.0

    monkeypatch.setattr(cm2_runs, "run_stage", stage)
    monkeypatch.setattr(cm2_runs, "latest_checkpoint", lambda folder: Path(folder) / RESUME_POINT)
    monkeypatch.setattr(cm2_runs, "learning_curves", lambda folder, batch: {})
    runner._train(variant)  # the default interval (30 min) never elapses: this is the save at the end
    record = json.loads((carried / runner.workdir(variant.name).name / carry.RECORD).read_text())
    assert record["update"] == 7 and record["data_sha256"] == runner.data_sha256()


def write_records(out_dir: Path, name: str, episodes: range, tail: str = "") -> None:
    """Per-episode records as an evaluation appends them (``tail``: a line still being written)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    lines = "".join(
        json.dumps({"episode_id": str(e), "metrics": {"success": float(e % 2)}, "settings_key": "k"}) + "\n"
        for e in episodes
    )
    (out_dir / name).write_text(lines + tail)


def test_an_evaluations_episode_records_restore_on_a_new_machine(tmp_path: Path) -> None:
    from cm2_habitat.evaluation import read_rank_files

    row = "cm2_gt-0123456789abcdef"
    out_dir, carried = tmp_path / "work" / row / "val_unseen", tmp_path / "carry"
    write_records(
        out_dir, "episodes_ckpt5_val_unseen.rank0.jsonl", range(0, 3), tail='{"episode_id": "9", "me'
    )
    write_records(out_dir, "episodes_ckpt5_val_unseen.rank1.jsonl", range(3, 5))
    record = carry.save_evaluation(out_dir, carried, "data-a")
    # The line being written is not carried; the files are small and gzipped beside their record.
    assert {name: f["records"] for name, f in record["records"].items()} == {
        "episodes_ckpt5_val_unseen.rank0.jsonl": 3,
        "episodes_ckpt5_val_unseen.rank1.jsonl": 2,
    }
    assert carry.save_evaluation(out_dir, carried, "data-a") == record  # unchanged: not written again
    assert carry.evaluation_entry(carried, out_dir) == carried / row / "val_unseen"
    new = tmp_path / "new" / row / "val_unseen"
    assert carry.restore_evaluation(carried, new, "data-a") == record
    done = read_rank_files(new / "episodes_ckpt5_val_unseen.jsonl", "metrics", "k")
    assert sorted(done) == ["0", "1", "2", "3", "4"] and done["3"] == {"success": 1.0}
    # Records of the same count but other content (a forced rerun's) replace the carried ones.
    write_records(out_dir, "episodes_ckpt5_val_unseen.rank1.jsonl", range(5, 7))
    changed = carry.save_evaluation(out_dir, carried, "data-a")
    assert changed != record and changed["records"]["episodes_ckpt5_val_unseen.rank1.jsonl"]["records"] == 2
    # A damaged carried file is refused by name.
    gz = carried / row / "val_unseen" / "episodes_ckpt5_val_unseen.rank0.jsonl.gz"
    gz.write_bytes(gzip.compress(b'{"episode_id": "0"}\n'))
    with pytest.raises(carry.CarryError, match=r"rank0\.jsonl\.gz is damaged"):
        carry.restore_evaluation(carried, tmp_path / "third" / row / "val_unseen", "data-a")
    gz.write_bytes(b"not gzip")
    with pytest.raises(carry.CarryError, match=r"rank0\.jsonl\.gz cannot be read"):
        carry.restore_evaluation(carried, tmp_path / "third" / row / "val_unseen", "data-a")
    # A folder already as far or further on is left as it is; another world's records are refused.
    write_records(new, "episodes_ckpt5_val_unseen.rank1.jsonl", range(3, 8))
    assert carry.restore_evaluation(carried, new, "data-a") is None
    assert len(read_rank_files(new / "episodes_ckpt5_val_unseen.jsonl", "metrics", "k")) == 8
    with pytest.raises(carry.CarryError, match=r"made on dataset data-a\.\.\., but the run now uses data-b"):
        carry.restore_evaluation(carried, tmp_path / "other" / row / "val_unseen", "data-b")
    assert (
        carry.restore_evaluation(carried, tmp_path / "x" / "other-0000000000000000" / "val_unseen", "data-a")
        is None
    )
    # The CLI carries the evaluations under --work too, not a forced rerun's leftovers.
    write_records(
        tmp_path / "work" / f"{row}.previous" / "val_seen", "episodes_ckpt5_val_seen.jsonl", range(2)
    )
    assert carry.evaluation_folders(tmp_path / "work") == [out_dir]


def test_the_runner_restores_and_carries_an_evaluated_splits_records(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from cm2_habitat.evaluation import read_rank_files

    carried = tmp_path / "carry"
    runner = Runner(
        BUDGETS["large"], tmp_path / "out", tmp_path / "work", data_root=tmp_path / "data", carry_root=carried
    )
    variant = runner.variants["cm2_gt_tau1.5"]  # val_seen only
    out_dir = runner.workdir(variant.name) / "val_seen"
    name = "episodes_ckpt5_val_seen.jsonl"
    write_records(tmp_path / "old" / out_dir.parent.name / "val_seen", name, range(4))
    carry.save_evaluation(tmp_path / "old" / out_dir.parent.name / "val_seen", carried, runner.data_sha256())
    deps = {
        "eval_subset": {"data_path": {"subset": "d/{split}"}, "gt_path": {"subset": "g/{split}"}},
        "model_cm2_gt": {"checkpoint": str(tmp_path / "ckpt.5.pth")},
    }
    monkeypatch.setattr(runner, "dep", lambda dep: deps[dep])
    seen = {}

    def stage(config_name: str, overrides: dict, log: Path) -> float:  # evaluates 2 more episodes
        folder = Path(overrides["cm2.eval.output_dir"])
        seen["before"] = len(read_rank_files(folder / name, "metrics", "k"))
        write_records(folder, name, range(6))
        return 1.0

    monkeypatch.setattr(cm2_runs, "run_stage", stage)
    monkeypatch.setattr(cm2_runs, "read_eval_output", lambda out, split: {"episodes": [], "stats": {}})
    runner._nav_eval(variant)
    assert seen == {"before": 4}
    record = json.loads((carried / out_dir.parent.name / "val_seen" / carry.RECORD).read_text())
    assert record["records"][name]["records"] == 6 and record["data_sha256"] == runner.data_sha256()


def test_a_forced_rerun_drops_what_was_carried_for_its_folder(tmp_path: Path) -> None:
    carried = tmp_path / "carry"
    runner = Runner(
        BUDGETS["large"],
        tmp_path / "out",
        tmp_path / "work",
        data_root=tmp_path / "data",
        carry_root=carried,
        force=["cm2_gt_tau1.5"],
    )
    folder = runner.workdir("cm2_gt_tau1.5")
    write_records(folder / "val_seen", "episodes_ckpt5_val_seen.jsonl", range(4))
    carry.save_evaluation(folder / "val_seen", carried, runner.data_sha256())
    other = runner.workdir("cm2_gt_tau1.0")
    write_records(other / "val_seen", "episodes_ckpt5_val_seen.jsonl", range(4))
    carry.save_evaluation(other / "val_seen", carried, runner.data_sha256())
    runner.handlers["nav_eval"] = lambda v: {"splits": {}}
    for dep in ("model_cm2_gt", "eval_subset"):  # the row's dependencies, finished
        atomic_write_json(runner.result_path(dep), {"status": "ok", "config_hash": runner.full_hash(dep)})
    runner.run("cm2_gt_tau1.5")
    # The forced row's old records are gone from the carry (a later run cannot restore them); the others stay.
    assert (
        not (carried / folder.name).exists() and (carried / other.name / "val_seen" / carry.RECORD).is_file()
    )


def test_a_finished_training_on_a_new_machine_comes_back_from_its_carried_state(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Its result is in the repository but the checkpoint its evaluations read is not: the runner restores the
    carried state into the empty work folder, and with nothing left to train runs no stage."""
    carried = tmp_path / "carry"
    runner = Runner(
        BUDGETS["large"], tmp_path / "out", tmp_path / "work", data_root=tmp_path / "data", carry_root=carried
    )
    name = "model_cm2_gt"
    old = tmp_path / "old" / runner.workdir(name).name
    final = write_state(old, "ckpt.5.pth", 37_500, checkpoint_id=5, num_updates=37_500)
    carry.save(old, carried, runner.data_sha256())
    # Only evaluations read a finished training's checkpoint: its optimizer state is not carried.
    assert "optimizer" not in torch.load(carried / old.name / carry.STATE, weights_only=False)
    atomic_write_json(
        runner.result_path(name),
        {"status": "ok", "config_hash": runner.full_hash(name), "checkpoint": str(final)},
    )
    trained = []
    monkeypatch.setattr(cm2_runs, "run_stage", lambda *a: trained.append(1) or 0.0)
    monkeypatch.setattr(cm2_runs, "learning_curves", lambda folder, batch: {})
    assert runner.run(name)["checkpoint"] == str(final)  # the file is there: cached
    shutil.rmtree(tmp_path / "old")
    result = runner.run(name)
    restored = runner.workdir(name) / "checkpoints" / "ckpt.5.pth"
    assert result["checkpoint"] == str(restored) and trained == []  # nothing was left to train
    back = load_checkpoint_file(str(restored))
    assert back["extra_state"]["update"] == 37_500 and "optimizer" not in back
    assert torch.equal(back["state_dict"]["w"], torch.full((1000,), 37_500.001))
    assert carry.save(runner.workdir(name), carried, runner.data_sha256())["update"] == 37_500  # kept
    # Its result lost later on that machine: the folder, already finished, is not handed to the trainer again
    # (whose resume needs the optimizer state the carry left out).
    runner.result_path(name).unlink()
    assert runner.run(name)["checkpoint"] == str(restored) and trained == []


def test_the_segmenter_comes_back_on_a_new_machine_instead_of_being_trained_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """CM2's store and evaluations must read the chi_hat of one segmenter, whichever machine runs them."""
    carried = tmp_path / "carry"
    runner = Runner(
        BUDGETS["large"], tmp_path / "out", tmp_path / "work", data_root=tmp_path / "data", carry_root=carried
    )
    trained = []

    def train_segmenter(config: str, overrides: dict, log: Path) -> float:
        trained.append(config)
        Path(overrides["cm2.segmenter.checkpoint"]).write_bytes(b"weights " * 1000)
        return 12.0

    monkeypatch.setattr(cm2_runs, "run_stage", train_segmenter)
    monkeypatch.setattr(cm2_runs, "learning_curves", lambda folder, batch: {"loss": [[1.0, 2.0]]})
    wd = runner.workdir("segmenter")
    wd.mkdir(parents=True)
    first = runner.run("segmenter")
    assert trained == ["rgb_segmentation"] and first["curves"] == {"loss": [[1.0, 2.0]]}
    record = json.loads((carried / wd.name / carry.RECORD).read_text())
    assert record["sha256"] == file_sha256(wd / carry.SEGMENTER) and record["work_folder"] == wd.name

    shutil.rmtree(tmp_path / "work")  # a new machine: the result is in the repository, the file is not
    monkeypatch.setattr(cm2_runs, "learning_curves", lambda folder, batch: {})
    again = runner.run("segmenter")
    assert trained == ["rgb_segmentation"]  # not trained again
    assert (wd / carry.SEGMENTER).read_bytes() == b"weights " * 1000
    assert again["curves"] == {"loss": [[1.0, 2.0]]} and again["stage_wall_s"] == first["stage_wall_s"]
    # A damaged carried file is refused by name.
    (wd / carry.SEGMENTER).unlink()
    (carried / wd.name / f"{carry.SEGMENTER}.gz").write_bytes(gzip.compress(b"other"))
    with pytest.raises(carry.CarryError, match=r"segmenter\.pth\.gz is damaged"):
        carry.restore_segmenter(carried, wd, runner.data_sha256())


def test_a_store_training_asks_for_the_episodes_its_store_holds(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The trainer first completes its store: with the large store's 2,000 episodes spread over every house, a
    training that asked for the first 2,000 would be refused (or collect others)."""
    runner = Runner(BUDGETS["large"], tmp_path / "out", tmp_path / "work", data_root=tmp_path / "data")
    for dep in ("store_cm2", "segmenter", "model_cm2_gt"):
        atomic_write_json(
            runner.result_path(dep),
            {"status": "ok", "config_hash": runner.full_hash(dep), "store_path": "/s", "checkpoint": "/c"},
        )
    seen: dict = {}

    def stage(config: str, overrides: dict, log: Path) -> float:
        seen.update(overrides)
        write_state(runner.workdir("model_cm2"), "ckpt.5.pth", 4_000, checkpoint_id=5, num_updates=4_000)
        return 1.0

    monkeypatch.setattr(cm2_runs, "run_stage", stage)
    monkeypatch.setattr(cm2_runs, "learning_curves", lambda folder, batch: {})
    runner.run("model_cm2")
    assert seen["cm2.data.spread_over_scenes"] is True and seen["cm2.data.num_episodes"] == 2000
    assert seen["cm2.data.store_path"] == "/s" and seen["cm2.train.init_from"] == "/c"
