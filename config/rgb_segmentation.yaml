# @package _global_
# Pretraining of the RGB segmentation UNet that produces chi_hat (run before cm2.yaml):
#   python -m habitat_baselines.run --config-name=rgb_segmentation
# Collects RGB + per-pixel class frames along train reference paths, trains, writes cm2.segmenter.checkpoint.
defaults:
  - cm2
  - _self_

habitat_baselines:
  tensorboard_dir: data/cm2/segmenter_tb

cm2:
  stage: segmenter
  segmenter:
    num_frames: 2000
    num_updates: 2000
    batch_size: 8
    lr: 1.0e-3
