"""The LMDB sample store, the training dataset and the resumable, rank-aware batch order."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal

import numpy as np
import pytest
import torch

from cm2_habitat.data.dataset import CM2SampleDataset, ResumableBatchSampler, collate
from cm2_habitat.data.store import SampleStore, pack_arrays, unpack_arrays
from cm2_habitat.data.synthetic import write_synthetic_store
from cm2_habitat.models.inputs import class_ids, dense_occupancy, dense_semantic_projection
from cm2_habitat.observations import model_inputs
from habitat_extensions.conventions import MapGeometry


def test_pack_roundtrip_and_compression() -> None:
    rng = np.random.default_rng(0)
    arrays = {
        "map": np.zeros((192, 192), dtype=np.uint8),
        "occ": (rng.random((3, 8, 8)) * 255).astype(np.uint8),
        "wp": rng.random((10, 4)).astype(np.float32),
        "scalar": np.array(3, dtype=np.int64),
    }
    arrays["map"][50:60, 10:90] = 5
    blob = pack_arrays(arrays)
    out = unpack_arrays(blob)
    assert set(out) == set(arrays)
    for k in arrays:
        assert out[k].dtype == arrays[k].dtype and np.array_equal(out[k], arrays[k])
    assert len(blob) < 192 * 192 / 20  # a mostly-void map compresses > 20x


def test_episodes_are_atomic_and_resumable(tmp_path) -> None:
    path = tmp_path / "store"
    with SampleStore(path, map_size_gb=0.0002) as store:  # 200 KB: forces the map to grow
        sample = {"x": np.random.default_rng(0).integers(0, 255, (64, 64)).astype(np.uint8)}
        store.write_episodes([("a", {"ids": np.arange(3)}, [sample] * 30, {"success": 1.0})])
        with pytest.raises(ValueError):  # a bad key aborts the whole chunk: nothing of it is written
            store.write_episodes([("b", {}, [sample], {}), ("c/d", {}, [sample], {})])
        assert set(store.completed()) == {"a"}
        assert store.completed()["a"]["num_samples"] == 30
        assert len(store) == 30 and store.index()[:2] == [("a", 0), ("a", 1)]
        assert np.array_equal(store.get_sample("a", 7)["x"], sample["x"])
        assert np.array_equal(store.get_episode("a")["ids"], np.arange(3))
        assert 0 < store.bytes_per_sample() < 64 * 64 + 200


def _write_forever(path: str) -> None:
    store = SampleStore(path)
    sample = {"x": np.zeros((32, 32), dtype=np.uint8)}
    for i in range(10_000):
        store.write_episodes([(f"e{i:05d}", {}, [sample] * 20, {})])


def test_kill_mid_collection_leaves_only_complete_episodes(tmp_path) -> None:
    path = str(tmp_path / "store")
    proc = mp.get_context("spawn").Process(target=_write_forever, args=(path,))
    proc.start()
    while (
        not os.path.exists(os.path.join(path, "data.mdb"))
        or os.path.getsize(os.path.join(path, "data.mdb")) < 200_000
    ):
        proc.join(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.join()
    with SampleStore(path, readonly=True) as store:
        done = store.completed()
        assert len(done) > 0
        for key, record in done.items():  # every completion record has all of its samples
            assert record["num_samples"] == 20
            store.get_sample(key, 19)


def test_dataset_tensors(tmp_path) -> None:
    path = str(tmp_path / "store")
    write_synthetic_store(path, episodes=2, steps=3, map_size=64)
    geometry = MapGeometry(size=64)
    ds = CM2SampleDataset(path, geometry)
    assert len(ds) == 6
    item = ds[0]
    # Compact: uint8 maps and targets, widened on the device by the model (cm2_habitat.models.inputs).
    assert item["occupancy_input"].shape == (3, 64, 64) and item["occupancy_input"].dtype == torch.uint8
    occupancy = dense_occupancy(item["occupancy_input"])
    assert occupancy.max() <= 1.0 and torch.allclose(occupancy.sum(0), torch.ones(64, 64), atol=1e-2)
    assert item["semantic_projection"].shape == (64, 64) and item["semantic_projection"].dtype == torch.uint8
    chi_hat = dense_semantic_projection(item["semantic_projection"], occupancy.dim())
    assert chi_hat.shape == (27, 64, 64) and torch.equal(chi_hat.sum(0), torch.ones(64, 64))
    assert torch.equal(chi_hat.argmax(0), item["semantic_projection"].long())
    for target in ("occupancy_target", "semantic_target"):
        assert item[target].shape == (64, 64) and item[target].dtype == torch.uint8
    assert item["waypoint_heatmaps"].shape == (10, 8, 8) and item["start_heatmap"].shape == (1, 8, 8)
    # The start heatmap of the first step (relative pose 0) peaks at the centre cells.
    peak = divmod(int(item["start_heatmap"][0].argmax()), 8)
    assert peak in {(3, 3), (3, 4), (4, 3), (4, 4)}
    batch = collate([ds[0], ds[5]])
    assert batch["instruction_ids"].shape[0] == 2
    assert batch["instruction_ids"].shape == batch["instruction_mask"].shape
    assert int(batch["instruction_mask"][0].sum()) == int(ds[0]["instruction_mask"].sum())
    gt = CM2SampleDataset(path, geometry, variant="cm2_gt")[0]
    assert "semantic_map_gt" in gt and "occupancy_input" not in gt


def test_batch_order_resumes_and_splits_ranks() -> None:
    full = ResumableBatchSampler(10, 3, seed=7)
    it = iter(full)
    first = [next(it) for _ in range(5)]  # crosses an epoch boundary (10 samples, batches of 3)
    resumed = iter(ResumableBatchSampler(10, 3, seed=7, start_sample=6))
    assert [next(resumed) for _ in range(3)] == first[2:]
    epoch0 = sorted(i for b in first[:3] for i in b)[:9]
    assert len(set(full.order(0))) == 10 and sorted(full.order(0)) == list(range(10)) and epoch0
    r0 = ResumableBatchSampler(11, 2, seed=1, rank=0, world_size=2)
    r1 = ResumableBatchSampler(11, 2, seed=1, rank=1, world_size=2)
    assert len(r0.order(0)) == len(r1.order(0)) == 5
    assert not set(r0.order(0)) & set(r1.order(0))
    assert r0.order(0) != r0.order(1)  # a new permutation every epoch


@pytest.mark.parametrize("variant", ["cm2", "cm2_gt"])
def test_training_inputs_are_the_policys_transform_of_the_stored_maps(tmp_path, variant: str) -> None:
    """The dataset and the policy share one transform: a batch of stored maps through model_inputs (the
    policy's call, batched, on the device tensors) equals the dataset's per-sample inputs, bit for bit."""
    path = tmp_path / "store"
    write_synthetic_store(str(path), episodes=2, steps=3, map_size=64, seed=3)
    geometry = MapGeometry(size=64)
    dataset = CM2SampleDataset(str(path), geometry, variant)
    with SampleStore(path, readonly=True) as store:
        samples = [store.get_sample(k, t) for k, t in store.index()]
    maps = {
        "occupancy_input": torch.from_numpy(np.stack([s["occupancy_input"] for s in samples])),
        "semantic_projection": torch.from_numpy(np.stack([s["semantic_projection"] for s in samples])),
        "gt_semantic": torch.from_numpy(np.stack([s["gt_semantic"] for s in samples])),
    }
    pose = torch.from_numpy(np.stack([s["relative_pose"] for s in samples]))
    served = model_inputs(maps, pose, geometry, variant)
    trained = collate([dataset[i] for i in range(len(dataset))])
    if variant == "cm2":
        widened = {"occupancy_input": dense_occupancy(trained["occupancy_input"])}
        widened["semantic_projection"] = dense_semantic_projection(trained["semantic_projection"], 4)
    else:
        widened = {"semantic_map_gt": class_ids(trained["semantic_map_gt"])}
    widened["start_heatmap"] = trained["start_heatmap"]
    assert set(widened) | {"start_heatmap"} == set(served)
    for key, value in widened.items():
        assert torch.equal(served[key], value), key
    # The batch travels compact: the CM2 maps at a 20th of their float bytes.
    compact = sum(trained[k].nbytes for k in widened if k != "start_heatmap")
    dense = sum(served[k].nbytes for k in widened if k != "start_heatmap")
    assert dense >= {"cm2": 20, "cm2_gt": 8}[variant] * compact
    assert served["start_heatmap"].shape == (6, 1, 8, 8) and served["start_heatmap"].amax() > 0.5
    with pytest.raises(KeyError, match="gt_semantic_map"):
        model_inputs({**maps, "gt_semantic": None}, pose, geometry, "cm2_gt")
