# @package _global_
# Segmenter (chi_hat) pretraining on Matterport3D RGB frames.
defaults:
  - /mp3d/cm2
  - _self_

habitat_baselines:
  tensorboard_dir: data/cm2_mp3d/segmenter_tb

cm2:
  stage: segmenter
  segmenter:
    num_updates: 20000
    batch_size: 16
