# @package _global_
# VLN-CE's metrics (habitat_extensions.task.measures) after habitat's distance_to_goal / success / spl, e.g.
#   habitat.get_config("config/vln_r2r_embedded.yaml", overrides=["+extensions=vlnce_measures"])
# Order matters: navigation_error / oracle_* need distance_to_goal, navigation_error_fallback needs
# navigation_error, safe_spl and sdtw need success, sdtw needs ndtw, pcw_steps needs pcw. ndtw reads VLN-CE's {split}_gt.json.gz ("{split}" = habitat.dataset.split).
defaults:
  - /habitat/task/measurements:
      - distance_to_goal
      - success
      - spl
      - path_length
      - steps_taken
      - navigation_error
      - navigation_error_fallback
      - oracle_navigation_error
      - oracle_success
      - safe_spl
      - ndtw
      - sdtw
      - pcw
      - pcw_steps
  - _self_

habitat:
  task:
    measurements:
      # Listing ``success`` above re-merges its structured default (0.2), so the VLN-CE value is set again here
      # (the same 3.0 as config/vln_r2r_embedded.yaml); the measures that need it follow it by interpolation.
      success:
        success_distance: 3.0
      oracle_success:
        success_distance: ${habitat.task.measurements.success.success_distance}
      ndtw:
        success_distance: ${habitat.task.measurements.success.success_distance}
        gt_path: data/datasets/R2R_VLNCE_v1-3_preprocessed/{split}/{split}_gt.json.gz
      pcw:
        threshold: 1.92
