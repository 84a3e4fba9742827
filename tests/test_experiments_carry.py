"""experiments.carry: a training's resume state carried to a new machine through the repository."""

from __future__ import annotations

import gzip
import json
import time
from pathlib import Path

import pytest
import torch

from cm2_habitat.checkpoints import load_checkpoint_file, save_checkpoint
from cm2_habitat.training import RESUME_POINT, resume_source
from experiments import carry, cm2_runs
from experiments.run import Runner
from experiments.variants import BUDGETS
from habitat_extensions.utils import file_sha256

FOLDER = "model_cm2_gt-0123456789abcdef"


def write_state(folder: Path, name: str, update: int, checkpoint_id: int) -> Path:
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
        "config": {},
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
    # Weights 4 bytes each, second moments 2, first moments none: 6 of the resume file's 12 bytes per weight.
    assert (carried / FOLDER / carry.STATE).stat().st_size < 0.6 * point.stat().st_size

    assert carry.restore(carried, new_machine, "data-a")["update"] == 500
    path, checkpoint = resume_source(str(new_machine / "checkpoints"))
    assert Path(path).name == RESUME_POINT and checkpoint["extra_state"]["update"] == 500
    assert torch.equal(checkpoint["state_dict"]["w"], torch.full((1000,), 500.001))  # exactly
    adam = checkpoint["optimizer"]["state"][0]
    assert float(adam["step"]) == 500.0 and torch.equal(adam["exp_avg"], torch.zeros(1000))
    assert adam["exp_avg_sq"].dtype == torch.float32
    torch.testing.assert_close(adam["exp_avg_sq"], torch.linspace(1e-8, 1e-2, 1000), rtol=4e-3, atol=0)
    log = (new_machine / "tb" / "losses.jsonl").read_text()
    assert log == (old_machine / "tb" / "losses.jsonl").read_text() and len(log.splitlines()) == 500
    # Once the folder holds that state, or a later one, nothing is restored over it.
    assert carry.restore(carried, new_machine, "data-a") is None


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
    assert (
        carry.main(["--work", str(work), "--data-root", str(tmp_path / "data"), "--carry", str(carried)]) == 0
    )
    assert sorted(p.name for p in carried.iterdir()) == ["model_cm2-fedcba9876543210", FOLDER]
    assert json.loads((carried / "model_cm2-fedcba9876543210" / "carry.json").read_text())["update"] == 700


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
        path = write_state(run, RESUME_POINT, 750, checkpoint_id=0)
        broken = load_checkpoint_file(str(path))
        del broken["optimizer"]
        save_checkpoint(path, broken)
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
