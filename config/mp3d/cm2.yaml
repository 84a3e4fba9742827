# @package _global_
# CM2 on Matterport3D with habitat-sim (Sim-v0), VLN-CE's data layout:
#   data/datasets/R2R_VLNCE_v1-3_preprocessed/{split}/{split}.json.gz (+ {split}_gt.json.gz)
#   data/scene_datasets/mp3d/<scene>/<scene>.glb
# In order (docs/gpus.md):
#   python -m habitat_baselines.run --config-name=mp3d/rgb_segmentation           # segmenter (chi_hat), one GPU
#   python -m habitat_baselines.run --config-name=mp3d/cm2 cm2.stage=collect      # the sample store, one GPU
#   torchrun --nproc_per_node=<gpus> -m habitat_baselines.run --config-name=mp3d/cm2 cm2.stage=train
# (the default stage, cm2, collects what is missing on rank 0 while the other ranks wait, then trains).
# The embedded pipeline on habitat-sim (+backend=habitat_sim: Sim-v0, each scan's own .navmesh) with MP3D's data
# paths and the paper's scale: faithful preset, BERT, 8 environments, 700K samples on any number of GPUs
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
  num_updates: -1  # the length is cm2.train.num_samples

cm2:
  model:
    preset: faithful  # ResNet18 UNets, 4 x 8-head attention (docs/fidelity.md); cm2.model.imagenet_weights=<file>
    text_encoder_name_or_path: bert-base-uncased  # paper (d' = 768); needs a local copy (HF cache)
  train:
    # The paper's ~700K samples, over all ranks: 87,500 updates of batch 8 on one GPU, 10,938 on 8.
    num_samples: 700000
    # Loader processes per rank (compact uint8 batches, pinned on a GPU): one CPU core makes ~700 samples/s of
    # 192 x 192 maps (benchmarks/bench_loader.py); a GPU's update may be faster.
    num_workers: 4
  data:
    store_path: data/cm2_mp3d/${cm2.model.variant}/train_lmdb
    lmdb_map_size_gb: 8.0
    # CM2-GT's replayed reference poses: replayed once (rank 0 under torchrun), then read by every rank and restart.
    ground_truth_cache: data/cm2_mp3d/ground_truth_cache
    # VLN-CE's reference actions were recorded with habitat-sim 0.1.x: an episode whose replay leaves its recorded
    # path by more than 1 cm here is left out of CM2-GT's samples (and counted in the log) instead of stopping the run.
    off_path_episodes: skip
  segmenter:
    # The authors' ResNet18 UNet (docs/fidelity.md, "The segmenter"); cm2.segmenter.pretrained=<torchvision
    # resnet18 .pth> starts it from ImageNet as they do.
    architecture: resnet18
    checkpoint: data/cm2_mp3d/segmenter.pth
    frames_path: data/cm2_mp3d/frames_lmdb
    num_frames: 20000
  eval:
    output_dir: data/cm2_mp3d/${cm2.model.variant}/eval
  inference:
    predictions_file: data/cm2_mp3d/${cm2.model.variant}/predictions_{split}.json
