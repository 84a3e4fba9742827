"""Adds cm2-habitat's yaml configs (and habitat-lab's) to hydra's search path and runs our registrations."""

from __future__ import annotations

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

HABITAT_CONFIGS = "pkg://habitat.config"


class CM2HabitatSearchPathPlugin(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        # Imported here, not at module top: hydra imports plugins while habitat is half-initialised.
        from cm2_habitat.registration import config_dir, register_all

        register_all()
        known = {element.path for element in search_path.get_path()}
        ours = f"file://{config_dir()}"
        if ours not in known:
            search_path.append(provider="cm2_habitat", path=ours)
        if HABITAT_CONFIGS not in known:  # habitat's own plugin adds it under habitat_baselines.run
            search_path.append(provider="habitat", path=HABITAT_CONFIGS)
