"""The embedded default world: procedural MP3D-like houses, a grid pathfinder, an EGL rasteriser.

Submodules: :mod:`.house` (generation, .glb/.json I/O), :mod:`.navigation` (navigability grid, geodesics,
collision), :mod:`.renderer` (RGB / depth / instance-id rendering). The greedy shortest-path follower uses
only the Simulator API, so it lives with the task extensions (:mod:`habitat_extensions.task.follower`).
"""

from __future__ import annotations

from habitat_extensions.embedded.worlds.house import (
    Doorway,
    House,
    Room,
    SceneObject,
    generate_house,
    load_house,
    write_scene,
)

__all__ = ["Doorway", "House", "Room", "SceneObject", "generate_house", "load_house", "write_scene"]
