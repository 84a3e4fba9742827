"""The embedded simulator's cameras: RGB, depth and semantic sensors registered with habitat (their
observations come from :class:`~habitat_extensions.embedded.simulator.EmbeddedSimulator`'s renderer), and the
habitat-sim sensor types of habitat's configs they stand in for."""

from __future__ import annotations

from typing import Any

import numpy as np
from gym import spaces
from habitat.core.registry import registry
from habitat.core.simulator import DepthSensor, RGBSensor, SemanticSensor
from omegaconf import DictConfig


class _EmbeddedCameraMixin:
    config: DictConfig

    def _hw(self) -> tuple[int, int]:
        return int(self.config.height), int(self.config.width)


@registry.register_sensor(name="CM2EmbeddedRGBSensor")
class EmbeddedRGBSensor(RGBSensor, _EmbeddedCameraMixin):
    """RGB camera: uint8 (H, W, 3), as ``HabitatSimRGBSensor``."""

    def __init__(self, config: DictConfig) -> None:
        super().__init__(config=config)

    def _get_observation_space(self, *args: Any, **kwargs: Any) -> spaces.Box:
        return spaces.Box(low=0, high=255, shape=(*self._hw(), 3), dtype=np.uint8)

    def get_observation(self, sim_obs: dict[str, Any]) -> np.ndarray:
        return sim_obs[self.uuid][:, :, :3]


@registry.register_sensor(name="CM2EmbeddedDepthSensor")
class EmbeddedDepthSensor(DepthSensor, _EmbeddedCameraMixin):
    """z-depth float32 (H, W, 1), clipped to [min_depth, max_depth], normalised if configured."""

    def __init__(self, config: DictConfig) -> None:
        self.min_depth_value = float(config.min_depth)
        self.max_depth_value = float(config.max_depth)
        self.normalize_depth = bool(config.normalize_depth)
        super().__init__(config=config)

    def _get_observation_space(self, *args: Any, **kwargs: Any) -> spaces.Box:
        lo, hi = (0.0, 1.0) if self.normalize_depth else (self.min_depth_value, self.max_depth_value)
        return spaces.Box(low=lo, high=hi, shape=(*self._hw(), 1), dtype=np.float32)

    def get_observation(self, sim_obs: dict[str, Any]) -> np.ndarray:
        obs = np.clip(sim_obs[self.uuid], self.min_depth_value, self.max_depth_value)[:, :, None]
        if self.normalize_depth:
            obs = (obs - self.min_depth_value) / (self.max_depth_value - self.min_depth_value)
        return obs


@registry.register_sensor(name="CM2EmbeddedSemanticSensor")
class EmbeddedSemanticSensor(SemanticSensor, _EmbeddedCameraMixin):
    """Instance ids int32 (H, W, 1) (0 = nothing); map them with ``semantic_annotations()``."""

    def __init__(self, config: DictConfig) -> None:
        super().__init__(config=config)

    def _get_observation_space(self, *args: Any, **kwargs: Any) -> spaces.Box:
        return spaces.Box(
            low=np.iinfo(np.uint32).min, high=np.iinfo(np.uint32).max, shape=(*self._hw(), 1), dtype=np.int32
        )

    def get_observation(self, sim_obs: dict[str, Any]) -> np.ndarray:
        return sim_obs[self.uuid][:, :, None]


# The stock habitat-sim sensor types of habitat's configs -> ours.
SENSOR_TYPE_MAP: dict[str, type] = {
    "HabitatSimRGBSensor": EmbeddedRGBSensor,
    "HabitatSimDepthSensor": EmbeddedDepthSensor,
    "HabitatSimSemanticSensor": EmbeddedSemanticSensor,
    "CM2EmbeddedRGBSensor": EmbeddedRGBSensor,
    "CM2EmbeddedDepthSensor": EmbeddedDepthSensor,
    "CM2EmbeddedSemanticSensor": EmbeddedSemanticSensor,
}
# What the renderer draws for each camera type: 0 RGB, 1 depth, 2 instance ids.
SENSOR_KIND = {EmbeddedRGBSensor: 0, EmbeddedDepthSensor: 1, EmbeddedSemanticSensor: 2}
