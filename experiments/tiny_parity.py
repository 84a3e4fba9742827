"""A fixed-seed tiny pipeline (generate, pretrain the segmenter, collect, train, evaluate) whose printed losses
and metrics must stay bitwise equal across refactors: run it before and after a change and compare the output.

    python -m experiments.tiny_parity WORKDIR [--python PYTHON]

WORKDIR is emptied first; every stage's output goes to ``WORKDIR/log.txt``; what is printed is the training's
``losses.jsonl`` and each evaluation's ``stats_ckpt*_val_unseen.json``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

TINY = [
    "cm2.model.map_size=64", "cm2.model.feature_dim=16", "cm2.model.num_heads=2", "cm2.model.map_unet_widths=[4,8,8,16]",
    "cm2.model.waypoint_unet_widths=[8,8,16,16]", "cm2.model.trainable_bert_layers=0", "cm2.train.batch_size=2",
    "cm2.segmenter.widths=[4,8,8,16]", "cm2.segmenter.input_downsample=4", "habitat_baselines.num_environments=2",
    *(
        f"habitat.simulator.agents.main_agent.sim_sensors.{sensor}_sensor.{side}=64"
        for sensor in ("rgb", "depth", "semantic")
        for side in ("width", "height")
    ),
]  # fmt: skip
STAGES = [
    ["-m", "habitat_extensions.embedded.datasets.generate", "--out", "data", "--scenes", "3",
     "--episodes-per-scene", "3", "--no-progress"],
    ["-m", "habitat_baselines.run", "--config-name=rgb_segmentation", *TINY, "cm2.segmenter.num_frames=8",
     "cm2.segmenter.num_updates=3", "cm2.segmenter.batch_size=2"],
    ["-m", "habitat_baselines.run", "--config-name=cm2", *TINY, "cm2.data.num_episodes=2", "cm2.data.every_n_steps=4",
     "habitat_baselines.num_updates=4", "habitat_baselines.checkpoint_interval=2", "habitat_baselines.log_interval=1"],
    ["-m", "habitat_baselines.run", "--config-name=cm2", *TINY, "habitat_baselines.evaluate=True",
     "habitat_baselines.test_episode_count=2", "habitat.environment.max_episode_steps=20"],
]  # fmt: skip
ENV = {"HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "OMP_NUM_THREADS": "2"}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("work", type=Path, help="emptied, then the pipeline's working directory")
    p.add_argument("--python", default=sys.executable, help="the interpreter that runs the stages")
    args = p.parse_args(argv)
    work = args.work.resolve()
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    env = {**os.environ, **ENV}
    with open(work / "log.txt", "a") as log:
        for stage in STAGES:
            done = subprocess.run(
                [args.python, *stage], cwd=work, env=env, stdout=log, stderr=subprocess.STDOUT
            )
            if done.returncode != 0:
                print(f"error: {' '.join(stage[:3])} failed (exit {done.returncode}); see {work / 'log.txt'}",
                      file=sys.stderr)  # fmt: skip
                return done.returncode
    run = work / "data" / "cm2" / "cm2"
    print((run / "tb" / "losses.jsonl").read_text(), end="")
    for stats in sorted((run / "eval").glob("stats_ckpt*_val_unseen.json")):
        print(stats.relative_to(work))
        print(stats.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
