"""Bad datasets stop at load time, in the main process, with one error naming the file, the episode and the
field (issue: bad input stops at the entry point). The trainer configs use the checked ``CM2R2RVLN-v1`` loader;
a small fuzz test feeds it random truncations and byte flips."""

from __future__ import annotations

import gzip
import json
import os
import random
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import generate_world

from cm2_habitat.envs import dataset_episodes
from cm2_habitat.registration import compose_config
from habitat_extensions.io import DatasetError

SPLIT = "val_unseen"


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_world(tmp_path_factory.mktemp("bad_input") / "data")


def _copy(generated: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A private copy of the dataset folder (scenes are shared); returns (split file, scenes dir)."""
    src = generated / "datasets" / "R2R_VLNCE_v1-3_embedded"
    dst = tmp_path / "datasets"
    shutil.copytree(src, dst)
    return dst / SPLIT / f"{SPLIT}.json.gz", generated / "scene_datasets"


def _overrides(split_file: Path, scenes_dir: Path) -> list[str]:
    pattern = str(split_file.parent.parent / "{split}" / "{split}.json.gz")
    return [f'habitat.dataset.data_path="{pattern}"', f"habitat.dataset.scenes_dir={scenes_dir}",
            f"habitat.dataset.split={SPLIT}"]  # fmt: skip


def _load(split_file: Path, scenes_dir: Path) -> list[Any]:
    return dataset_episodes(compose_config("cm2", _overrides(split_file, scenes_dir)))


def _edit(split_file: Path, change: Callable[[dict], None]) -> None:
    with gzip.open(split_file, "rt") as f:
        data = json.load(f)
    change(data)
    with gzip.open(split_file, "wt") as f:
        json.dump(data, f)


def test_trainer_configs_use_the_checked_loader(generated: Path, tmp_path: Path) -> None:
    for name in ("cm2", "cm2_gt", "cm2_no_map_attn", "rgb_segmentation", "mp3d/cm2", "mp3d/cm2_gt"):
        assert compose_config(name).habitat.dataset.type == "CM2R2RVLN-v1", name
    split_file, scenes_dir = _copy(generated, tmp_path)
    assert len(_load(split_file, scenes_dir)) == 3


def _first_id(split_file: Path) -> str:
    with gzip.open(split_file, "rt") as f:
        return str(json.load(f)["episodes"][0]["episode_id"])


CASES: dict[str, tuple[Callable[[dict], None], str]] = {
    "nan start": (
        lambda d: d["episodes"][0]["start_position"].__setitem__(0, float("nan")),
        "start_position",
    ),
    "inf goal": (lambda d: d["episodes"][0]["goals"][0]["position"].__setitem__(2, float("inf")), "goal"),
    "unknown scene": (
        lambda d: d["episodes"][0].__setitem__("scene_id", "nowhere/nowhere.glb"),
        "unknown scene",
    ),
    "empty instruction": (
        lambda d: d["episodes"][0]["instruction"].__setitem__("instruction_text", "  "),
        "instruction_text",
    ),
    "missing field": (lambda d: d["episodes"][0].pop("reference_path"), "'reference_path'"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_episode_names_file_episode_and_field(generated: Path, tmp_path: Path, case: str) -> None:
    split_file, scenes_dir = _copy(generated, tmp_path)
    episode_id = _first_id(split_file)
    change, field = CASES[case]
    _edit(split_file, change)
    with pytest.raises(DatasetError) as err:
        _load(split_file, scenes_dir)
    message = str(err.value)
    assert str(split_file) in message and f"episode {episode_id}" in message and field in message


def test_truncated_file_and_missing_episodes_name_the_file(generated: Path, tmp_path: Path) -> None:
    split_file, scenes_dir = _copy(generated, tmp_path)
    blob = split_file.read_bytes()
    split_file.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(DatasetError, match="truncated") as err:
        _load(split_file, scenes_dir)
    assert str(split_file) in str(err.value)
    with gzip.open(split_file, "wt") as f:
        json.dump({"instruction_vocab": {"word_list": []}}, f)
    with pytest.raises(DatasetError, match="'episodes'") as err:
        _load(split_file, scenes_dir)
    assert str(split_file) in str(err.value)


def test_run_command_fails_once_before_any_worker(generated: Path, tmp_path: Path) -> None:
    """Through ``python -m habitat_baselines.run``: one error naming file, episode and field, no worker traces."""
    split_file, scenes_dir = _copy(generated, tmp_path)
    episode_id = _first_id(split_file)
    _edit(split_file, CASES["nan start"][0])
    cmd = [
        sys.executable,
        "-m",
        "habitat_baselines.run",
        "--config-name=cm2",
        "cm2.stage=collect",
        f"cm2.data.split={SPLIT}",
        f"cm2.data.store_path={tmp_path / 'store'}",
        "cm2.segmenter.use_gt_semantics=True",
        *_overrides(split_file, scenes_dir),
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300, env=env)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0
    assert f"{split_file}: episode {episode_id}: start_position" in out
    assert "EOFError" not in out and "BrokenPipeError" not in out and "_worker_env" not in out


def test_fuzzed_dataset_files_fail_clearly_or_load(generated: Path, tmp_path: Path) -> None:
    """Random truncations and byte flips of the .json.gz: a DatasetError naming the file, or a load whose
    episodes all pass the checks; never another exception."""
    split_file, scenes_dir = _copy(generated, tmp_path)
    pristine = split_file.read_bytes()
    rng = random.Random(0)
    outcomes = {"error": 0, "loaded": 0}
    for trial in range(24):
        blob = bytearray(pristine)
        if trial % 2:
            blob = blob[: rng.randrange(1, len(blob))]
        else:
            for _ in range(rng.randint(1, 4)):
                blob[rng.randrange(len(blob))] ^= 1 << rng.randrange(8)
        split_file.write_bytes(bytes(blob))
        try:
            episodes = _load(split_file, scenes_dir)
        except DatasetError as err:
            assert str(split_file) in str(err)
            outcomes["error"] += 1
        else:
            assert len(episodes) == 3
            outcomes["loaded"] += 1
    assert outcomes["error"] >= 12  # every truncation at least


def test_readme_split_override_parses_as_written() -> None:
    """The README's example override, split as the shell splits it, composes to the literal pattern."""
    import re
    import shlex

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    example = re.search(r"needs two quotes.*?`('habitat.dataset.data_path=[^`]+)`", readme, re.S)
    assert example is not None
    (override,) = shlex.split(example.group(1))
    config = compose_config("cm2", [override])
    assert (
        config.habitat.dataset.data_path
        == "data/datasets/R2R_VLNCE_v1-3_preprocessed/{split}/{split}.json.gz"
    )
    from hydra.errors import OverrideParseException

    with pytest.raises(OverrideParseException):  # the form the README showed before
        compose_config("cm2", [override.replace('"', "")])


def test_a_failing_worker_is_one_error_naming_episode_and_scene(generated: Path, tmp_path: Path) -> None:
    """A ground-truth file without an episode's entry passes the loader's checks but fails in the worker (the
    nDTW measure at reset): the run ends with one error naming the episode and scene, not pipe errors."""
    split_file, scenes_dir = _copy(generated, tmp_path)
    with gzip.open(split_file, "rt") as f:
        first = sorted(json.load(f)["episodes"], key=lambda e: str(e["episode_id"]))[0]
    gt_file = split_file.with_name(f"{SPLIT}_gt.json.gz")
    with gzip.open(gt_file, "rt") as f:
        gt = json.load(f)
    del gt[str(first["episode_id"])]
    with gzip.open(gt_file, "wt") as f:
        json.dump(gt, f)
    pattern = str(split_file.parent.parent / "{split}" / "{split}_gt.json.gz")
    cmd = [
        sys.executable,
        "-m",
        "habitat_baselines.run",
        "--config-name=cm2",
        "cm2.stage=collect",
        f"cm2.data.split={SPLIT}",
        "cm2.data.path_source=follower",
        f"cm2.data.store_path={tmp_path / 'store'}",
        "cm2.segmenter.use_gt_semantics=True",
        f'habitat.task.measurements.ndtw.gt_path="{pattern}"',
        "habitat.task.measurements.ndtw.fallback_to_reference_path=False",
        *_overrides(split_file, scenes_dir),
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300, env=env)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0
    scene = first["scene_id"].removeprefix("data/scene_datasets/")
    expected = (
        f"EnvironmentWorkerError: an environment worker failed during collect: episode {first['episode_id']} "
        f"(scene {scenes_dir / scene}), during reset: KeyError: 'ndtw: episode {first['episode_id']} is not in"
    )
    assert expected in out, out[-3000:]
    assert "EOFError" not in out and "BrokenPipeError" not in out and "Exception ignored" not in out


def test_a_worker_that_cannot_build_its_env_is_one_error_naming_the_cause(
    generated: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The segmenter's sensor in the workers refuses an RGB camera that does not pair with the depth camera
    while the environment is built: the run ends with that error, not with a dead worker's EOFError, and the
    vector env leaves no "Exception ignored" behind."""
    import gc
    import multiprocessing.forkserver

    import torch

    from cm2_habitat.checkpoints import atomic_torch_save
    from cm2_habitat.data.collect import collect_training_data
    from cm2_habitat.episodes import EnvironmentWorkerError
    from cm2_habitat.models import RGBSegmentationUNet

    split_file, scenes_dir = _copy(generated, tmp_path)
    segmenter = RGBSegmentationUNet(use_depth=False, widths=(4, 8, 8, 16))
    atomic_torch_save(
        {"state_dict": segmenter.state_dict(), "use_depth": False, "widths": [4, 8, 8, 16]},
        tmp_path / "segmenter.pth",
    )
    gt_pattern = str(split_file.parent.parent / "{split}" / "{split}_gt.json.gz")
    sensors = "habitat.simulator.agents.main_agent.sim_sensors"
    config = compose_config(
        "cm2",
        [
            *_overrides(split_file, scenes_dir),
            f'habitat.task.measurements.ndtw.gt_path="{gt_pattern}"',
            f"cm2.data.split={SPLIT}",
            f"cm2.data.store_path={tmp_path / 'store'}",
            f"cm2.segmenter.checkpoint={tmp_path / 'segmenter.pth'}",
            "cm2.segmenter.runs_in=env_workers",
            f"{sensors}.rgb_sensor.width=128",
            f"{sensors}.rgb_sensor.height=128",
        ],
    )
    torch.manual_seed(0)
    # habitat's workers come from a forkserver, and one already running (as after any earlier run in this
    # process) keeps the environment it started with: the report folder must reach the workers another way.
    multiprocessing.forkserver.ensure_running()
    unraisable: list = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    with pytest.raises(EnvironmentWorkerError) as err:
        collect_training_data(config)
    message = str(err.value)
    del err  # its traceback holds the vector env
    gc.collect()
    assert not unraisable, [u.exc_value for u in unraisable]
    assert "during the construction of the environment: ValueError: segmented_semantics pairs the pixels of the " \
        "'rgb' and 'depth' cameras, which differ in width, height" in message, message  # fmt: skip
    assert "rgb_sensor.width=256" in message and "EOFError" not in message


def test_main_job_work_folder_is_made_or_refused_by_name(tmp_path: Path) -> None:
    """``--workdir`` that does not exist yet is made (it crashed with FileNotFoundError); a file there is a
    usage error naming it, before any work."""
    from cm2_habitat.main_job import main, work_folder

    made = work_folder(tmp_path / "new" / "work")
    assert made.is_dir() and made == (tmp_path / "new" / "work").resolve()
    afile = tmp_path / "a_file"
    afile.write_text("x")
    with pytest.raises(NotADirectoryError, match="a_file"):
        work_folder(afile)
    with pytest.raises(SystemExit) as exit_info:
        main(["--workdir", str(afile)])
    assert exit_info.value.code == 2
