#!/usr/bin/env bash
# An interim look at a large-budget CM2-GT checkpoint while its training goes on: N val_unseen episodes spread
# over the split's houses (from the large evaluation subset), at the 500-step budget, with the shuffled-
# instruction control on the same episodes; then their numbers (scripts/large_interim_summary.py:
# results/large/interim_cm2_gt_<samples>k.json).
#   bash scripts/large_interim_eval.sh CHECKPOINT [N=60]
# Pause the training meanwhile (kill -STOP) if both cores should go to the evaluation.
set -euo pipefail
cd "$(dirname "$0")/.."
L="${CM2_LARGE_WORK:-$HOME/.cache/cm2-habitat/large}"
I="$L/interim"
ckpt="$1"; n="${2:-60}"
subset=$(ls -d "$L"/work/eval_subset-*/ | head -1)
.venv/bin/python scripts/large_interim_subset.py "$subset" "$I" "$n"
for kind in subset subset_shuffled; do
    out="$I/eval_$(basename "$ckpt" .pth)_$kind"
    .venv/bin/python -m habitat_baselines.run --config-name=cm2_gt \
        "habitat.dataset.data_path='$I/$kind/{split}/{split}.json.gz'" \
        "habitat.dataset.scenes_dir=$L/data/scene_datasets" \
        "habitat.task.measurements.ndtw.gt_path='$I/$kind/{split}/{split}_gt.json.gz'" \
        "habitat.task.lab_sensors.gt_semantic_map.cache_dir=$L/data/gt_maps" \
        "habitat.task.lab_sensors.gt_occupancy_map.cache_dir=$L/data/gt_maps" \
        habitat.seed=0 cm2.seed=0 habitat_baselines.num_environments=2 cm2.segmenter.input_downsample=2 \
        habitat_baselines.evaluate=True "habitat_baselines.eval_ckpt_path_dir=$ckpt" \
        habitat_baselines.eval.split=val_unseen habitat_baselines.test_episode_count=-1 \
        "cm2.eval.output_dir=$out" "habitat_baselines.tensorboard_dir=$out/tb" \
        "habitat_baselines.video_dir=$out/videos" habitat.environment.max_episode_steps=500 \
        >"$out.log" 2>&1
done
.venv/bin/python scripts/large_interim_summary.py "$ckpt"
