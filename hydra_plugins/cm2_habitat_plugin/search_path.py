"""Adds habitat-lab's and cm2-habitat's yaml configs to hydra's search path and runs our registrations."""

from __future__ import annotations

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin


class CM2HabitatSearchPathPlugin(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        # Imported here, not at module top: hydra imports plugins while habitat is half-initialised.
        from cm2_habitat.registration import config_dir, register_all

        register_all()
        search_path.append(provider="cm2_habitat", path=f"file://{config_dir()}")
        search_path.append(provider="habitat", path="pkg://habitat/config/")
