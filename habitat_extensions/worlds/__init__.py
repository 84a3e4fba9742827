"""The embedded default world: procedural MP3D-like houses, a grid pathfinder, an EGL rasteriser.

Submodules: :mod:`.house` (generation, .glb/.json I/O), :mod:`.navigation` (navigability grid, geodesics,
collision), :mod:`.renderer` (RGB / depth / instance-id rendering), :mod:`.follower` (greedy shortest-path
follower that uses only the Simulator API).
"""

from __future__ import annotations

from habitat_extensions.worlds.house import (
    Doorway,
    House,
    Room,
    SceneObject,
    generate_house,
    load_house,
    write_scene,
)

__all__ = ["Doorway", "House", "Room", "SceneObject", "generate_house", "load_house", "write_scene"]
