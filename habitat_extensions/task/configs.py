"""Structured configs (hydra ConfigStore) of the lab sensors and measures in :mod:`habitat_extensions.task.sensors`
and :mod:`habitat_extensions.task.measures`, stored next to habitat's own so that a yaml or an override adds them:

    defaults:
      - /habitat/task/lab_sensors: [projected_occupancy, relative_pose]
      - /habitat/task/measurements: [path_length, oracle_success, ndtw, sdtw]

or ``+habitat/task/lab_sensors@habitat.task.lab_sensors.projected_occupancy=projected_occupancy``.
Importing this module registers them (idempotent); it imports the sensors and measures too.
"""

# No ``from __future__ import annotations``: OmegaConf reads these annotations as real types.
from dataclasses import dataclass
from typing import Optional

from habitat.config.default_structured_configs import LabSensorConfig, MeasurementConfig
from hydra.core.config_store import ConfigStore

import habitat_extensions.task.measures
import habitat_extensions.task.sensors  # noqa: F401  (registers the sensors)
from habitat_extensions.conventions import DEFAULT_MAP, NUM_WAYPOINTS, PCW_THRESHOLD_M
from habitat_extensions.task.mapping import HeightBands
from habitat_extensions.text import EMBEDDED_TEXT_MODEL

_BANDS = HeightBands()


# ----------------------------------------------------------------------------------------------- sensors
@dataclass
class _MapGeometryConfig(LabSensorConfig):
    """The egocentric map geometry (one default: ``habitat_extensions.conventions.DEFAULT_MAP``)."""

    map_size: int = DEFAULT_MAP.size
    cell_size: float = DEFAULT_MAP.cell_size


@dataclass
class _MapSensorConfig(_MapGeometryConfig):
    """Egocentric map geometry and the height bands (metres above the agent's floor)."""

    floor_min_height: float = _BANDS.floor_min
    obstacle_min_height: float = _BANDS.obstacle_min
    obstacle_max_height: float = _BANDS.obstacle_max


@dataclass
class ProjectedOccupancySensorConfig(_MapSensorConfig):
    """o_t of the current frame, from the simulator depth sensor ``depth_sensor_uuid`` (intrinsics from its
    config). A class needs ``min_*_points`` projected points in a cell."""

    type: str = "ProjectedOccupancySensor"
    depth_sensor_uuid: str = "depth"
    min_floor_points: int = 1
    min_obstacle_points: int = 1


@dataclass
class ProjectedSemanticsSensorConfig(ProjectedOccupancySensorConfig):
    """The semantic sensor ``semantic_sensor_uuid`` (instance ids) projected through the depth sensor."""

    type: str = "ProjectedSemanticsSensor"
    semantic_sensor_uuid: str = "semantic"


@dataclass
class GTSemanticMapSensorConfig(_MapSensorConfig):
    """Egocentric crop of the ground-truth semantic map; habitat-sim maps are cached in ``cache_dir``
    (null: memory only)."""

    type: str = "GTSemanticMapSensor"
    cache_dir: Optional[str] = "data/gt_maps"


@dataclass
class GTOccupancyMapSensorConfig(GTSemanticMapSensorConfig):
    type: str = "GTOccupancyMapSensor"


@dataclass
class RelativePoseSensorConfig(LabSensorConfig):
    type: str = "RelativePoseSensor"


@dataclass
class InstructionTokensSensorConfig(LabSensorConfig):
    """Tokenizer (text.load_tokenizer name or local path) and the fixed token length.

    128 covers R2R instructions (~29 words on average, WordPiece adds ~30%; the longest few hundred are
    truncated) at 2 KB per step of rollout storage; the [CLS] ... [SEP] framing is kept when truncating."""

    type: str = "InstructionTokensSensor"
    tokenizer: str = EMBEDDED_TEXT_MODEL
    max_length: int = 128


@dataclass
class ReferenceWaypointsSensorConfig(_MapGeometryConfig):
    type: str = "ReferenceWaypointsSensor"
    num_waypoints: int = NUM_WAYPOINTS


# ---------------------------------------------------------------------------------------------- measures
@dataclass
class PathLengthMeasurementConfig(MeasurementConfig):
    type: str = "PathLength"


@dataclass
class StepsTakenMeasurementConfig(MeasurementConfig):
    type: str = "StepsTaken"


@dataclass
class NavigationErrorMeasurementConfig(MeasurementConfig):
    """Needs habitat's distance_to_goal before it."""

    type: str = "NavigationError"


@dataclass
class NavigationErrorFallbackMeasurementConfig(MeasurementConfig):
    """1 where navigation_error is the straight-line fallback (unreachable goal); needs navigation_error."""

    type: str = "NavigationErrorFallback"


@dataclass
class OracleNavigationErrorMeasurementConfig(MeasurementConfig):
    type: str = "OracleNavigationError"


# The success distance of the measures that need one follows habitat's success measure (one value to set);
# a task without a success measure gets conventions.SUCCESS_DISTANCE_M (measures._measure_setting).
_SUCCESS_DISTANCE = "${habitat.task.measurements.success.success_distance}"


@dataclass
class OracleSuccessMeasurementConfig(MeasurementConfig):
    """Geodesic, like habitat's success (needs distance_to_goal)."""

    type: str = "OracleSuccess"
    success_distance: float = _SUCCESS_DISTANCE  # type: ignore[assignment]


@dataclass
class SafeSPLMeasurementConfig(MeasurementConfig):
    """Needs habitat's distance_to_goal and success before it."""

    type: str = "SafeSPL"


@dataclass
class NDTWMeasurementConfig(MeasurementConfig):
    """``gt_path`` ("{split}" is formatted with ``split``, by default the dataset's split)."""

    type: str = "NDTW"
    success_distance: float = _SUCCESS_DISTANCE  # type: ignore[assignment]
    gt_path: str = "data/datasets/R2R_VLNCE_v1-3_preprocessed/{split}/{split}_gt.json.gz"
    split: str = "${habitat.dataset.split}"
    fallback_to_reference_path: bool = True


@dataclass
class SDTWMeasurementConfig(MeasurementConfig):
    """Needs ndtw and habitat's success before it."""

    type: str = "SDTW"


@dataclass
class PCWMeasurementConfig(MeasurementConfig):
    type: str = "PCW"
    threshold: float = PCW_THRESHOLD_M


@dataclass
class PCWStepsMeasurementConfig(MeasurementConfig):
    type: str = "PCWSteps"


LAB_SENSOR_CONFIGS: dict = {
    "projected_occupancy": ProjectedOccupancySensorConfig,
    "projected_semantics": ProjectedSemanticsSensorConfig,
    "gt_semantic_map": GTSemanticMapSensorConfig,
    "gt_occupancy_map": GTOccupancyMapSensorConfig,
    "relative_pose": RelativePoseSensorConfig,
    "instruction_tokens": InstructionTokensSensorConfig,
    "reference_waypoints": ReferenceWaypointsSensorConfig,
}
MEASUREMENT_CONFIGS: dict = {
    "path_length": PathLengthMeasurementConfig,
    "steps_taken": StepsTakenMeasurementConfig,
    "navigation_error": NavigationErrorMeasurementConfig,
    "navigation_error_fallback": NavigationErrorFallbackMeasurementConfig,
    "oracle_navigation_error": OracleNavigationErrorMeasurementConfig,
    "oracle_success": OracleSuccessMeasurementConfig,
    "safe_spl": SafeSPLMeasurementConfig,
    "ndtw": NDTWMeasurementConfig,
    "sdtw": SDTWMeasurementConfig,
    "pcw": PCWMeasurementConfig,
    "pcw_steps": PCWStepsMeasurementConfig,
}


def register_configs() -> None:
    """Store every config in hydra's ConfigStore (re-storing is harmless)."""
    cs = ConfigStore.instance()
    for key, node in LAB_SENSOR_CONFIGS.items():
        cs.store(
            package=f"habitat.task.lab_sensors.{key}", group="habitat/task/lab_sensors", name=key, node=node
        )
    for key, node in MEASUREMENT_CONFIGS.items():
        cs.store(
            package=f"habitat.task.measurements.{key}", group="habitat/task/measurements", name=key, node=node
        )


register_configs()
