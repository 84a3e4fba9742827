# @package _global_
# CM2-w/o-MapAttn ablation: the map predictor ignores the instruction.
defaults:
  - cm2
  - _self_

habitat_baselines:
  checkpoint_folder: data/cm2/no_map_attn/checkpoints
  eval_ckpt_path_dir: data/cm2/no_map_attn/checkpoints
  tensorboard_dir: data/cm2/no_map_attn/tb
  video_dir: data/cm2/no_map_attn/videos

cm2:
  model:
    use_map_attention: false
  data:
    store_path: data/cm2/cm2/train_lmdb  # same training data as CM2
  eval:
    output_dir: data/cm2/no_map_attn/eval
  inference:
    predictions_file: data/cm2/no_map_attn/predictions_{split}.json
