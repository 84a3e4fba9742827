"""Embedded scenes: finding a ``config.scene`` on disk and the loaded scene (house, pathfinder, mesh,
semantic scene and top-down maps, built once per scene).

Scene resolution (``config.scene``): the path as given (relative to the working directory), then relative to
the repository root; a bare name ``<scene>`` is looked up as
``data/scene_datasets/cm2_embedded/<scene>/<scene>.glb``. The .json next to the .glb is what is loaded.
A ``<scene>.navmesh`` beside them (habitat-sim's, e.g. copied from the habitat-sim export) is used as
habitat-sim uses it: the agent moves on it; without one it moves on the grid's exact geometry.

Importing this module registers :func:`embedded_house_pathfinder` with the dataset checks
(:func:`habitat_extensions.task.dataset_checks.register_pathfinder_provider`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from habitat_extensions.conventions import MAX_CLIMB_M
from habitat_extensions.embedded import SIM_NAME
from habitat_extensions.embedded.semantic_scene import SemanticScene
from habitat_extensions.embedded.worlds.mesh import house_mesh
from habitat_extensions.embedded.worlds.model import House
from habitat_extensions.embedded.worlds.navigation import (
    GridPathfinder,
    NavGrid,
    SemanticTopdown,
    semantic_topdown,
)
from habitat_extensions.embedded.worlds.navmesh import DetourNavMesh
from habitat_extensions.embedded.worlds.scene_files import load_house
from habitat_extensions.task.dataset_checks import register_pathfinder_provider

EMBEDDED_SCENES_SUBDIR = "data/scene_datasets/cm2_embedded"
_REPO_ROOT = Path(__file__).resolve().parents[2]


class LoadedScene:
    """A loaded house with its pathfinder and mesh (CPU side; GL buffers live in the renderer)."""

    def __init__(
        self,
        path: Path,
        house: House,
        agent_radius: float,
        agent_height: float,
        max_climb: float = MAX_CLIMB_M,
    ) -> None:
        self.path = path
        self.house = house
        navmesh_file = path.with_suffix(".navmesh")
        self.pathfinder = GridPathfinder(
            NavGrid.from_house(
                house, agent_radius=agent_radius, agent_height=agent_height, max_climb=max_climb
            ),
            navmesh=DetourNavMesh.load(navmesh_file) if navmesh_file.is_file() else None,
        )
        self.mesh = house_mesh(house)
        self._semantic: Optional[SemanticScene] = None
        self._topdown: dict[tuple[float, float], SemanticTopdown] = {}

    @property
    def semantic_scene(self) -> SemanticScene:
        if self._semantic is None:
            self._semantic = SemanticScene(self.house)
        return self._semantic

    def topdown(self, cell_size: float, max_height: float) -> SemanticTopdown:
        key = (float(cell_size), float(max_height))
        if key not in self._topdown:
            self._topdown[key] = semantic_topdown(self.house, cell_size=cell_size, max_height=max_height)
        return self._topdown[key]


@register_pathfinder_provider
def embedded_house_pathfinder(scene_path: str) -> Optional[Any]:
    """The grid pathfinder of an embedded house (its ``.json`` beside the ``.glb``); None for other scenes."""
    house_json = Path(scene_path).with_suffix(".json")
    if not house_json.is_file():
        return None
    return GridPathfinder.from_house(load_house(house_json))


def find_embedded_scene_file(scene: str) -> Path:
    """The embedded scene file (with its .json beside it) for a ``config.scene`` string (see the module
    docstring); clear error if none exists. Not habitat's dataset rule (that is
    :func:`habitat_extensions.task.dataset_checks.dataset_scene_path`)."""
    s = str(scene)
    p = Path(s)
    cands = [p]
    if not p.is_absolute():
        cands.append(_REPO_ROOT / p)
    if p.suffix == "" and "/" not in s:
        rel = Path(EMBEDDED_SCENES_SUBDIR) / s / f"{s}.glb"
        cands += [rel, _REPO_ROOT / rel]
    for c in cands:
        if c.is_file() and (c.suffix.lower() == ".json" or c.with_suffix(".json").is_file()):
            return c
    tried = ", ".join(str(c) for c in dict.fromkeys(cands))
    raise FileNotFoundError(
        f"{SIM_NAME}: scene {s!r} not found: no scene file with its .json description at {tried}. "
        f"Generate embedded scenes with habitat_extensions.embedded.worlds.scene_files.write_scene()."
    )
