"""The embedded world: what stands in for habitat-sim + MP3D when neither is installed.

- :mod:`.simulator`: ``CM2Embedded-v0``, a habitat ``Simulator`` over procedural houses, with its parts:
  :mod:`.cameras` (RGB / depth / semantic sensors), :mod:`.agent` (agent state), :mod:`.semantic_scene`
  (habitat-sim's semantic scene API) and :mod:`.scenes` (scene look-up, the loaded scene);
- :mod:`.worlds`: the houses (generation, ``.glb`` / ``.json`` I/O), the navigability grid and the renderer;
- :mod:`.datasets`: the R2R-VLNCE dataset generator, its instruction templates and the command-line validator.

Nothing in :mod:`habitat_extensions.task` imports this package: the task extensions run on habitat-sim as
they are. The one link runs upward through a hook: :mod:`.scenes` registers the embedded houses' pathfinders
with :func:`habitat_extensions.task.dataset_checks.register_pathfinder_provider` when it is imported (the
simulator, the generator and the validator import it), so the checked dataset loader (``CM2R2RVLN-v1``) checks
navigability on embedded scenes. This ``__init__`` imports nothing: importing a submodule loads only what that
submodule needs.
"""

SIM_NAME = "CM2Embedded-v0"  # the embedded simulator's name in habitat's registry (habitat.simulator.type)
