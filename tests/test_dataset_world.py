"""The generator on the real embedded world: layout, habitat's loader, validator, bad input, kill + resume."""

from __future__ import annotations

import dataclasses
import gzip
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import generate_command

from habitat_extensions.conventions import SUCCESS_DISTANCE_M, Action
from habitat_extensions.embedded.datasets import generate as gen
from habitat_extensions.embedded.datasets.validate import dataset_scene_path, validate_dataset
from habitat_extensions.io import read_json_gz

TINY = gen.GenerationParams(scenes=3, episodes_per_scene=9, seed=7)
REPO = Path(__file__).resolve().parent.parent


def tiny_dataset_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Build the tiny dataset once per session (a second call finds the manifest and returns at once)."""
    root = tmp_path_factory.getbasetemp() / "tiny_r2r_embedded"
    gen.generate(root, TINY, workers=1, progress=False)
    return root


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_dataset_root(tmp_path_factory)


def _load_split(root: Path, split: str):
    from habitat.config.default_structured_configs import DatasetConfig
    from habitat.datasets.vln.r2r_vln_dataset import VLNDatasetV1
    from omegaconf import OmegaConf

    layout = gen.Layout(root)
    cfg = OmegaConf.structured(
        DatasetConfig(
            type="R2RVLN-v1",
            split=split,
            data_path=layout.data_path_pattern(),
            scenes_dir=str(layout.scenes_root),
        )
    )
    return VLNDatasetV1(cfg)


def test_layout_is_r2r_vlnce(tiny_root):
    ds = tiny_root / "datasets" / gen.DATASET_NAME
    names = sorted(str(p.relative_to(ds)) for p in ds.rglob("*") if p.is_file())
    assert names == [
        "manifest.json",
        "test/test.json.gz",
        "test/test_withheld.json.gz",
        "train/train.json.gz",
        "train/train_gt.json.gz",
        "val_seen/val_seen.json.gz",
        "val_seen/val_seen_gt.json.gz",
        "val_unseen/val_unseen.json.gz",
        "val_unseen/val_unseen_gt.json.gz",
    ]
    data = read_json_gz(ds / "train" / "train.json.gz")
    assert set(data) == {"episodes", "instruction_vocab"}
    ep = data["episodes"][0]
    assert set(ep) == {"episode_id", "trajectory_id", "scene_id", "start_position", "start_rotation", "info",
                       "goals", "reference_path", "instruction"}  # fmt: skip
    assert ep["scene_id"].startswith(f"cm2_embedded/cm2e_s{TINY.seed}_") and ep["scene_id"].endswith(".glb")
    assert ep["goals"][0]["radius"] == 3.0 and 4 <= len(ep["reference_path"]) <= 7
    assert ep["reference_path"][0] == ep["start_position"]
    assert ep["reference_path"][-1] == ep["goals"][0]["position"]
    assert set(data["instruction_vocab"]) == {"word_list", "word2idx_dict", "itos", "stoi", "num_vocab",
                                              "UNK_INDEX", "PAD_INDEX"}  # fmt: skip
    assert not gen.Layout(tiny_root).work_dir.exists()  # shards are removed once the dataset is complete
    assert not gen.Layout(tiny_root).staging_dir.exists()
    manifest = json.loads((ds / "manifest.json").read_text())
    assert manifest["params"] == TINY.to_dict() and manifest["version"] == gen.GENERATOR_VERSION


def test_habitat_loader_reads_every_split(tiny_root):
    seen_ids: set = set()
    scenes: dict[str, set] = {}
    for split in gen.SPLITS:
        dataset = _load_split(tiny_root, split)
        assert len(dataset.episodes) > 0
        assert dataset.instruction_vocab.UNK_INDEX == 1 and dataset.instruction_vocab.PAD_INDEX == 0
        for ep in dataset.episodes:
            assert os.path.isfile(ep.scene_id), ep.scene_id  # loader joined scenes_dir
            assert ep.episode_id not in seen_ids
            seen_ids.add(ep.episode_id)
            assert ep.instruction.instruction_text
            assert len(ep.instruction.instruction_tokens) == 200
        scenes[split] = {ep.scene_id for ep in dataset.episodes}
        by_traj: dict[int, int] = {}
        for ep in dataset.episodes:
            by_traj[ep.trajectory_id] = by_traj.get(ep.trajectory_id, 0) + 1
        assert set(by_traj.values()) == {3}
        if split == "test":
            assert all(ep.goals == [] and ep.reference_path == [] for ep in dataset.episodes)
    assert scenes["val_seen"] <= scenes["train"]
    assert not scenes["val_unseen"] & scenes["train"] and not scenes["test"] & scenes["train"]
    assert not scenes["val_unseen"] & scenes["test"]


def test_gt_files_are_consistent(tiny_root):
    ds = tiny_root / "datasets" / gen.DATASET_NAME
    for split in ("train", "val_seen", "val_unseen"):
        eps = read_json_gz(ds / split / f"{split}.json.gz")["episodes"]
        gt = read_json_gz(ds / split / f"{split}_gt.json.gz")
        assert set(gt) == {str(e["episode_id"]) for e in eps}
        for e in eps:
            g = gt[str(e["episode_id"])]
            assert g["actions"][-1] == Action.STOP and Action.STOP not in g["actions"][:-1]
            assert len(g["locations"]) == len(g["actions"]) <= 500
            assert g["forward_steps"] == g["actions"].count(Action.MOVE_FORWARD)
            assert np.allclose(g["locations"][0], e["start_position"])
            end = np.asarray(g["locations"][-1])
            assert np.linalg.norm(end - e["goals"][0]["position"]) < 0.5 < SUCCESS_DISTANCE_M
            steps = np.linalg.norm(np.diff(np.asarray(g["locations"]), axis=0), axis=1)
            assert (
                steps.max() <= 0.26
            )  # a forward step (0.25 m; a slide round a corner ends up to ~1 cm farther)
            assert e["info"]["geodesic_distance"] >= 3.0


def test_validator_passes_generated_splits(tiny_root):
    layout = gen.Layout(tiny_root)
    for split in gen.SPLITS:
        assert validate_dataset(layout.data_path_pattern(), str(layout.scenes_root), split) == []


def _copy_split(root: Path, tmp_path: Path, split: str = "val_seen") -> tuple[str, dict, Path]:
    layout = gen.Layout(root)
    data = read_json_gz(layout.dataset_dir / split / f"{split}.json.gz")
    pattern = str(tmp_path / "{split}" / "{split}.json.gz")
    (tmp_path / split).mkdir(parents=True, exist_ok=True)
    return pattern, data, tmp_path / split / f"{split}.json.gz"


def _write(path: Path, obj) -> None:
    with gzip.open(path, "wt") as f:
        json.dump(obj, f)


def test_validator_reports_file_and_episode(tiny_root, tmp_path):
    layout = gen.Layout(tiny_root)
    scenes = str(layout.scenes_root)
    pattern, data, path = _copy_split(tiny_root, tmp_path)
    eps = data["episodes"]
    e_far, e_scene, e_field = eps[0]["episode_id"], eps[1]["episode_id"], eps[2]["episode_id"]
    eps[0]["start_position"] = [1000.0, 0.0, 1000.0]
    eps[0]["reference_path"][0] = [1000.0, 0.0, 1000.0]
    eps[1]["scene_id"] = "cm2_embedded/nope/nope.glb"
    del eps[2]["reference_path"]
    _write(path, data)
    problems = validate_dataset(pattern, scenes, "val_seen", check_gt=False)
    text = [str(p) for p in problems]
    assert all(str(path) in t for t in text)
    assert any(f"episode {e_far}:" in t and "start_position" in t and "not navigable" in t for t in text)
    assert any(f"episode {e_scene}:" in t and "unknown scene 'cm2_embedded/nope/nope.glb'" in t for t in text)
    assert any(f"episode {e_field}:" in t and "missing field 'reference_path'" in t for t in text)
    # Malformed and missing files.
    path.write_bytes(gzip.compress(b'{"episodes": [{"episode_id": 1,'))
    [p] = validate_dataset(pattern, scenes, "val_seen")
    assert p.file == str(path) and "malformed JSON" in p.message
    assert "file not found" in validate_dataset(pattern, scenes, "nosuchsplit")[0].message
    # The CLI exits non-zero and prints the same problems.
    res = subprocess.run(
        [sys.executable, "-m", "habitat_extensions.embedded.datasets.validate", "--data-path", pattern,
         "--scenes-dir", scenes, "--split", "val_seen"],
        capture_output=True, text=True, cwd=REPO, timeout=120,
    )  # fmt: skip
    assert res.returncode == 1 and "malformed JSON" in res.stdout


def test_missing_scene_file_is_reported(tiny_root, tmp_path):
    layout = gen.Layout(tiny_root)
    scenes_copy = tmp_path / "scenes"
    shutil.copytree(layout.scenes_root, scenes_copy)
    data = read_json_gz(layout.dataset_dir / "val_seen" / "val_seen.json.gz")
    victim = dataset_scene_path(data["episodes"][0]["scene_id"], str(scenes_copy))
    os.remove(victim)
    problems = validate_dataset(layout.data_path_pattern(), str(scenes_copy), "val_seen")
    assert problems and all("not found" in p.message and victim in p.message for p in problems)
    assert {p.episode_id for p in problems} == {
        e["episode_id"] for e in data["episodes"] if e["scene_id"] == data["episodes"][0]["scene_id"]
    }


def test_resume_with_other_params_is_refused(tiny_root):
    other = gen.GenerationParams(scenes=3, episodes_per_scene=9, seed=8)
    with pytest.raises(gen.ManifestMismatchError, match=r"seed=7 \(now 8\)"):
        gen.generate(tiny_root, other, progress=False)
    # The same params again: already complete, nothing rebuilt; a lost scene file is rewritten byte for byte.
    train = tiny_root / "datasets" / gen.DATASET_NAME / "train" / "train.json.gz"
    before = train.stat().st_mtime_ns
    scene = gen.scene_name(1, TINY.seed)
    glb = gen.Layout(tiny_root).scenes_dir / scene / f"{scene}.glb"
    original = glb.read_bytes()
    glb.unlink()
    gen.generate(tiny_root, TINY, progress=False)
    assert train.stat().st_mtime_ns == before
    assert glb.read_bytes() == original


def test_second_dataset_under_the_same_out_leaves_the_first_scenes_alone(tiny_root):
    scenes_dir = gen.Layout(tiny_root).scenes_dir
    before = {p: p.read_bytes() for p in sorted(scenes_dir.rglob("*")) if p.is_file()}
    other = gen.GenerationParams(scenes=1, episodes_per_scene=3, seed=TINY.seed + 1)
    manifest = gen.generate(tiny_root, other, name="R2R_VLNCE_other_seed", progress=False)
    assert set(manifest["scene_splits"]) == {gen.scene_name(0, other.seed)}
    assert (scenes_dir / gen.scene_name(0, other.seed)).is_dir()
    for path, data in before.items():
        assert path.read_bytes() == data, path
    # The first dataset still validates against its (untouched) scenes.
    layout = gen.Layout(tiny_root)
    assert validate_dataset(layout.data_path_pattern(), str(layout.scenes_root), "val_seen") == []


def _cli(out: Path, extra: tuple[str, ...] = ()) -> list[str]:
    return generate_command(out, TINY.scenes, TINY.episodes_per_scene, "--seed", str(TINY.seed), *extra)


@pytest.mark.slow
def test_killed_run_leaves_no_partial_split_and_resumes_identically(tiny_root, tmp_path):
    out = tmp_path / "killed"
    layout = gen.Layout(out)
    env = {**os.environ, "CM2_GENERATE_SCENE_DELAY_S": "3"}  # the kill lands between shards
    proc = subprocess.Popen(
        _cli(out), cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.time() + 300
    while time.time() < deadline and not list((layout.work_dir / "shards").glob("*.json.gz")):
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    shards = list((layout.work_dir / "shards").glob("*.json.gz"))
    assert 1 <= len(shards) < TINY.scenes, "kill came too late to test a resume"
    assert not layout.dataset_dir.exists()  # no split file, partial or complete
    res = subprocess.run(_cli(out), cwd=REPO, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    ref = gen.Layout(tiny_root).dataset_dir
    for f in sorted(ref.rglob("*.json.gz")):
        rel = f.relative_to(ref)
        assert (layout.dataset_dir / rel).read_bytes() == f.read_bytes(), rel
    # A second worker count gives the same bytes too (seeds are per scene, not per process).
    out2 = tmp_path / "two_workers"
    res = subprocess.run(
        _cli(out2, ("--workers", "2")), cwd=REPO, capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 0, res.stderr
    for f in sorted(ref.rglob("*.json.gz")):
        rel = f.relative_to(ref)
        assert (gen.Layout(out2).dataset_dir / rel).read_bytes() == f.read_bytes(), rel


def test_validator_on_a_real_format_split(tmp_path):
    """An MP3D-style split (VLN-CE's scene ids, with and without the data/scene_datasets/ prefix)."""
    scenes = tmp_path / "scene_datasets"
    (scenes / "mp3d" / "17DRP5sb8fy").mkdir(parents=True)
    (scenes / "mp3d" / "17DRP5sb8fy" / "17DRP5sb8fy.glb").write_bytes(b"glTF")
    base = {"trajectory_id": 4, "start_position": [0.0, 0.1, 0.0], "start_rotation": [0.0, 0.7071, 0.0, 0.7071],
            "info": {"geodesic_distance": 9.0}, "goals": [{"position": [3.0, 0.1, 4.0], "radius": 3.0}],
            "reference_path": [[0.0, 0.1, 0.0], [3.0, 0.1, 4.0]],
            "instruction": {"instruction_text": "Walk to the sofa.", "instruction_tokens": [2, 3, 0]}}  # fmt: skip
    episodes = [
        {**base, "episode_id": 1, "scene_id": "mp3d/17DRP5sb8fy/17DRP5sb8fy.glb"},
        {**base, "episode_id": 2, "scene_id": "data/scene_datasets/mp3d/17DRP5sb8fy/17DRP5sb8fy.glb"},
        {**base, "episode_id": 3, "scene_id": "mp3d/2azQ1b91cZZ/2azQ1b91cZZ.glb"},
        {
            **base,
            "episode_id": 4,
            "scene_id": "mp3d/17DRP5sb8fy/17DRP5sb8fy.glb",
            "start_rotation": [0, 0, 0, 2],
        },
    ]
    vocab = {"word_list": ["<pad>", "<unk>", "walk", "to"]}
    (tmp_path / "val_seen").mkdir()
    _write(tmp_path / "val_seen" / "val_seen.json.gz", {"episodes": episodes, "instruction_vocab": vocab})
    problems = validate_dataset(str(tmp_path / "{split}" / "{split}.json.gz"), str(scenes), "val_seen")
    assert [(p.episode_id, p.message.split(":")[0]) for p in problems] == [
        (3, "unknown scene 'mp3d/2azQ1b91cZZ/2azQ1b91cZZ.glb'"),
        (4, "start_rotation [0, 0, 0, 2] is not a unit quaternion"),
    ]


def test_checked_loader_matches_stock_and_names_bad_episodes(tiny_root, tmp_path):
    from habitat.config.default_structured_configs import DatasetConfig
    from omegaconf import OmegaConf

    from habitat_extensions.io import DatasetError
    from habitat_extensions.task.dataset import CheckedVLNDatasetV1

    layout = gen.Layout(tiny_root)

    def cfg(pattern: str):
        return OmegaConf.structured(
            DatasetConfig(
                type="CM2R2RVLN-v1", split="val_seen", data_path=pattern, scenes_dir=str(layout.scenes_root)
            )
        )

    checked = CheckedVLNDatasetV1(cfg(layout.data_path_pattern()))
    stock = _load_split(tiny_root, "val_seen")
    assert [e.episode_id for e in checked.episodes] == [e.episode_id for e in stock.episodes]
    assert [e.scene_id for e in checked.episodes] == [e.scene_id for e in stock.episodes]
    pattern, data, path = _copy_split(tiny_root, tmp_path)
    bad_id = data["episodes"][1]["episode_id"]
    data["episodes"][1]["start_position"] = [500.0, 0.0, 500.0]
    _write(path, data)
    with pytest.raises(DatasetError, match=rf"episode {bad_id}: start_position .* is not navigable") as info:
        CheckedVLNDatasetV1(cfg(pattern))
    assert info.value.file == str(path) and info.value.episode_id == bad_id
    path.write_bytes(b"not gzip")
    with pytest.raises(DatasetError, match=r"unreadable or truncated gzip"):
        CheckedVLNDatasetV1(cfg(pattern))


def test_extra_train_houses_leave_the_evaluation_splits_unchanged(tiny_root, tmp_path):
    """More train-only houses (the large budget's world): train grows, every other split file is the same."""
    params = dataclasses.replace(TINY, extra_train_scenes=2)
    manifest = gen.generate(tmp_path, params, workers=1, progress=False)
    base = read_json_gz(gen.Layout(tiny_root).dataset_dir / "manifest.json")
    assert manifest["params"]["extra_train_scenes"] == 2 and "extra_train_scenes" not in base["params"]
    roles = manifest["scene_splits"]
    assert [roles[gen.scene_name(i, TINY.seed)] for i in (3, 4)] == [gen.EXTRA_TRAIN_ROLE] * 2
    assert {s: r for s, r in roles.items() if r != gen.EXTRA_TRAIN_ROLE} == base["scene_splits"]
    for split in ("val_seen", "val_unseen", "test"):
        for path in sorted((gen.Layout(tiny_root).dataset_dir / split).iterdir()):
            assert read_json_gz(path) == read_json_gz(gen.Layout(tmp_path).dataset_dir / split / path.name), (
                path
            )
    train_base = read_json_gz(gen.Layout(tiny_root).dataset_dir / "train" / "train.json.gz")["episodes"]
    train = read_json_gz(gen.Layout(tmp_path).dataset_dir / "train" / "train.json.gz")["episodes"]
    assert train[: len(train_base)] == train_base
    extra = train[len(train_base) :]
    assert len(extra) == 2 * TINY.episodes_per_scene
    assert {e["scene_id"] for e in extra} == {gen.scene_id_for(gen.scene_name(i, TINY.seed)) for i in (3, 4)}
    last_id = max(
        e["episode_id"] for s in ("val_seen", "val_unseen", "test") for e in _episodes(tiny_root, s)
    )
    assert min(e["episode_id"] for e in extra) == last_id + 1  # numbered after every base episode
    assert manifest["statistics"]["episodes"]["train"] == len(train)
    assert set(manifest["statistics"]["scenes"]["train"]) >= {gen.scene_name(i, TINY.seed) for i in (3, 4)}


def _episodes(root: Path, split: str) -> list[dict]:
    return read_json_gz(gen.Layout(root).dataset_dir / split / f"{split}.json.gz")["episodes"]
