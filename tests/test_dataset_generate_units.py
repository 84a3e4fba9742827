"""Pure parts of the dataset generator: node choice, split assignment, atomic files, manifests, errors."""

from __future__ import annotations

import gzip
import json

import numpy as np
import pytest

from habitat_extensions.embedded.datasets import generate as gen
from habitat_extensions.io import DatasetError, read_json_gz, write_json_gz


def test_reference_nodes_keep_corners_and_ends():
    # An L-shaped path with a 90-degree corner at (0, 0, -4) and a 5-degree kink at (0, 0, -2).
    path = [[0, 0, 0], [0, 0, -2], [0.17, 0, -4], [4, 0, -4]]
    for n in (4, 5, 6, 7):
        nodes = gen.choose_reference_nodes(path, n)
        assert len(nodes) == n
        np.testing.assert_allclose(nodes[0], path[0])
        np.testing.assert_allclose(nodes[-1], path[-1])
        assert any(np.allclose(p, path[2]) for p in nodes)  # the real corner is always a node
    # Too many corners: the gentlest one goes first.
    zig = [[0, 0, 0], [0, 0, -2], [0.05, 0, -4], [2, 0, -4], [2, 0, -6], [4, 0, -6], [4, 0, -8]]
    nodes = gen.choose_reference_nodes(zig, 4)
    assert len(nodes) == 4
    assert not any(np.allclose(p, zig[1]) for p in nodes)
    # Arc length along the nodes never exceeds the path's (nodes lie on it, in order).
    pts = np.asarray(zig, dtype=float)
    total = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    node_len = np.linalg.norm(np.diff(np.asarray(nodes), axis=0), axis=1).sum()
    assert node_len <= total + 1e-9


def test_node_count_follows_length():
    rng = np.random.default_rng(0)
    p = gen.GenerationParams()
    short = [gen.n_nodes_for(5.0, rng, p) for _ in range(50)]
    long = [gen.n_nodes_for(15.0, rng, p) for _ in range(50)]
    assert min(short) >= 4 and max(long) <= 7
    assert np.mean(long) > np.mean(short) + 1.5


def test_scene_splits_are_disjoint_and_deterministic():
    p = gen.GenerationParams(scenes=30, seed=3)
    roles = gen.assign_scene_splits(p)
    assert roles == gen.assign_scene_splits(p)
    counts = {r: sum(1 for v in roles.values() if v == r) for r in ("train", "val_unseen", "test")}
    assert counts == {"train": 22, "val_unseen": 4, "test": 4}
    assert gen.assign_scene_splits(gen.GenerationParams(scenes=30, seed=4)) != roles
    tiny = gen.assign_scene_splits(gen.GenerationParams(scenes=3))
    assert sorted(tiny.values()) == ["test", "train", "val_unseen"]
    assert gen.trajectories_per_split(gen.GenerationParams(episodes_per_scene=90), "train") == {
        "train": 30,
        "val_seen": 3,
    }
    assert gen.scene_id_for("cm2e_s0_0001") == "cm2_embedded/cm2e_s0_0001/cm2e_s0_0001.glb"
    # Scene names carry the seed: datasets of two seeds under one --out never share a house.
    assert set(tiny).isdisjoint(gen.assign_scene_splits(gen.GenerationParams(scenes=3, seed=1)))
    assert gen.scene_name(12, 7) == "cm2e_s7_0012" and gen.scene_index("cm2e_s7_0012") == 12
    assert gen.scene_index("cm2e_0003") == 3  # generator 1.0's seedless names still restore


def test_goal_radius_is_the_success_distance():
    from habitat_extensions.conventions import SUCCESS_DISTANCE_M

    assert gen.GOAL_RADIUS_M == SUCCESS_DISTANCE_M


def test_scene_files_of_another_house_are_never_overwritten(tmp_path):
    from habitat_extensions.embedded.datasets import _world

    params = gen.GenerationParams(scenes=1, seed=0, min_rooms=4, max_rooms=5)
    scene = gen.scene_name(0, params.seed)
    glb = _world.write_scene_files(_world.make_house(params, 0, scene), tmp_path)
    before = glb.with_suffix(".json").read_bytes()
    _world.write_scene_files(_world.make_house(params, 0, scene), tmp_path)  # the same house: fine
    other = gen.GenerationParams(scenes=1, seed=0, min_rooms=6, max_rooms=8)
    with pytest.raises(DatasetError, match=rf"{scene}\.json: a scene of this name exists with a different"):
        _world.write_scene_files(_world.make_house(other, 0, scene), tmp_path)
    assert glb.with_suffix(".json").read_bytes() == before


def test_json_gz_is_atomic_and_byte_reproducible(tmp_path):
    obj = {"episodes": [{"episode_id": 1, "x": [0.1, 0.2]}]}
    a = write_json_gz(tmp_path / "a" / "f.json.gz", obj)
    b = write_json_gz(tmp_path / "b" / "f.json.gz", obj)
    assert a.read_bytes() == b.read_bytes()
    assert read_json_gz(a) == obj
    assert [p.name for p in a.parent.iterdir()] == ["f.json.gz"]  # no temp file left behind


def test_read_errors_name_the_file(tmp_path):
    with pytest.raises(DatasetError, match=r"missing\.json\.gz: file not found"):
        read_json_gz(tmp_path / "missing.json.gz")
    bad = tmp_path / "bad.json.gz"
    with gzip.open(bad, "wt") as f:
        f.write('{"episodes": [')
    with pytest.raises(DatasetError, match=r"bad\.json\.gz: malformed JSON"):
        read_json_gz(bad)
    trunc = tmp_path / "trunc.json.gz"
    trunc.write_bytes(gzip.compress(json.dumps({"a": list(range(1000))}).encode())[:40])
    with pytest.raises(DatasetError, match=r"trunc\.json\.gz: unreadable or truncated"):
        read_json_gz(trunc)


def test_manifest_mismatch_refuses_clearly(tmp_path):
    core = gen._manifest_core(gen.GenerationParams(scenes=3, seed=1), gen.DATASET_NAME)
    (tmp_path / "manifest.json").write_text(json.dumps(core))
    assert gen._check_manifest(tmp_path / "manifest.json", core)
    other = gen._manifest_core(gen.GenerationParams(scenes=4, seed=1), gen.DATASET_NAME)
    with pytest.raises(gen.ManifestMismatchError, match=r"scenes=3 \(now 4\)"):
        gen._check_manifest(tmp_path / "manifest.json", other)
    assert not gen._check_manifest(tmp_path / "absent.json", core)


def _fake_shard(index: int, role: str, n: int) -> dict:
    split = {"train": "train"}.get(role, role)
    trajs = []
    for k in range(n):
        s = "val_seen" if role == "train" and k == n - 1 else split
        trajs.append(
            {
                "split": s,
                "start_position": [0.0, 0.0, float(k)],
                "start_rotation": [0.0, 0.0, 0.0, 1.0],
                "geodesic_distance": 6.0 + k,
                "goal": [1.0, 0.0, float(k)],
                "reference_path": [[0.0, 0.0, float(k)], [0.5, 0.0, float(k)], [1.0, 0.0, float(k)]] * 2,
                "instructions": [f"Walk into the kitchen {w}." for w in ("now", "slowly", "quickly")],
                "locations": [[0.0, 0.0, float(k)], [0.25, 0.0, float(k)]],
                "actions": [1, 0],
            }
        )
    return {
        "scene": gen.scene_name(index, 0),
        "index": index,
        "role": role,
        "trajectories": trajs,
        "stats": {},
    }


def test_assemble_ids_unique_and_test_withheld():
    shards = [_fake_shard(2, "test", 2), _fake_shard(0, "train", 3), _fake_shard(1, "val_unseen", 2)]
    out = gen.assemble(shards)
    ids = []
    for split in gen.SPLITS:
        eps = out.files[f"{split}/{split}.json.gz"]["episodes"]
        ids += [e["episode_id"] for e in eps]
        assert all(len(e["instruction"]["instruction_tokens"]) == 200 for e in eps)
    assert len(ids) == len(set(ids)) == 21
    assert out.stats["episodes"] == {"train": 6, "val_seen": 3, "val_unseen": 6, "test": 6}
    test_eps = out.files["test/test.json.gz"]["episodes"]
    assert all(e["goals"] == [] and e["reference_path"] == [] for e in test_eps)
    withheld = out.files["test/test_withheld.json.gz"]
    assert set(withheld) == {str(e["episode_id"]) for e in test_eps}
    assert withheld[str(test_eps[0]["episode_id"])]["goals"][0]["radius"] == 3.0
    gt = out.files["train/train_gt.json.gz"]
    assert gt["1"] == {
        "locations": [[0.0, 0.0, 0.0], [0.25, 0.0, 0.0]],
        "actions": [1, 0],
        "forward_steps": 1,
    }
    # Train words are in the vocabulary; "slowly" etc. come from train too, so no <unk> in val_unseen.
    vocab = out.files["train/train.json.gz"]["instruction_vocab"]
    assert vocab == out.files["val_unseen/val_unseen.json.gz"]["instruction_vocab"]
    assert (
        1
        not in out.files["val_unseen/val_unseen.json.gz"]["episodes"][0]["instruction"]["instruction_tokens"]
    )
    # Three instructions per path share one trajectory id.
    tids = [e["trajectory_id"] for e in out.files["train/train.json.gz"]["episodes"]]
    assert tids == [1, 1, 1, 2, 2, 2]
