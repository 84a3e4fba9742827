"""Hydra discovers this plugin (``hydra_plugins`` namespace) in every hydra app, ``habitat_baselines.run`` included."""

from hydra_plugins.cm2_habitat_plugin.search_path import CM2HabitatSearchPathPlugin

__all__ = ["CM2HabitatSearchPathPlugin"]
