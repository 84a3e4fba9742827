# @package _global_
# habitat.Env on the embedded world: habitat's stock VLN-v0 task and R2RVLN-v1 dataset loader with the
# CM2Embedded-v0 simulator. The dataset is the generated R2R_VLNCE_v1-3_embedded (same format as VLN-CE's
# R2R_VLNCE_v1-3); for the real data set data_path to data/datasets/R2R_VLNCE_v1-3/{split}/{split}.json.gz
# and simulator.type back to Sim-v0. Build the data with:
#   python -m habitat_extensions.embedded.datasets.generate --out data
defaults:
  - /benchmark/nav: vln_r2r
  - _self_

habitat:
  simulator:
    type: CM2Embedded-v0
  dataset:
    type: R2RVLN-v1
    split: val_seen
    data_path: data/datasets/R2R_VLNCE_v1-3_embedded/{split}/{split}.json.gz
    scenes_dir: data/scene_datasets
  task:
    measurements:
      success:
        success_distance: 3.0
