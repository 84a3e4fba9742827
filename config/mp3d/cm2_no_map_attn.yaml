# @package _global_
# CM2-w/o-MapAttn on Matterport3D.
defaults:
  - /mp3d/cm2
  - _self_

habitat_baselines:
  checkpoint_folder: data/cm2_mp3d/no_map_attn/checkpoints
  eval_ckpt_path_dir: data/cm2_mp3d/no_map_attn/checkpoints
  tensorboard_dir: data/cm2_mp3d/no_map_attn/tb
  video_dir: data/cm2_mp3d/no_map_attn/videos

cm2:
  model:
    use_map_attention: false
  data:
    store_path: data/cm2_mp3d/cm2/train_lmdb
  eval:
    output_dir: data/cm2_mp3d/no_map_attn/eval
  inference:
    predictions_file: data/cm2_mp3d/no_map_attn/predictions_{split}.json
