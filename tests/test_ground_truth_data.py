"""CM2-GT samples made from the ground truth (cm2.data.source=ground_truth) equal the collected ones bit for bit:
same episodes, steps, poses (the simulator's own motion, replayed without cameras), maps, waypoints, tokens;
training on either source gives the same losses, with or without DataLoader workers."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import generate_world
from tiny_config import TINY_MODEL

from cm2_habitat.configs import check_sensor_geometry
from cm2_habitat.data import ground_truth
from cm2_habitat.data.collect import collect_training_data
from cm2_habitat.data.dataset import CM2SampleDataset
from cm2_habitat.data.ground_truth import (
    GroundTruthSampleDataset,
    ReplayedPoses,
    cached_reference_poses,
    last_step,
    replay_cache_key,
    replay_reference_poses,
)
from cm2_habitat.data.store import SampleStore
from cm2_habitat.episodes import data_episodes
from cm2_habitat.registration import compose_config, register_all
from cm2_habitat.trainer import CM2Trainer
from habitat_extensions.conventions import Action

register_all()

CAMERAS = [
    f"habitat.simulator.agents.main_agent.sim_sensors.{n}_sensor.{d}=64"
    for n in ("rgb", "depth", "semantic")
    for d in ("width", "height")
]


def gt_config(work: Path, *overrides: str, store: Path | None = None):
    return compose_config(
        "cm2_gt",
        [
            *TINY_MODEL,
            *CAMERAS,
            "cm2.data.every_n_steps=2",
            f"cm2.data.store_path={store or work / 'store'}",
            "habitat_baselines.num_environments=2",
            f"habitat_baselines.checkpoint_folder={work / 'ckpt'}",
            f"habitat_baselines.tensorboard_dir={work / 'tb'}",
            "cm2.train.batch_size=2",
            "cm2.train.image_interval=0",
            *overrides,
        ],
    )


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A generated dataset (2 houses, 4 episodes each) and the cm2_gt store collected from its train split."""
    work = tmp_path_factory.mktemp("gt_data")
    generate_world(work / "data", scenes=2, episodes_per_scene=4, timeout=600)
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(work)
        collect_training_data(gt_config(work))
    return work


@pytest.fixture
def in_work(work: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.chdir(work)
    return work


def test_last_step_follows_the_collectors_rules() -> None:
    fwd, stop = int(Action.MOVE_FORWARD), int(Action.STOP)
    assert last_step([fwd, fwd, stop], max_steps=500, max_episode_steps=500) == 2  # observed at its STOP
    assert last_step([fwd, fwd], max_steps=500, max_episode_steps=500) == 2  # STOP past the end
    assert last_step([fwd] * 10 + [stop], max_steps=4, max_episode_steps=500) == 3  # driver's limit
    assert last_step([fwd] * 10 + [stop], max_steps=500, max_episode_steps=5) == 4  # habitat's limit


def test_synthesised_samples_equal_the_collected_ones_bitwise(in_work: Path) -> None:
    config = gt_config(in_work)
    geometry = check_sensor_geometry(config)
    synth = GroundTruthSampleDataset(config, geometry)
    store = SampleStore(str(in_work / "store"), readonly=True)
    try:
        assert synth.index == store.index() and len(synth) > 50
        for i, (key, t) in enumerate(synth.index):
            collected, made = store.get_sample(key, t), synth.sample(i)
            assert sorted(collected) == sorted(made), key
            for name in collected:
                assert made[name].dtype == collected[name].dtype, (key, t, name)
                assert np.array_equal(made[name], collected[name]), (key, t, name)
        for key in {k for k, _ in synth.index}:
            episode = store.get_episode(key)
            for name, value in synth.poses.episodes[key].items():
                assert value.dtype == episode[name].dtype and np.array_equal(value, episode[name])
    finally:
        store.close()
    # The model's tensors, through the one transform: equal too.
    stored = CM2SampleDataset(str(in_work / "store"), geometry, "cm2_gt")
    for i in (0, len(synth) // 2, len(synth) - 1):
        a, b = stored[i], synth[i]
        assert all(torch.equal(a[k], b[k]) for k in a)
    # Real maps, real motion: the houses are seen, waypoints move, and the replay slid along obstacles.
    assert synth.poses.collisions > 0
    assert synth.sample(0)["gt_semantic"].any() and len({tuple(p) for p in synth.poses.relative_pose}) > 10


def test_training_on_either_source_gives_the_same_losses(in_work: Path) -> None:
    runs = {
        "store": ["cm2.data.source=store"],
        "ground_truth": ["cm2.data.source=auto"],  # auto is ground_truth for cm2_gt
        "ground_truth_workers": ["cm2.data.source=ground_truth", "cm2.train.num_workers=2"],
    }
    losses = {}
    for name, overrides in runs.items():
        out = in_work / name
        CM2Trainer(
            gt_config(
                out, "cm2.stage=train", "habitat_baselines.num_updates=3", *overrides, store=in_work / "store"
            )
        ).train()
        losses[name] = [
            json.loads(line)["loss"] for line in (out / "tb" / "losses.jsonl").read_text().splitlines()
        ]
    assert len(losses["store"]) == 3 and len(set(losses["store"])) > 1
    assert losses["ground_truth"] == losses["store"] == losses["ground_truth_workers"]


def test_ground_truth_source_refuses_what_it_cannot_make(in_work: Path) -> None:
    config = gt_config(in_work)
    with pytest.raises(ValueError, match=r"variant 'cm2' needs camera inputs"):
        GroundTruthSampleDataset(config, check_sensor_geometry(config), "cm2")
    with pytest.raises(ValueError, match=r"path_source=gt_actions"):
        replay_reference_poses(gt_config(in_work, "cm2.data.path_source=follower"))


def test_a_replay_that_leaves_the_recorded_path_is_refused_or_left_out(in_work: Path, tmp_path: Path) -> None:
    """The replay checks each pose against the recorded location: a dataset recorded with another motion (here:
    one recorded location moved by 0.2 m) is refused by name, not turned into off-path samples; with
    off_path_episodes=skip that episode alone is left out, and a tolerance above 0.2 m keeps it."""
    import gzip
    import shutil

    from cm2_habitat.data.ground_truth import gt_file_path

    config = gt_config(in_work)
    source = gt_file_path(config, "train")
    data = tmp_path / "data"
    shutil.copytree(source.parents[2], data / source.parents[2].name)
    for name in ("scene_datasets",):
        (data / name).symlink_to((in_work / "data" / name).resolve())
    copy = data / source.relative_to(source.parents[3])
    records = json.loads(gzip.open(copy, "rt").read())
    key = sorted(records)[0]
    t = next(i for i, a in enumerate(records[key]["actions"]) if a == Action.MOVE_FORWARD) + 1
    records[key]["locations"][t][0] += 0.2
    with gzip.open(copy, "wt") as f:
        json.dump(records, f)
    pattern = str(data / Path(config.habitat.dataset.data_path).relative_to(source.parents[3]))
    bad_data = (
        f"habitat.dataset.data_path='{pattern}'",
        f"habitat.dataset.scenes_dir={data / 'scene_datasets'}",
    )
    bad = gt_config(in_work, *bad_data)
    with pytest.raises(
        ValueError, match=rf"episode {key}'s reference actions do not replay .*\(step {t}: 0\.200 m off"
    ):
        replay_reference_poses(bad)
    skipped = replay_reference_poses(gt_config(in_work, *bad_data, "cm2.data.off_path_episodes=skip"))
    everything = replay_reference_poses(config)
    assert sorted(set(skipped.keys)) == sorted(set(everything.keys) - {key}) and key not in skipped.episodes
    kept = [i for i, k in enumerate(everything.keys) if k != key]
    assert np.array_equal(skipped.world_pose, everything.world_pose[kept])
    tolerant = replay_reference_poses(gt_config(in_work, *bad_data, "cm2.data.replay_tolerance_m=0.25"))
    assert tolerant.keys == everything.keys and np.array_equal(tolerant.world_pose, everything.world_pose)
    with pytest.raises(ValueError, match=r"off_path_episodes must be one of \('error', 'skip'\), got 'drop'"):
        replay_reference_poses(gt_config(in_work, *bad_data, "cm2.data.off_path_episodes=drop"))


def assert_same_poses(a: ReplayedPoses, b: ReplayedPoses) -> None:
    assert a.keys == b.keys and a.collisions == b.collisions and len(a.keys) > 50
    for name in ("steps", "map_index", "world_pose", "waypoints", "relative_pose"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name
    assert sorted(a.episodes) == sorted(b.episodes)
    for key, arrays in a.episodes.items():
        assert all(np.array_equal(v, b.episodes[key][n]) and v.dtype == b.episodes[key][n].dtype
                   for n, v in arrays.items()), key  # fmt: skip
    assert len(a.scene_maps) == len(b.scene_maps) > 0
    for m, n in zip(a.scene_maps, b.scene_maps):
        assert np.array_equal(m.mpcat40, n.mpcat40) and np.array_equal(m.semantic, n.semantic)
        assert np.array_equal(m.origin_xz, n.origin_xz) and m.cell_size == n.cell_size


def test_replayed_poses_are_kept_and_read_back_unchanged(
    in_work: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """cm2.data.ground_truth_cache: the first dataset replays and writes one file, the next reads it back
    (without replaying) to the same poses, maps and samples; another setting gets another file; a damaged file
    is replayed over."""
    cache = tmp_path / "replays"
    config = gt_config(in_work, f"cm2.data.ground_truth_cache={cache}")
    geometry = check_sensor_geometry(config)
    replayed = replay_reference_poses(gt_config(in_work))
    assert_same_poses(cached_reference_poses(config), replayed)
    (written,) = cache.glob("replay-*.npz")

    def no_replay(_config: object) -> None:
        raise AssertionError("replayed although the cache holds these poses")

    with monkeypatch.context() as mp:
        mp.setattr(ground_truth, "replay_reference_poses", no_replay)
        from_cache = GroundTruthSampleDataset(config, geometry)
    assert_same_poses(from_cache.poses, replayed)
    fresh = GroundTruthSampleDataset(gt_config(in_work), geometry)
    for i in (0, len(fresh) // 2, len(fresh) - 1):
        a, b = fresh[i], from_cache[i]
        assert all(torch.equal(a[k], b[k]) for k in a)

    # What the poses depend on is in the key: a sampling setting, a scene file (its mtime), the code.
    key = replay_cache_key(config)
    assert replay_cache_key(gt_config(in_work, f"cm2.data.ground_truth_cache={cache}")) == key
    sparser = gt_config(in_work, f"cm2.data.ground_truth_cache={cache}", "cm2.data.every_n_steps=3")
    assert replay_cache_key(sparser) != key
    assert (
        len(cached_reference_poses(sparser).keys) < len(replayed.keys) and len(list(cache.glob("*.npz"))) == 2
    )
    scene_file = Path(data_episodes(config)[0].scene_id)
    assert scene_file.is_file()
    stat = scene_file.stat()
    os.utime(scene_file, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1))
    try:
        assert replay_cache_key(config) != key
    finally:
        os.utime(scene_file, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    code = tmp_path / "code"
    code.mkdir()
    (code / "motion.py").write_text("SPEED = 1\n")
    with monkeypatch.context() as mp:
        mp.setattr(ground_truth, "_REPLAY_CODE", (*ground_truth._REPLAY_CODE, code))
        assert replay_cache_key(config) != key

    written.write_bytes(b"a file cut short")
    assert_same_poses(cached_reference_poses(config), replayed)
    assert_same_poses(ground_truth.read_replay_cache(written), replayed)


@pytest.mark.slow
def test_ground_truth_training_resumes_to_the_same_losses(in_work: Path) -> None:
    common = ["cm2.stage=train", "cm2.data.source=ground_truth", "habitat_baselines.checkpoint_interval=2"]
    full, interrupted = in_work / "resume_full", in_work / "resume_interrupted"
    CM2Trainer(gt_config(full, *common, "habitat_baselines.num_updates=4")).train()
    CM2Trainer(gt_config(interrupted, *common, "habitat_baselines.num_updates=2")).train()
    CM2Trainer(gt_config(interrupted, *common, "habitat_baselines.num_updates=4")).train()

    def losses(out: Path) -> list[float]:
        return [json.loads(line)["loss"] for line in (out / "tb" / "losses.jsonl").read_text().splitlines()]

    assert len(losses(full)) == 4 and losses(interrupted) == losses(full)  # bitwise, dropout included


def test_collection_stores_the_same_samples_wherever_the_segmenter_runs(
    in_work: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The CM2 store (segmenter chi_hat, occupancy) is the same, bit for bit, whether the segmenter runs in the
    env workers (the ``segmented_semantics`` sensor, cm2.segmenter.runs_in=env_workers) or in the main process
    (main), and whether the loop sends the replayed GT actions before taking a step's observations in
    (pipelined: the workers render while the main process maps) or acts then steps."""
    from habitat import VectorEnv

    import cm2_habitat.observations as observations
    from cm2_habitat.checkpoints import atomic_torch_save
    from cm2_habitat.data.collect import SampleCollector
    from cm2_habitat.models import RGBSegmentationUNet

    torch.manual_seed(0)
    segmenter = RGBSegmentationUNet(use_depth=False, widths=(4, 8, 8, 16))
    atomic_torch_save(
        {"state_dict": segmenter.state_dict(), "use_depth": False, "widths": [4, 8, 8, 16]},
        in_work / "tiny_segmenter.pth",
    )
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # the main process's segmenter on the CPU
    stepwise_steps, main_segments = [], []
    step, segment_logits = VectorEnv.step, observations.segment_logits
    monkeypatch.setattr(VectorEnv, "step", lambda self, data: stepwise_steps.append(1) or step(self, data))
    monkeypatch.setattr(
        observations, "segment_logits", lambda *a, **k: main_segments.append(1) or segment_logits(*a, **k)
    )

    def collect(name: str, runs_in: str) -> SampleStore:
        stepwise_steps.clear()
        main_segments.clear()
        config = compose_config(
            "cm2",
            [
                *TINY_MODEL,
                *CAMERAS,
                "cm2.data.every_n_steps=3",
                "cm2.data.num_episodes=4",
                f"cm2.data.store_path={in_work / name}",
                f"cm2.segmenter.checkpoint={in_work / 'tiny_segmenter.pth'}",
                "cm2.segmenter.widths=[4,8,8,16]",
                "cm2.segmenter.input_downsample=2",
                f"cm2.segmenter.runs_in={runs_in}",
                "habitat_baselines.num_environments=2",
            ],
        )
        collect_training_data(config)
        return SampleStore(str(in_work / name), readonly=True)

    in_workers = collect("store_workers", "env_workers")
    assert not stepwise_steps and not main_segments  # pipelined; chi_hat came from the workers
    in_main = collect("store_main", "main")
    assert not stepwise_steps and main_segments
    monkeypatch.setattr(SampleCollector, "planned_actions", lambda self, episodes, steps: None)
    stepwise = collect("store_stepwise", "env_workers")
    assert stepwise_steps and not main_segments
    stores = (in_workers, in_main, stepwise)
    try:
        assert len(in_workers.index()) > 20
        assert all(store.index() == in_workers.index() for store in stores)
        for key, t in in_workers.index():
            a = in_workers.get_sample(key, t)
            assert "semantic_projection" in a
            for other in stores[1:]:
                b = other.get_sample(key, t)
                assert sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k]) for k in a), (key, t)
        assert any(in_workers.get_sample(*k)["semantic_projection"].any() for k in in_workers.index())
    finally:
        for store in stores:
            store.close()
