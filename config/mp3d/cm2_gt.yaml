# @package _global_
# CM2-GT on Matterport3D (ground-truth egocentric semantic maps as input).
defaults:
  - /mp3d/cm2
  - _self_

cm2:
  model:
    variant: cm2_gt
  train:
    num_samples: 500000  # the paper's ~500K samples for CM2-GT (62,500 updates of batch 8 on one GPU)
