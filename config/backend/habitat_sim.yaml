# @package _global_
# The embedded world's houses and episodes on habitat-sim: Sim-v0 loads the houses the dataset generator exported
# as MP3D scans (data/scene_datasets_habitat_sim/cm2_embedded/<scan>/<scan>.glb, .house, _semantic.ply, .navmesh).
#   python -m habitat_baselines.run --config-name=cm2 +backend=habitat_sim
# config/mp3d/ differs from this only in its data paths (and the text encoder / budget).
habitat:
  simulator:
    type: Sim-v0
    # The scan's own navmesh (habitat-lab would otherwise recompute one from the render mesh at load).
    default_agent_navmesh: false
  dataset:
    scenes_dir: data/scene_datasets_habitat_sim
