"""End to end through ``python -m habitat_baselines.run`` from a directory outside the repository: a tiny
generated dataset, segmenter pretraining, data collection with chi_hat, CM2 training, evaluation and
leaderboard inference (tiny model, 64 x 64 maps, a few steps)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import generate_world
from tiny_config import TINY_MODEL

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    *TINY_MODEL,
    "cm2.train.batch_size=2",
    "cm2.segmenter.widths=[4,8,8,16]",
    "cm2.segmenter.input_downsample=4",
    "habitat_baselines.num_environments=2",
    "habitat.simulator.agents.main_agent.sim_sensors.rgb_sensor.width=64",
    "habitat.simulator.agents.main_agent.sim_sensors.rgb_sensor.height=64",
    "habitat.simulator.agents.main_agent.sim_sensors.depth_sensor.width=64",
    "habitat.simulator.agents.main_agent.sim_sensors.depth_sensor.height=64",
    "habitat.simulator.agents.main_agent.sim_sensors.semantic_sensor.width=64",
    "habitat.simulator.agents.main_agent.sim_sensors.semantic_sensor.height=64",
]


ONE_ENV = "habitat_baselines.num_environments=1"  # one-episode evaluations: one process, one env worker


def run(cwd: Path, *overrides: str, config: str = "cm2", timeout: int = 600) -> subprocess.CompletedProcess:
    """``python -m habitat_baselines.run`` with TINY, where ``overrides`` replace TINY's keys they name."""
    keys = {o.split("=", 1)[0] for o in overrides}
    tiny = [o for o in TINY if o.split("=", 1)[0] not in keys]
    cmd = [sys.executable, "-m", "habitat_baselines.run", f"--config-name={config}", *tiny, *overrides]
    return run_offline(cmd, cwd, timeout)


def run_offline(cmd: list[str], cwd: Path, timeout: int, **env: str) -> subprocess.CompletedProcess:
    """``cmd`` from ``cwd`` with the Hugging Face hub offline (and ``env`` added); its failure fails the test
    with the output's tail."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", **env}
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    return proc


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("e2e")
    assert not str(work).startswith(str(ROOT))
    generate_world(work / "data")
    return work


def test_train_eval_inference_end_to_end(workdir: Path) -> None:
    # 1. Segmenter pretraining (frames along train reference paths).
    run(
        workdir,
        "cm2.segmenter.num_frames=8",
        "cm2.segmenter.num_updates=3",
        "cm2.segmenter.batch_size=2",
        config="rgb_segmentation",
    )
    assert (workdir / "data/cm2/segmenter.pth").is_file()
    # 2. Collection (chi_hat from the segmenter) + joint training, one backward pass per update.
    run(
        workdir,
        "cm2.data.num_episodes=2",
        "cm2.data.every_n_steps=4",
        "habitat_baselines.num_updates=4",
        "habitat_baselines.checkpoint_interval=2",
        "habitat_baselines.log_interval=1",
    )
    ckpts = sorted(p.name for p in (workdir / "data/cm2/cm2/checkpoints").iterdir())
    assert ckpts == ["ckpt.0.pth", "ckpt.1.pth"]
    losses = [json.loads(x) for x in (workdir / "data/cm2/cm2/tb/losses.jsonl").read_text().splitlines()]
    assert [r["update"] for r in losses] == [0, 1, 2, 3]
    assert all(math.isfinite(r["loss"]) and r["loss_semantic"] > 0 for r in losses)
    store_meta = workdir / "data/cm2/cm2/train_lmdb/data.mdb"
    assert store_meta.stat().st_size > 0
    # 3. Evaluation of every checkpoint in the folder (exits when done), then again: nothing left to do.
    proc = run(
        workdir,
        "habitat_baselines.evaluate=True",
        "habitat_baselines.test_episode_count=1",
        "habitat.environment.max_episode_steps=12",
        "cm2.eval.save_frames=True",
        "cm2.eval.max_frame_episodes=1",
    )
    gifs = list((workdir / "data/cm2/cm2/videos").rglob("episode_*.gif"))
    assert len(gifs) == 2  # one episode per checkpoint: RGB | house + paths | map + waypoints | attention
    import imageio.v2 as imageio

    from habitat_extensions.task.visualization import GOAL_COLOR

    frames = imageio.mimread(gifs[0], memtest=False)
    assert frames[0].shape[1] == 4 * 64  # four 64 x 64 panels, the instruction below
    house = np.asarray(frames[-1])[16 : 16 + 64, 64:128, :3].reshape(-1, 3).astype(int)
    assert (np.abs(house - GOAL_COLOR).sum(1) < 80).any()  # the goal's success circle on the house map
    for ckpt_id in (0, 1):
        stats = json.loads((workdir / f"data/cm2/cm2/eval/stats_ckpt{ckpt_id}_val_unseen.json").read_text())
        assert stats["num_episodes"] == 1
        for key in ("TL", "NE", "OS", "SR", "SPL", "nDTW", "SDTW", "PCW"):
            assert math.isfinite(stats[key]), key
        assert 0.0 <= stats["PCW"] <= 1.0 and stats["steps"] <= 12
    # Again with the same settings: nothing left to do. With another stop rule: evaluated again, the earlier
    # stats kept beside under their settings key.
    # (One environment now, not two: the number of environments is not an evaluation setting.)
    same = ("habitat_baselines.evaluate=True", "habitat_baselines.test_episode_count=1",
            "habitat.environment.max_episode_steps=12", ONE_ENV)  # fmt: skip
    proc = run(workdir, *same)
    assert (proc.stdout + proc.stderr).count("already evaluated") == 2
    first = json.loads((workdir / "data/cm2/cm2/eval/stats_ckpt1_val_unseen.json").read_text())
    assert first["settings"]["controller"]["gamma"] == 0.6 and first["settings"]["max_episode_steps"] == 12
    proc = run(workdir, *same, "cm2.controller.gamma=0.9")
    assert "already evaluated" not in proc.stdout + proc.stderr
    again = json.loads((workdir / "data/cm2/cm2/eval/stats_ckpt1_val_unseen.json").read_text())
    assert again["settings"]["controller"]["gamma"] == 0.9 and again["settings_key"] != first["settings_key"]
    aside = workdir / f"data/cm2/cm2/eval/stats_ckpt1_val_unseen.settings-{first['settings_key']}.json"
    assert json.loads(aside.read_text()) == first
    # 4. Leaderboard inference on the test split (no goals). A path left by a killed run with other settings
    # (another checkpoint, controller or step budget) is not taken: the episode is run again.
    from habitat_extensions.io import read_json_gz

    (test_file,) = (workdir / "data/datasets").glob("*/test/test.json.gz")
    first_id = str(sorted(int(e["episode_id"]) for e in read_json_gz(test_file)["episodes"])[0])
    stale = {"position": [9.0, 9.0, 9.0], "heading": 0.0, "stop": True}
    partial = workdir / "data/cm2/cm2/predictions_test.json.partial.jsonl"
    partial.write_text(json.dumps({"episode_id": first_id, "path": [stale], "settings_key": "other"}) + "\n")
    run(
        workdir,
        "habitat_baselines.evaluate=True",
        "cm2.inference.enabled=True",
        "habitat_baselines.test_episode_count=2",
        "habitat.environment.max_episode_steps=10",
        ONE_ENV,
    )
    predictions = json.loads((workdir / "data/cm2/cm2/predictions_test.json").read_text())
    assert len(predictions) == 2
    assert predictions[first_id] != [stale] and len(predictions[first_id]) >= 2
    assert not partial.exists()
    for path in predictions.values():
        assert 2 <= len(path) <= 11  # start state + one entry per step
        for n, entry in enumerate(path):
            assert set(entry) == {"position", "heading", "stop"}
            assert len(entry["position"]) == 3 and all(isinstance(v, float) for v in entry["position"])
            assert -math.pi <= entry["heading"] <= math.pi
            assert entry["stop"] is False or n == len(path) - 1
        if len(path) < 11:  # ended before the step limit: only STOP does that
            assert path[-1]["stop"] is True


@pytest.mark.parametrize(
    ("config", "folder"), [("cm2_gt", "data/cm2/cm2_gt"), ("cm2_no_map_attn", "data/cm2/no_map_attn")]
)
def test_readme_variants_train_and_evaluate(workdir: Path, config: str, folder: str) -> None:
    """The README's other variants with its own command lines (``--config-name=<variant>``, then
    ``habitat_baselines.evaluate=True``), on the same tiny world; cm2_no_map_attn reuses CM2's store and
    segmenter (made by the end-to-end test above, or made here when it runs alone)."""
    if config == "cm2_no_map_attn" and not (workdir / "data/cm2/segmenter.pth").is_file():
        run(workdir, "cm2.segmenter.num_frames=8", "cm2.segmenter.num_updates=3", "cm2.segmenter.batch_size=2",
            config="rgb_segmentation")  # fmt: skip
    run(
        workdir,
        "cm2.data.num_episodes=2",
        "cm2.data.every_n_steps=4",
        "habitat_baselines.num_updates=2",
        "habitat_baselines.checkpoint_interval=2",
        config=config,
    )
    assert sorted(p.name for p in (workdir / folder / "checkpoints").iterdir()) == ["ckpt.0.pth"]
    run(
        workdir,
        "habitat_baselines.evaluate=True",
        "habitat_baselines.test_episode_count=1",
        "habitat.environment.max_episode_steps=8",
        ONE_ENV,
        config=config,
    )
    stats = json.loads((workdir / folder / "eval/stats_ckpt0_val_unseen.json").read_text())
    assert stats["num_episodes"] == 1 and 1 <= stats["steps"] <= 8 and 0.0 <= stats["PCW"] <= 1.0
    assert stats["settings"]["model"]["variant"] == ("cm2_gt" if config == "cm2_gt" else "cm2")
    assert stats["settings"]["model"]["use_map_attention"] is (config != "cm2_no_map_attn")
