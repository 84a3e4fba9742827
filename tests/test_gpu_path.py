"""The GPU / torchrun / SLURM / MP3D path, simulated on the CPU: precision and device choice with a monkeypatched
``torch.cuda``, habitat-sim's GPU per rank in a composed config, RNG states across GPU counts, the rendezvous
variables, the MP3D configs' sample counts on any number of GPUs, one-rank stages, the segmenter frames' memory
and the messages that name the settings to change."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from habitat.config import read_write

import cm2_habitat.trainer as trainer_module
from cm2_habitat.checkpoints import rank_rng_state, rng_state, set_rng_state
from cm2_habitat.configs import check_sensor_geometry
from cm2_habitat.data.collect import collection_device
from cm2_habitat.data.frames import FrameDataset
from cm2_habitat.data.store import SampleStore
from cm2_habitat.models.precision import bfloat16_is_fast, grad_scaler, resolve_precision
from cm2_habitat.observations import load_segmenter
from cm2_habitat.registration import compose_config
from cm2_habitat.trainer import CM2Trainer, first_slurm_host, rendezvous_environment
from cm2_habitat.training import Progress, Ranks, planned_updates
from habitat_extensions.text import TextModelNotFoundError, resolve_text_model_path


class FakeCuda:
    """What the code asks ``torch.cuda``, for a machine with ``count`` GPUs of compute capability
    ``capability``; bf16 emulation is available on every one (as torch reports for Volta / Turing)."""

    def __init__(self, count: int = 2, capability: tuple[int, int] = (8, 0), current: int = 0) -> None:
        self.count, self.capability, self.current = count, capability, current
        self.set_states: dict[int, torch.Tensor] = {}

    def install(self, monkeypatch: pytest.MonkeyPatch) -> FakeCuda:
        cuda = torch.cuda
        monkeypatch.setattr(cuda, "is_available", lambda: True)
        monkeypatch.setattr(cuda, "device_count", lambda: self.count)
        monkeypatch.setattr(cuda, "current_device", lambda: self.current)
        monkeypatch.setattr(cuda, "set_device", lambda device: None)
        monkeypatch.setattr(cuda, "get_device_capability", lambda device=None: self.capability)
        monkeypatch.setattr(cuda, "is_bf16_supported", self.is_bf16_supported)
        monkeypatch.setattr(cuda, "get_rng_state", lambda device="cuda": torch.tensor([7, self.current]))
        monkeypatch.setattr(
            cuda, "get_rng_state_all", lambda: [torch.tensor([7, i]) for i in range(self.count)]
        )
        monkeypatch.setattr(cuda, "set_rng_state", self.set_rng_state)
        monkeypatch.setattr(cuda, "set_rng_state_all", self.set_rng_state_all)
        return self

    def is_bf16_supported(self, including_emulation: bool = True) -> bool:
        return including_emulation or self.capability >= (8, 0)

    def set_rng_state(self, state: torch.Tensor, device: int | str = "cuda") -> None:
        index = self.current if device == "cuda" else int(device)
        if index >= self.count:
            raise IndexError(f"no GPU {index} of {self.count}")
        self.set_states[index] = state

    def set_rng_state_all(self, states: list[torch.Tensor]) -> None:
        for i, state in enumerate(states):
            self.set_rng_state(state, i)


# ---- precision -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("capability", "expected"),
    [((7, 0), torch.float32), ((7, 5), torch.float32), ((8, 0), torch.bfloat16), ((9, 0), torch.bfloat16)],
)
def test_auto_precision_takes_bf16_only_where_the_gpu_runs_it_natively(
    monkeypatch, capability, expected
) -> None:
    FakeCuda(capability=capability).install(monkeypatch)
    assert resolve_precision("auto", "cuda") == expected  # Volta / Turing: emulated bf16 is not taken
    assert bfloat16_is_fast("cuda:0") == (expected == torch.bfloat16)


def test_float16_trains_with_an_active_grad_scaler_and_other_precisions_step_as_before() -> None:
    assert resolve_precision("float16", "cuda", "cm2.train.precision") == torch.float16
    assert grad_scaler(torch.float16, "cpu").is_enabled()
    assert (
        not grad_scaler(torch.float32, "cpu").is_enabled()
        and not grad_scaler(torch.bfloat16, "cpu").is_enabled()
    )

    def one_step(scaled: bool) -> torch.Tensor:
        torch.manual_seed(0)
        net = torch.nn.Linear(3, 2)
        optimizer = torch.optim.Adam(net.parameters(), lr=0.1)
        loss = net(torch.ones(4, 3)).square().sum()
        if scaled:  # the training loop's sequence with a disabled scaler (float32 / bfloat16)
            scaler = grad_scaler(torch.float32, "cpu")
            scaler.scale(loss).backward()
            scaler.unscale_(optimizer)
            scaler.step(optimizer)
            scaler.update()
        else:
            loss.backward()
            optimizer.step()
        return net.weight.detach().clone()

    assert torch.equal(one_step(True), one_step(False))
    # An active scaler scales the loss up and unscales the gradients before the step.
    net = torch.nn.Linear(3, 2)
    scaler = grad_scaler(torch.float16, "cpu")
    scaled = scaler.scale(net(torch.ones(1, 3)).sum())
    assert float(scaled.detach()) == pytest.approx(
        float(net(torch.ones(1, 3)).sum().detach()) * 65536.0, rel=1e-5
    )
    with pytest.raises(ValueError, match=r"cm2.train.precision must be one of .*'float16'"):
        resolve_precision("half", "cpu", "cm2.train.precision")


def test_float16_is_a_valid_setting() -> None:
    cfg = compose_config("cm2", ("cm2.train.precision=float16", "cm2.eval.precision=float16"))
    CM2Trainer(cfg)  # the config checks accept it


# ---- devices ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("gpus", "expected"), [(2, 1), (1, 0)])
def test_each_rank_renders_and_trains_on_its_local_gpu(monkeypatch, gpus: int, expected: int) -> None:
    """habitat-sim's gpu_device_id and torch_gpu_id follow the local rank (habitat's ppo_trainer does the same);
    local ranks of one machine with one GPU share it."""
    FakeCuda(count=gpus).install(monkeypatch)
    trainer = CM2Trainer(compose_config("cm2", ("habitat_baselines.torch_gpu_id=0",)))
    trainer.ranks, trainer.local_rank = Ranks(1, 2), 1
    trainer._setup_device()
    assert trainer.device == torch.device("cuda", expected)
    assert trainer.config.habitat.simulator.habitat_sim_v0.gpu_device_id == expected
    assert trainer.config.habitat_baselines.torch_gpu_id == expected


def test_one_process_uses_torch_gpu_id_in_training_and_collection(monkeypatch) -> None:
    FakeCuda(count=2).install(monkeypatch)
    cfg = compose_config("cm2", ("habitat_baselines.torch_gpu_id=1",))
    trainer = CM2Trainer(cfg)
    trainer._setup_device()
    assert trainer.device == torch.device("cuda", 1)
    assert collection_device(cfg) == torch.device("cuda", 1)


# ---- RNG state across GPU counts ---------------------------------------------------------------------------------
def test_rng_state_keeps_the_rank_s_own_gpu_and_restores_on_fewer_gpus(monkeypatch) -> None:
    fake = FakeCuda(count=1).install(monkeypatch)
    state = rng_state()
    assert torch.equal(state["cuda_device"], torch.tensor([7, 0])) and "cuda" not in state
    # A checkpoint of a machine with 2 visible GPUs (every GPU's state) resumes where one is visible.
    old = {**rng_state(), "cuda": [torch.tensor([1, 0]), torch.tensor([1, 1])]}
    del old["cuda_device"]
    set_rng_state(old)
    assert list(fake.set_states) == [0] and torch.equal(fake.set_states[0], torch.tensor([1, 0]))
    set_rng_state(state)
    assert torch.equal(fake.set_states[0], torch.tensor([7, 0]))


def test_each_rank_finds_its_rng_state_whatever_the_saved_world_size() -> None:
    single, ranks = {"torch": "s"}, [{"torch": "r0"}, {"torch": "r1"}]
    assert rank_rng_state(single, 0) is single and rank_rng_state(single, 1) is None
    assert rank_rng_state(ranks, 1) == {"torch": "r1"} and rank_rng_state(ranks, 2) is None
    before = torch.get_rng_state()
    set_rng_state(rng_state())  # a CPU state round-trips as it did
    assert torch.equal(torch.get_rng_state(), before)


# ---- rendezvous ---------------------------------------------------------------------------------------------------
def test_rendezvous_keeps_habitat_s_interface_detection_across_nodes() -> None:
    torchrun = rendezvous_environment({"MASTER_ADDR": "10.1.2.3", "MASTER_PORT": "29500"})
    assert torchrun == {"MAIN_ADDR": "10.1.2.3", "MAIN_PORT": "29501"}  # no socket interface forced
    one_node = rendezvous_environment({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29500"})
    assert one_node["GLOO_SOCKET_IFNAME"] == one_node["NCCL_SOCKET_IFNAME"] == "lo"
    assert "GLOO_SOCKET_IFNAME" not in rendezvous_environment({"GLOO_SOCKET_IFNAME": "eth1"})
    slurm = {"SLURM_JOB_ID": "12", "SLURM_JOB_NODELIST": "gpu[07-09,12],cpu1", "SLURM_JOB_NUM_NODES": "5"}
    assert rendezvous_environment(slurm) == {"MAIN_ADDR": "gpu07"}
    assert rendezvous_environment({**slurm, "MAIN_ADDR": "head"}) == {}
    single = rendezvous_environment({**slurm, "SLURM_JOB_NUM_NODES": "1"})
    assert single == {"GLOO_SOCKET_IFNAME": "lo", "NCCL_SOCKET_IFNAME": "lo"}
    assert [first_slurm_host(n) for n in ("node1", "n[001-004]x", "a,b")] == ["node1", "n001x", "a"]
    with pytest.raises(ValueError, match="SLURM_JOB_NODELIST"):
        first_slurm_host(",")


# ---- batch semantics and the paper's sample counts ---------------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "samples"), [("mp3d/cm2", 700_000), ("mp3d/cm2_gt", 500_000), ("mp3d/cm2_no_map_attn", 700_000)]
)
@pytest.mark.parametrize("world_size", [1, 2, 8])
def test_mp3d_configs_train_the_paper_s_samples_on_any_number_of_gpus(
    name: str, samples: int, world_size: int
) -> None:
    cfg = compose_config(name, ())
    per_update = int(cfg.cm2.train.batch_size) * world_size  # batch_size is per rank
    trained = planned_updates(cfg, world_size) * per_update
    assert samples <= trained < samples + per_update


def test_a_run_resumed_on_more_gpus_trains_only_the_missing_samples() -> None:
    cfg = compose_config("mp3d/cm2", ())
    one_gpu_so_far = Progress(update=40_000, samples_seen=320_000, samples_total=320_000)
    assert planned_updates(cfg, 8, one_gpu_so_far) == 40_000 + 5_938  # 380K samples left, 64 an update
    done = Progress(update=87_500, samples_seen=700_000, samples_total=700_000)
    assert planned_updates(cfg, 2, done) == 87_500


def test_embedded_configs_keep_their_update_count_and_one_length_is_set() -> None:
    cfg = compose_config("cm2", ())
    assert (
        planned_updates(cfg, 1) == planned_updates(cfg, 4) == int(cfg.habitat_baselines.num_updates) == 20000
    )
    with pytest.raises(
        ValueError, match=r"habitat_baselines.num_updates \(20000\) or cm2.train.num_samples \(100\)"
    ):
        CM2Trainer(compose_config("cm2", ("cm2.train.num_samples=100",))).train()
    with pytest.raises(ValueError, match="one training length"):
        CM2Trainer(compose_config("cm2", ("habitat_baselines.num_updates=-1", "cm2.stage=train"))).train()


# ---- one-rank stages ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("stage", ["segmenter", "collect"])
def test_segmenter_and_collect_stages_run_on_rank_0_alone(monkeypatch, stage: str) -> None:
    calls: list[str] = []
    for name in ("collect_frames", "collect_training_data", "train_segmenter"):
        monkeypatch.setattr(trainer_module, name, lambda *args, name=name: calls.append(name))
    cfg = compose_config("cm2", (f"cm2.stage={stage}",))
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    CM2Trainer(cfg).train()
    assert calls == []
    monkeypatch.setenv("LOCAL_RANK", "0")
    monkeypatch.setenv("RANK", "0")
    CM2Trainer(cfg).train()
    assert calls == (
        ["collect_frames", "train_segmenter"] if stage == "segmenter" else ["collect_training_data"]
    )


# ---- segmenter frames' memory ---------------------------------------------------------------------------------------
def _held_bytes(dataset: FrameDataset) -> int:
    return sum(v.nbytes for v in vars(dataset).values() if isinstance(v, torch.Tensor))


@pytest.mark.parametrize("use_depth", [False, True])
@pytest.mark.parametrize("downsample", [1, 2])
def test_segmenter_frames_are_held_compactly_and_batched_as_before(
    tmp_path, use_depth: bool, downsample: int
) -> None:
    rng = np.random.default_rng(0)
    n, h, w = 6, 8, 12
    frames = [
        {
            "rgb": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
            "label": rng.integers(0, 27, (h, w), dtype=np.uint8),
            "depth": rng.uniform(0, 10, (h, w, 1)).astype(np.float16),
        }
        for _ in range(n)
    ]
    with SampleStore(tmp_path / "frames") as store:
        store.write_episodes([("e0", {}, frames[:4], {}), ("e1", {}, frames[4:], {})])
    dataset = FrameDataset(str(tmp_path / "frames"), use_depth=use_depth, downsample=downsample)
    channels = 4 if use_depth else 3
    if downsample == 1:  # uint8 RGB and labels, float16 depth: not float32 inputs + int64 labels
        bound = n * h * w * (4 + (2 if use_depth else 0))
    else:  # the downsampled float32 inputs and uint8 labels
        bound = n * (h // downsample) * (w // downsample) * (4 * channels + 1)
    assert _held_bytes(dataset) <= bound
    images, labels = dataset.batch([5, 0])
    rgb = torch.from_numpy(np.stack([frames[5]["rgb"], frames[0]["rgb"]])).permute(0, 3, 1, 2).float() / 255.0
    if use_depth:
        depth = np.stack([frames[5]["depth"], frames[0]["depth"]]).astype(np.float32)
        rgb = torch.cat([rgb, torch.from_numpy(depth).permute(0, 3, 1, 2)], dim=1)
    expected = rgb
    if downsample > 1:
        expected = torch.nn.functional.interpolate(
            rgb, scale_factor=1.0 / downsample, mode="bilinear", align_corners=False
        )
    assert images.dtype == torch.float32 and torch.equal(images, expected)
    want = torch.from_numpy(np.stack([frames[5]["label"], frames[0]["label"]]).astype(np.int64))
    assert labels.dtype == torch.int64 and torch.equal(labels, want[:, ::downsample, ::downsample])


# ---- messages -------------------------------------------------------------------------------------------------------
def test_missing_segmenter_names_the_mp3d_segmenter_config(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match=r"--config-name=mp3d/rgb_segmentation"):
        load_segmenter(str(tmp_path / "segmenter.pth"), "float32", torch.device("cpu"))


def test_missing_text_model_names_the_setting_that_exists(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("HF_HOME", str(tmp_path))
    with pytest.raises(TextModelNotFoundError, match=r"set cm2\.model\.text_encoder_name_or_path "):
        resolve_text_model_path("no-such-org/no-such-model")


@pytest.mark.parametrize(
    ("asked", "cached"),
    [
        ("bert-base-uncased", "google-bert/bert-base-uncased"),
        ("google-bert/bert-base-uncased", "bert-base-uncased"),
    ],
)
def test_bert_is_found_under_either_of_the_hubs_names(tmp_path, monkeypatch, asked: str, cached: str) -> None:
    """A Hugging Face cache filled by ``huggingface-cli download google-bert/bert-base-uncased`` (the hub's name
    today) serves the configs' ``bert-base-uncased``, and the other way round."""
    import huggingface_hub.constants

    snapshot = tmp_path / f"models--{cached.replace('/', '--')}" / "snapshots" / "abc123"
    snapshot.mkdir(parents=True)
    (snapshot / "config.json").write_text("{}")
    (snapshot.parents[1] / "refs").mkdir()
    (snapshot.parents[1] / "refs" / "main").write_text("abc123")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path))
    assert resolve_text_model_path(cached) == cached
    assert resolve_text_model_path(asked) == cached
    with pytest.raises(TextModelNotFoundError, match="not available locally"):
        resolve_text_model_path("bert-large-cased")


# ---- data loading ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("device", "pinned"), [("cuda", True), ("cpu", False)])
def test_the_mp3d_loader_pins_its_batches_for_a_gpu_with_four_workers(
    tmp_path, device: str, pinned: bool
) -> None:
    from cm2_habitat.data.dataset import CM2SampleDataset
    from cm2_habitat.data.synthetic import write_synthetic_store
    from cm2_habitat.training import make_loader

    write_synthetic_store(str(tmp_path / "store"), episodes=1, steps=4, map_size=64)
    cfg = compose_config("mp3d/cm2", ("cm2.model.map_size=64", f"cm2.data.store_path={tmp_path / 'store'}"))
    dataset = CM2SampleDataset(str(tmp_path / "store"), check_sensor_geometry(cfg), "cm2")
    loader = make_loader(dataset, cfg, Ranks(), 0, device)
    assert loader.pin_memory is pinned and loader.num_workers == 4 and loader.persistent_workers


@pytest.mark.parametrize(("device", "workspace"), [("cuda", ":4096:8"), ("cpu", None)])
def test_deterministic_training_fixes_cublas_s_workspace_on_cuda(monkeypatch, device: str, workspace) -> None:
    from cm2_habitat import training

    monkeypatch.delenv("CUBLAS_WORKSPACE_CONFIG", raising=False)
    calls = []
    monkeypatch.setattr(torch, "use_deterministic_algorithms", lambda mode: calls.append(mode))
    training.use_deterministic_algorithms(torch.device(device))
    assert calls == [True] and os.environ.get("CUBLAS_WORKSPACE_CONFIG") == workspace


@pytest.mark.parametrize("read_here_first", [False, True])
def test_loader_workers_give_the_batches_of_the_main_process(tmp_path, read_here_first: bool) -> None:
    """DataLoader workers fork after the trainer has opened the store (the dataset's index), or read samples from
    it: each opens its own handle, and the batches are those of ``num_workers=0``."""
    from cm2_habitat.data.dataset import CM2SampleDataset
    from cm2_habitat.data.synthetic import write_synthetic_store
    from cm2_habitat.training import make_loader

    write_synthetic_store(str(tmp_path / "store"), episodes=2, steps=4, map_size=64)
    cfg = compose_config("cm2", ("cm2.model.map_size=64", "cm2.train.batch_size=3"))
    dataset = CM2SampleDataset(str(tmp_path / "store"), check_sensor_geometry(cfg), "cm2")
    if read_here_first:
        dataset[0]  # the main process holds the dataset's own handle too
    batches = {}
    for workers in (1, 0):
        with read_write(cfg):
            cfg.cm2.train.num_workers = workers
        it = iter(make_loader(dataset, cfg, Ranks(), 2))
        batches[workers] = [next(it) for _ in range(3)]
    for a, b in zip(batches[0], batches[1]):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# ---- resume: today's checkpoints, and a length in samples ---------------------------------------------------------
def test_a_checkpoint_without_the_sample_total_resumes_to_the_same_losses(tmp_path) -> None:
    """A checkpoint as written before ``samples_total`` existed (numbered, single process) resumes a training
    whose length is in samples: it ends at the same update with the same losses as an uninterrupted run."""
    from tiny_config import logged_losses, tiny_training_config

    from cm2_habitat.checkpoints import list_checkpoints, load_checkpoint_file, save_checkpoint
    from cm2_habitat.data.synthetic import write_synthetic_store

    write_synthetic_store(str(tmp_path / "store"), episodes=3, steps=5, map_size=64)
    full, resumed = tmp_path / "full", tmp_path / "resumed"
    for d in (full, resumed):
        d.mkdir()
        (d / "store").symlink_to(tmp_path / "store")
    common = ("habitat_baselines.checkpoint_interval=2", "cm2.train.resume_interval=0")
    CM2Trainer(tiny_training_config(full, *common, "habitat_baselines.num_updates=6")).train()
    CM2Trainer(tiny_training_config(resumed, *common, "habitat_baselines.num_updates=4")).train()
    latest = list_checkpoints(str(resumed / "ckpt"))[-1]
    checkpoint = load_checkpoint_file(latest)
    assert checkpoint["extra_state"].pop("samples_total") == 8
    save_checkpoint(latest, checkpoint)
    by_samples = ("habitat_baselines.num_updates=-1", "cm2.train.num_samples=12")  # 6 updates of batch 2
    CM2Trainer(tiny_training_config(resumed, *common, *by_samples)).train()
    a, b = logged_losses(full), logged_losses(resumed)
    assert [r["update"] for r in b] == list(range(6))
    assert [r["loss"] for r in a] == [r["loss"] for r in b]
    final = load_checkpoint_file(list_checkpoints(str(resumed / "ckpt"))[-1])["extra_state"]
    assert (final["update"], final["samples_seen"], final["samples_total"]) == (6, 12, 12)


def test_threads_follow_the_cores_the_job_was_given(monkeypatch) -> None:
    """Under SLURM (a cpuset of the node's cores) the threads fit the job's cores, not the node's."""
    from cm2_habitat.envs import leave_cores_to_workers

    before = torch.get_num_threads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr("os.cpu_count", lambda: 64)
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
    try:
        torch.set_num_threads(8)
        assert leave_cores_to_workers(1) == 2
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize(
    ("cache", "world_size", "replays_first"), [("gt_cache", 2, True), ("", 2, False), ("gt_cache", 1, False)]
)
def test_cm2_gt_under_a_launcher_replays_once_into_the_cache(
    monkeypatch, cache: str, world_size: int, replays_first: bool
) -> None:
    """With a ground_truth_cache, rank 0 replays the reference paths before the process group and the other
    ranks read its file; without one (or in one process) the dataset replays as before."""
    seen: dict[str, object] = {}
    monkeypatch.setattr(
        trainer_module, "cached_reference_poses", lambda cfg: seen.setdefault("replayed", True)
    )
    monkeypatch.setattr(trainer_module, "train_cm2", lambda *args: None)
    monkeypatch.setattr(
        CM2Trainer, "_init_distributed", lambda self, before_group=None: seen.update(prepare=before_group)
    )
    monkeypatch.setenv("LOCAL_RANK", "0")
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", str(world_size))
    cfg = compose_config("cm2_gt", ("cm2.stage=train", f"cm2.data.ground_truth_cache={cache}"))
    CM2Trainer(cfg).train()
    assert (seen["prepare"] is not None) == replays_first
    if replays_first:
        seen["prepare"]()
        assert seen["replayed"] is True


def test_a_float16_training_checkpoints_its_grad_scaler_and_resumes(tmp_path) -> None:
    from tiny_config import logged_losses, tiny_training_config

    from cm2_habitat.checkpoints import list_checkpoints, load_checkpoint_file
    from cm2_habitat.data.synthetic import write_synthetic_store

    write_synthetic_store(str(tmp_path / "store"), episodes=2, steps=4, map_size=64)
    fp16 = ("cm2.train.precision=float16", "habitat_baselines.checkpoint_interval=2")
    CM2Trainer(tiny_training_config(tmp_path, *fp16, "habitat_baselines.num_updates=2")).train()
    saved = load_checkpoint_file(list_checkpoints(str(tmp_path / "ckpt"))[-1])
    assert saved["grad_scaler"]["scale"] > 0 and "_growth_tracker" in saved["grad_scaler"]
    CM2Trainer(tiny_training_config(tmp_path, *fp16, "habitat_baselines.num_updates=3")).train()
    assert [r["update"] for r in logged_losses(tmp_path)] == [0, 1, 2]
    fp32 = tiny_training_config(
        tmp_path / "fp32", "cm2.train.precision=float32", "habitat_baselines.num_updates=1"
    )
    (tmp_path / "fp32").mkdir()
    (tmp_path / "fp32" / "store").symlink_to(tmp_path / "store")
    CM2Trainer(fp32).train()
    assert "grad_scaler" not in load_checkpoint_file(list_checkpoints(str(tmp_path / "fp32" / "ckpt"))[-1])
