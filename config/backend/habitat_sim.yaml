# @package _global_
# The embedded world's houses and episodes on habitat-sim: Sim-v0 loads the houses the dataset generator exported
# as MP3D scans (data/scene_datasets_habitat_sim/cm2_embedded/<scan>/<scan>.glb, .house, _semantic.ply, .navmesh).
#   python -m habitat_baselines.run --config-name=cm2 +backend=habitat_sim
# config/mp3d/ builds on this and differs only in its data paths and the paper's scale (tests/test_trainer_configs.py).
habitat:
  simulator:
    type: Sim-v0
    # The scan's own navmesh (VLN-CE's episodes were built on MP3D's). habitat-lab's default recomputes one from the
    # render mesh at load (0.2 m voxel height: agents stand 0.2 m up, furniture tops walkable).
    default_agent_navmesh: false
  dataset:
    scenes_dir: data/scene_datasets_habitat_sim
