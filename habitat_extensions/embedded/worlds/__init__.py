"""The embedded default world: procedural MP3D-like houses, a grid pathfinder, an EGL rasteriser.

Submodules: :mod:`.house` (generation, over :mod:`.model`, :mod:`.layout`, :mod:`.walls`, :mod:`.furniture`,
:mod:`.connectivity`), :mod:`.mesh` and :mod:`.scene_files` (.glb/.json I/O), :mod:`.navigation` (navigability grid, geodesics,
collision), :mod:`.renderer` (RGB / depth / instance-id rendering). The greedy shortest-path follower uses
only the Simulator API, so it lives with the task extensions (:mod:`habitat_extensions.task.follower`).
"""

from __future__ import annotations

from habitat_extensions.embedded.worlds.house import generate_house
from habitat_extensions.embedded.worlds.model import Doorway, House, Room, SceneObject
from habitat_extensions.embedded.worlds.scene_files import load_house, write_scene

__all__ = ["Doorway", "House", "Room", "SceneObject", "generate_house", "load_house", "write_scene"]
