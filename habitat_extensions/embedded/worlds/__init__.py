"""The embedded default world: procedural MP3D-like houses, a grid pathfinder, an EGL rasteriser.

Submodules: :mod:`.house` (generation, over :mod:`.model`, :mod:`.layout`, :mod:`.walls`, :mod:`.furniture`,
:mod:`.connectivity`), :mod:`.mesh` and :mod:`.scene_files` (.glb/.json I/O), :mod:`.navigation` (navigability grid, geodesics,
collision), :mod:`.renderer` (RGB / depth / instance-id rendering). The greedy shortest-path follower uses
only the Simulator API, so it lives with the task extensions (:mod:`habitat_extensions.task.follower`).
This ``__init__`` imports nothing: import the submodule that holds a name.
"""
