# @package _global_
# CM2-GT: path prediction from the ground-truth egocentric semantic map (no map predictor, no segmenter).
defaults:
  - cm2
  - _self_

cm2:
  model:
    variant: cm2_gt
