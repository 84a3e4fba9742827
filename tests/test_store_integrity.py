"""Sample stores: damage is found at open or read (a StoreError naming the store, never a bus error or a silent
wrong sample), and a store is reused only with the settings it was collected with."""

from __future__ import annotations

import hashlib
import random
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from tiny_config import TINY_MODEL

from cm2_habitat.data.dataset import CM2SampleDataset
from cm2_habitat.data.store import SampleStore, StoreError
from cm2_habitat.data.store_settings import (
    check_store_for_collection,
    check_store_for_training,
    store_settings,
)
from cm2_habitat.data.synthetic import write_synthetic_store
from cm2_habitat.registration import compose_config
from habitat_extensions.conventions import MapGeometry

READER = """
import hashlib, sys
from cm2_habitat.data.store import SampleStore, StoreError
try:
    store = SampleStore(sys.argv[1], readonly=True)
    digest = hashlib.sha256()
    for key, t in store.index():
        for name, array in sorted(store.get_sample(key, t).items()):
            digest.update(name.encode() + array.tobytes())
    for key in sorted(store.completed()):
        for name, array in sorted(store.get_episode(key).items()):
            digest.update(name.encode() + array.tobytes())
    print("ok", digest.hexdigest())
except StoreError as err:
    print("store-error", err)
"""


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("stores") / "pristine"
    write_synthetic_store(str(path), episodes=4, steps=6, map_size=64)
    return path


def _read(path: Path) -> tuple[int, str]:
    proc = subprocess.run(
        [sys.executable, "-c", READER, str(path)], capture_output=True, text=True, timeout=120
    )
    return proc.returncode, proc.stdout.strip() + proc.stderr[-500:]


def test_a_truncated_store_is_refused_at_open(pristine: Path, tmp_path: Path) -> None:
    damaged = tmp_path / "damaged"
    shutil.copytree(pristine, damaged)
    data = damaged / "data.mdb"
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    with pytest.raises(StoreError, match=r"damaged: data\.mdb has \d+ bytes, but its pages reach \d+ bytes"):
        SampleStore(damaged, readonly=True)
    with pytest.raises(StoreError, match=str(damaged)):
        CM2SampleDataset(str(damaged), MapGeometry(size=64))


def test_fuzzed_stores_fail_clearly_or_read_correctly(pristine: Path, tmp_path: Path) -> None:
    """Random truncations and byte flips of data.mdb, each read in a fresh process: a StoreError naming the
    store, or every sample exactly as stored; never a crash, another exception or other contents."""
    rc, reference = _read(pristine)
    assert rc == 0 and reference.startswith("ok ")
    rng = random.Random(0)
    blob = (pristine / "data.mdb").read_bytes()
    outcomes = {"error": 0, "same": 0}
    for trial in range(16):
        fuzzed = tmp_path / f"t{trial}"
        shutil.copytree(pristine, fuzzed)
        data = bytearray(blob)
        if trial % 2:
            data = data[: rng.randrange(1, len(data))]
        else:
            for _ in range(rng.randint(1, 4)):
                data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        (fuzzed / "data.mdb").write_bytes(bytes(data))
        rc, out = _read(fuzzed)
        assert rc == 0, f"trial {trial}: the reader crashed ({rc}): {out}"
        if out.startswith("store-error"):
            assert out.startswith(f"store-error sample store {fuzzed} "), out
            outcomes["error"] += 1
        else:
            assert out == reference, f"trial {trial}: a damaged store read as other contents"
            outcomes["same"] += 1
        shutil.rmtree(fuzzed)
    assert outcomes["error"] >= 8  # every truncation at least


def _config(tmp_path: Path, *overrides: str):
    return compose_config(
        "cm2",
        [
            *TINY_MODEL,
            f"cm2.data.store_path={tmp_path / 'store'}",
            "cm2.segmenter.use_gt_semantics=True",
            *overrides,
        ],
    )


def test_collection_never_appends_with_other_settings(tmp_path: Path) -> None:
    recorded = store_settings(_config(tmp_path))
    assert recorded["semantics"] == "ground truth, projected_semantics" and recorded["geometry"]["size"] == 64
    assert check_store_for_collection(recorded, _config(tmp_path), "store") == recorded
    with pytest.raises(
        StoreError, match=r"store was collected with other settings.*every_n_steps: store 1, config 4"
    ):
        check_store_for_collection(recorded, _config(tmp_path, "cm2.data.every_n_steps=4"), "store")
    segmenter = _config(tmp_path, "cm2.segmenter.use_gt_semantics=False")
    with pytest.raises(
        StoreError, match=r"semantics: store 'ground truth, projected_semantics', config \{'segmenter_sha256'"
    ):
        check_store_for_collection(recorded, segmenter, "store")
    # A store from before the episode pick was recorded took the first ids: it never grows by a spread pick.
    older = {k: v for k, v in recorded.items() if k != "spread_over_scenes"}
    assert check_store_for_collection(older, _config(tmp_path), "store") == recorded
    with pytest.raises(StoreError, match=r"spread_over_scenes: store False, config True"):
        check_store_for_collection(older, _config(tmp_path, "cm2.data.spread_over_scenes=True"), "store")


def test_training_refuses_a_store_of_other_semantics_or_variant(tmp_path: Path) -> None:
    path = tmp_path / "store"
    write_synthetic_store(str(path), episodes=2, steps=2, map_size=64)
    segmenter_file = tmp_path / "segmenter.pth"
    segmenter_file.write_bytes(b"weights")
    with_segmenter = _config(
        tmp_path, "cm2.segmenter.use_gt_semantics=False", f"cm2.segmenter.checkpoint={segmenter_file}"
    )
    with SampleStore(path) as store:
        store.write_meta({**store.meta(), "settings": store_settings(with_segmenter)})
    check_store_for_training(with_segmenter, str(path))
    with pytest.raises(
        StoreError, match=r"semantics: store \{'segmenter_sha256': '" + hashlib.sha256(b"weights").hexdigest()
    ):
        check_store_for_training(_config(tmp_path), str(path))  # use_gt_semantics=True
    gt_path = tmp_path / "gt_store"  # (a store opened read-only stays open in this process: use another)
    write_synthetic_store(str(gt_path), episodes=2, steps=2, map_size=64)
    with SampleStore(gt_path) as store:
        store.write_meta(
            {**store.meta(), "settings": store_settings(_config(tmp_path, "cm2.model.variant=cm2_gt"))}
        )
    check_store_for_training(_config(tmp_path, "cm2.model.variant=cm2_gt"), str(gt_path))
    with pytest.raises(StoreError, match=r"variant: store 'cm2_gt', config 'cm2'"):
        check_store_for_training(_config(tmp_path), str(gt_path))


def test_a_cm2_store_of_aliased_ground_truth_chi_hat_is_refused(tmp_path: Path) -> None:
    """CM2 stores with chi_hat from projected_semantics, collected before the mapper copied it out of batch_obs's
    reused buffers, recorded "ground truth": their chi_hat samples are wrong, so neither a collection nor a
    training reuses them. CM2-GT stores (no chi_hat) keep "ground truth"."""
    old = {**store_settings(_config(tmp_path)), "semantics": "ground truth"}
    with pytest.raises(
        StoreError, match=r"semantics: store 'ground truth', config 'ground truth, projected_se"
    ):
        check_store_for_collection(old, _config(tmp_path), "store")
    path = tmp_path / "store"
    write_synthetic_store(str(path), episodes=2, steps=2, map_size=64)
    with SampleStore(path) as store:
        store.write_meta({**store.meta(), "settings": old})
    with pytest.raises(
        StoreError, match=r"semantics: store 'ground truth', config 'ground truth, projected_se"
    ):
        check_store_for_training(_config(tmp_path), str(path))
    assert store_settings(_config(tmp_path, "cm2.model.variant=cm2_gt"))["semantics"] == "ground truth"
