"""Habitat-lab extensions for CM2, in two products over shared facts; imports run one way, downward:

- :mod:`habitat_extensions.registration` (the top): imports both sub-packages so that everything registers;
- :mod:`habitat_extensions.embedded`: the embedded world that stands in for habitat-sim + MP3D (simulator,
  procedural houses, navigation grid, renderer, dataset generator and validator); it may use the task
  extensions (the greedy follower, the dataset checks' hook);
- :mod:`habitat_extensions.task`: the task extensions a user reuses on habitat-sim (sensors, measures,
  mapping, ground-truth maps, visualisation, waypoints, the follower, the checked ``CM2R2RVLN-v1`` loader and
  the lab sensor / measure configs); they never import :mod:`habitat_extensions.embedded`;
- the shared facts below both: :mod:`.conventions` (frames, map geometry, actions), :mod:`.semantics`
  (MPCAT40 / CM2 classes), :mod:`.text` (the tokenizer), :mod:`.io` (``.json.gz`` files, ``DatasetError``),
  :mod:`.utils` (atomic writes, config access) and :mod:`.compat` (habitat-lab import shims).
"""
