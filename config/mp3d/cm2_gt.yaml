# @package _global_
# CM2-GT on Matterport3D (ground-truth egocentric semantic maps as input).
defaults:
  - /mp3d/cm2
  - _self_

cm2:
  model:
    variant: cm2_gt
