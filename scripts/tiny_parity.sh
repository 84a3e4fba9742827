#!/usr/bin/env bash
# A fixed-seed tiny pipeline (generate, pretrain the segmenter, collect, train, evaluate) whose printed
# losses and metrics must stay bitwise equal across refactors. Usage: scripts/tiny_parity.sh WORKDIR [PYTHON]
set -euo pipefail
work="$1"; py="${2:-$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)/.venv/bin/python}"
rm -rf "$work"; mkdir -p "$work"; cd "$work"
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 OMP_NUM_THREADS=2
tiny=(cm2.model.map_size=64 cm2.model.feature_dim=16 cm2.model.num_heads=2 "cm2.model.map_unet_widths=[4,8,8,16]"
      "cm2.model.waypoint_unet_widths=[8,8,16,16]" cm2.model.trainable_bert_layers=0 cm2.train.batch_size=2
      "cm2.segmenter.widths=[4,8,8,16]" cm2.segmenter.input_downsample=4 habitat_baselines.num_environments=2)
for s in rgb depth semantic; do
    tiny+=("habitat.simulator.agents.main_agent.sim_sensors.${s}_sensor.width=64"
           "habitat.simulator.agents.main_agent.sim_sensors.${s}_sensor.height=64")
done
run() { "$py" -m habitat_baselines.run "$@" >>"$work/log.txt" 2>&1; }
"$py" -m habitat_extensions.embedded.datasets.generate --out data --scenes 3 --episodes-per-scene 3 --no-progress >>log.txt 2>&1
run --config-name=rgb_segmentation "${tiny[@]}" cm2.segmenter.num_frames=8 cm2.segmenter.num_updates=3 cm2.segmenter.batch_size=2
run --config-name=cm2 "${tiny[@]}" cm2.data.num_episodes=2 cm2.data.every_n_steps=4 habitat_baselines.num_updates=4 \
    habitat_baselines.checkpoint_interval=2 habitat_baselines.log_interval=1
run --config-name=cm2 "${tiny[@]}" habitat_baselines.evaluate=True habitat_baselines.test_episode_count=2 \
    habitat.environment.max_episode_steps=20
cat data/cm2/cm2/tb/losses.jsonl
for f in data/cm2/cm2/eval/stats_ckpt*_val_unseen.json; do echo "$f"; cat "$f"; echo; done
