# @package _global_
# Smoke config for the registration path: habitat's stock VLN-CE R2R benchmark with the cm2 trainer.
defaults:
  - /benchmark/nav: vln_r2r
  - /habitat_baselines: habitat_baselines_rl_config_base
  - _self_

habitat_baselines:
  trainer_name: cm2
