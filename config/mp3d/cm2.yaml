# @package _global_
# CM2 on Matterport3D with habitat-sim (Sim-v0), VLN-CE's data layout:
#   data/datasets/R2R_VLNCE_v1-3_preprocessed/{split}/{split}.json.gz (+ {split}_gt.json.gz)
#   data/scene_datasets/mp3d/<scene>/<scene>.glb
#   python -m habitat_baselines.run --config-name=mp3d/cm2
# The embedded pipeline on habitat-sim (+backend=habitat_sim: Sim-v0, each scan's own .navmesh) with MP3D's data
# paths and the paper's scale: faithful preset, BERT, 8 environments, ~700K samples
# (tests/test_trainer_configs.py checks that nothing else differs).
defaults:
  - /cm2
  - /backend: habitat_sim
  - _self_

habitat:
  dataset:
    type: CM2R2RVLN-v1  # R2RVLN-v1 with the dataset checks at load time
    data_path: data/datasets/R2R_VLNCE_v1-3_preprocessed/{split}/{split}.json.gz
    scenes_dir: data/scene_datasets
  task:
    measurements:
      ndtw:
        gt_path: data/datasets/R2R_VLNCE_v1-3_preprocessed/{split}/{split}_gt.json.gz

habitat_baselines:
  num_environments: 8
  checkpoint_folder: data/cm2_mp3d/${cm2.model.variant}/checkpoints
  eval_ckpt_path_dir: data/cm2_mp3d/${cm2.model.variant}/checkpoints
  tensorboard_dir: data/cm2_mp3d/${cm2.model.variant}/tb
  video_dir: data/cm2_mp3d/${cm2.model.variant}/videos
  num_updates: 90000  # ~700K samples seen once at batch 8

cm2:
  model:
    preset: faithful  # ResNet18 UNets, 4 x 8-head attention (docs/fidelity.md); cm2.model.imagenet_weights=<file>
    text_encoder_name_or_path: bert-base-uncased  # paper (d' = 768); needs a local copy (HF cache)
  data:
    store_path: data/cm2_mp3d/${cm2.model.variant}/train_lmdb
    lmdb_map_size_gb: 8.0
  segmenter:
    checkpoint: data/cm2_mp3d/segmenter.pth
    frames_path: data/cm2_mp3d/frames_lmdb
    num_frames: 20000
  eval:
    output_dir: data/cm2_mp3d/${cm2.model.variant}/eval
  inference:
    predictions_file: data/cm2_mp3d/${cm2.model.variant}/predictions_{split}.json
