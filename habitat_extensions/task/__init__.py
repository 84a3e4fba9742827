"""The task extensions: what a user reuses on habitat-sim (no import of :mod:`habitat_extensions.embedded`).

:mod:`.sensors` and :mod:`.measures` (registered with habitat's registry; their structured configs in
:mod:`.configs`), :mod:`.mapping` (ground projection, global map), :mod:`.poses` (agent and episode poses),
:mod:`.gt_maps` (ground-truth semantic maps from a simulator's scene), :mod:`.visualization`,
:mod:`.waypoints`, :mod:`.follower` (greedy shortest-path follower over the Simulator API), :mod:`.dataset`
(the checked ``CM2R2RVLN-v1`` loader) and :mod:`.dataset_checks` (its structural checks and the pathfinder
hook the embedded world fills in).
"""
