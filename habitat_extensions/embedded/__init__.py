"""The embedded world: what stands in for habitat-sim + MP3D when neither is installed.

- :mod:`.simulator`: ``CM2Embedded-v0``, a habitat ``Simulator`` over procedural houses, with its parts:
  :mod:`.cameras` (RGB / depth / semantic sensors), :mod:`.agent` (agent state), :mod:`.semantic_scene`
  (habitat-sim's semantic scene API) and :mod:`.scenes` (scene look-up, the loaded scene);
- :mod:`.worlds`: the houses (generation, ``.glb`` / ``.json`` I/O), the navigability grid and the renderer;
- :mod:`.datasets`: the R2R-VLNCE dataset generator, its instruction templates and the command-line validator.

Nothing in :mod:`habitat_extensions.task` imports this package: the task extensions run on habitat-sim as
they are. The one link runs upward through a hook: importing this package registers the embedded houses'
pathfinders with :func:`habitat_extensions.task.dataset_checks.register_pathfinder_provider`, so the checked
dataset loader (``CM2R2RVLN-v1``) checks navigability on embedded scenes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from habitat_extensions.task.dataset_checks import register_pathfinder_provider

SIM_NAME = "CM2Embedded-v0"  # the embedded simulator's name in habitat's registry (habitat.simulator.type)


@register_pathfinder_provider
def embedded_house_pathfinder(scene_path: str) -> Optional[Any]:
    """The grid pathfinder of an embedded house (its ``.json`` beside the ``.glb``); None for other scenes."""
    house_json = Path(scene_path).with_suffix(".json")
    if not house_json.is_file():
        return None
    from habitat_extensions.embedded.datasets import _world  # the house modules load only when needed

    return _world.make_pathfinder(_world.load_house_file(house_json))
