"""CM2's own lab sensor: chi_hat of the current frame from the pretrained RGB segmenter, inside the environment.

``segmented_semantics`` runs the segmenter on the RGB camera and ground-projects its per-pixel classes through
the depth camera, exactly as :class:`~cm2_habitat.observations.ObservationMapper` does in the main process. In a
VectorEnv each worker segments its own frame, so on a CPU the workers' cores do the work the main process did
alone (``cm2.segmenter.runs_in``; benchmarks/bench_collect.py). :func:`add_segmenter_sensor` adds it to a config
from ``cm2.segmenter``; a yaml adds it with ``- /habitat/task/lab_sensors: [segmented_semantics]`` and a
``checkpoint``.
"""

# No ``from __future__ import annotations``: OmegaConf reads the config dataclass's annotations at runtime.
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from gym import spaces
from habitat.config import read_write
from habitat.core.registry import registry
from habitat.core.simulator import Sensor, SensorTypes
from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from cm2_habitat.observations import (
    RGB,
    SEGMENTED_SEMANTICS,
    chi_hat_observation,
    load_segmenter,
    projection_rule,
    segmented_chi_hat,
)
from habitat_extensions.conventions import DEFAULT_MAP
from habitat_extensions.semantics import NUM_CM2_CLASSES
from habitat_extensions.task.configs import ProjectedOccupancySensorConfig
from habitat_extensions.task.mapping import GroundProjector, authors_projector, check_projection_rule
from habitat_extensions.task.sensors import GroundProjectionMixin, check_paired_cameras
from habitat_extensions.utils import config_get

_KEY = f"habitat.task.lab_sensors.{SEGMENTED_SEMANTICS}"


@dataclass
class SegmentedSemanticsSensorConfig(ProjectedOccupancySensorConfig):
    """The segmenter in ``checkpoint`` (written by the segmenter stage) on camera ``rgb_sensor_uuid``, its input
    downsampled ``input_downsample`` x, weights at ``precision`` (float32 | bfloat16 | auto), projected through
    the depth camera ``depth_sensor_uuid`` (which must pair its pixels with the RGB camera's) by the projection
    rule ``projection`` (plugin | authors: ``cm2.model.projection``, whose authors' rule ignores the height
    bands and point counts here)."""

    type: str = "SegmentedSemanticsSensor"
    rgb_sensor_uuid: str = RGB
    checkpoint: str = "data/cm2/segmenter.pth"
    precision: str = "auto"
    input_downsample: int = 1
    projection: str = "plugin"


ConfigStore.instance().store(
    package=_KEY,
    group="habitat/task/lab_sensors",
    name=SEGMENTED_SEMANTICS,
    node=SegmentedSemanticsSensorConfig,
)


@registry.register_sensor
class SegmentedSemanticsSensor(GroundProjectionMixin, Sensor):
    """chi_hat of the current frame: (S, S) uint8 CM2 class ids (0 void) of the segmenter's per-pixel
    probabilities, ground-projected (a cell's most probable class over its points, objects over free-space); by
    the authors' rule (27, S, S) uint8 quantized per-cell class histograms
    (:func:`~cm2_habitat.observations.segmented_chi_hat`)."""

    cls_uuid: str = SEGMENTED_SEMANTICS

    def __init__(self, sim: Any, config: Any, *args: Any, **kwargs: Any) -> None:
        self._sim = sim
        super().__init__(config=config)
        check_paired_cameras(sim, config, SEGMENTED_SEMANTICS, "rgb_sensor_uuid", RGB)
        # CPU: one per worker process (each worker runs one thread, cm2_habitat.envs.make_cm2_env).
        self._segmenter = load_segmenter(
            str(config.checkpoint),
            str(config_get(config, "precision", "auto")),
            torch.device("cpu"),
            setting=f"{_KEY}.checkpoint",
            precision_setting=f"{_KEY}.precision",
            hint="set it to a checkpoint the segmenter stage (--config-name=rgb_segmentation) wrote",
        )
        self._downsample = int(config_get(config, "input_downsample", 1))
        self._rule = check_projection_rule(
            str(config_get(config, "projection", "plugin")), f"{_KEY}.projection"
        )

    def _get_projector(self) -> GroundProjector:
        projector = super()._get_projector()
        if self._rule == "authors" and projector.depth_range is None:
            self._projector = projector = authors_projector(projector.camera, projector.geometry)
        return projector

    def _get_uuid(self, *args: Any, **kwargs: Any) -> str:
        return self.cls_uuid

    def _get_sensor_type(self, *args: Any, **kwargs: Any) -> SensorTypes:
        return SensorTypes.SEMANTIC

    def _get_observation_space(self, *args: Any, **kwargs: Any) -> spaces.Box:
        s = int(config_get(self.config, "map_size", DEFAULT_MAP.size))
        if str(config_get(self.config, "projection", "plugin")) == "authors":
            return spaces.Box(low=0, high=255, shape=(NUM_CM2_CLASSES, s, s), dtype=np.uint8)
        return spaces.Box(low=0, high=NUM_CM2_CLASSES - 1, shape=(s, s), dtype=np.uint8)

    @torch.no_grad()
    def get_observation(self, observations: dict, *args: Any, **kwargs: Any) -> np.ndarray:
        uuid = config_get(self.config, "rgb_sensor_uuid", RGB)
        if uuid not in observations:
            raise KeyError(f"no {uuid!r} observation: {SEGMENTED_SEMANTICS} needs that RGB camera")
        rgb = torch.as_tensor(np.asarray(observations[uuid])[None, ..., :3])  # (1, H, W, 3) uint8
        projector, depth = self._get_projector(), self._depth(observations)
        points = projector.points(depth)
        chi = segmented_chi_hat(self._segmenter, projector, rgb, depth, points, self._downsample, self._rule)
        return chi[0].numpy()


def add_segmenter_sensor(config: Any) -> Any:
    """``config`` (a full config with ``cm2``) with the ``segmented_semantics`` lab sensor when chi_hat comes
    from the env workers (:func:`~cm2_habitat.observations.chi_hat_observation`); its segmenter, precision,
    downsampling and map geometry are ``cm2``'s (a yaml's own node keeps its other settings, e.g. the camera
    uuids). Otherwise ``config`` unchanged."""
    if chi_hat_observation(config.cm2) != SEGMENTED_SEMANTICS:
        return config
    cm2 = config.cm2
    from_cm2 = {
        "map_size": int(cm2.model.map_size),
        "cell_size": float(cm2.model.cell_size),
        "checkpoint": str(cm2.segmenter.checkpoint),
        "precision": str(cm2.eval.precision),
        "input_downsample": int(cm2.segmenter.input_downsample),
        "projection": projection_rule(cm2),
    }
    cfg = config.copy()
    with read_write(cfg):
        sensors = cfg.habitat.task.lab_sensors
        node = sensors.get(SEGMENTED_SEMANTICS) or OmegaConf.structured(SegmentedSemanticsSensorConfig)
        sensors[SEGMENTED_SEMANTICS] = OmegaConf.merge(node, from_cm2)
    return cfg


__all__ = ["SegmentedSemanticsSensor", "SegmentedSemanticsSensorConfig", "add_segmenter_sensor"]
