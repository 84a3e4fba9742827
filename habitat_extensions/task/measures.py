"""VLN-CE measures for habitat-lab (registered; configs in :mod:`habitat_extensions.task.configs`).

Definitions follow VLN-CE (Krantz et al. 2020) and Ilharco et al. 2019 (nDTW / SDTW). habitat's own
``distance_to_goal`` (NE at the episode end), ``success`` (set ``success_distance: 3.0``) and ``spl`` are reused;
``safe_spl`` and ``navigation_error`` are their NaN/inf-guarded variants (habitat's SPL is 0/0 = NaN when the
start is on the goal, and inf/inf = NaN when the goal is unreachable, problems VLN-CE users report).

Unreachable goals (geodesic distance_to_goal inf / NaN): ``navigation_error`` and ``oracle_navigation_error``
stay finite for averaging by falling back to the straight-line distance, and say so: the
``navigation_error_fallback`` measure is 1 when the current NE is such a fallback (``NavigationError.fallback``
likewise). ``oracle_success`` uses the geodesic only, like habitat's ``success``: an agent behind a wall,
closer than ``success_distance`` in a straight line, is no oracle success. ``success_distance`` of
oracle_success and ndtw defaults to ``${habitat.task.measurements.success.success_distance}``.

Differences to VLN-CE worth knowing: nDTW/SDTW use an exact DTW (O(n m) dynamic programming), not fastdtw
(VLN-CE's default, an approximation with radius 1 that can *overestimate* the DTW distance, i.e.
underestimate nDTW); on short paths the two agree, on long ones exact DTW gives nDTW >= fastdtw's.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Optional

import numpy as np
from habitat.core.embodied_task import Measure
from habitat.core.registry import registry

from habitat_extensions.conventions import PCW_THRESHOLD_M, SUCCESS_DISTANCE_M
from habitat_extensions.io import read_json_gz
from habitat_extensions.task.waypoints import sample_path_waypoints
from habitat_extensions.utils import config_get

logger = logging.getLogger(__name__)

DISTANCE_TO_GOAL = "distance_to_goal"
SUCCESS = "success"


def _finite(value: Any, fallback: float = 0.0) -> float:
    value = float(value)
    return value if math.isfinite(value) else fallback


def _agent_position(sim: Any) -> np.ndarray:
    return np.asarray(sim.get_agent_state().position, dtype=np.float64)


# ----------------------------------------------------------------------------------------------------------
# DTW
# ----------------------------------------------------------------------------------------------------------
def dtw_distance(query: np.ndarray, reference: np.ndarray) -> float:
    """Exact dynamic-time-warping distance between point sequences (n, D) and (m, D), Euclidean cost.

    D[i, j] = d(q_i, r_j) + min(D[i-1, j], D[i, j-1], D[i-1, j-1]); O(n m) time, rows vectorised: the
    horizontal dependency D[i, j-1] is a running minimum, solved per row with a cumulative-sum trick
    (``np.minimum.accumulate`` over D[i, j] - C[i, j] where C is the row's cumulative cost).
    """
    q = np.asarray(query, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64)
    if len(q) == 0 or len(r) == 0:
        return math.inf
    cost = np.linalg.norm(q[:, None, :] - r[None, :, :], axis=-1)  # (n, m)
    previous = np.cumsum(cost[0])  # the first row can only come from the left
    for i in range(1, len(q)):
        row_cost = cost[i]
        # Best of coming from above (i-1, j) or the diagonal (i-1, j-1), before horizontal moves.
        vertical = np.minimum(previous, np.concatenate([[math.inf], previous[:-1]])) + row_cost
        # Horizontal moves: D[j] = min(vertical[j], D[j-1] + cost[j]). With S = cumsum(cost),
        # D[j] = S[j] + min_{k <= j}(vertical[k] - S[k]).
        cumulative = np.cumsum(row_cost)
        previous = cumulative + np.minimum.accumulate(vertical - cumulative)
    return float(previous[-1])


def ndtw(path: np.ndarray, reference: np.ndarray, threshold: float = SUCCESS_DISTANCE_M) -> float:
    """nDTW = exp(-DTW(path, reference) / (len(reference) * threshold)) (Ilharco et al. 2019, as VLN-CE)."""
    distance = dtw_distance(path, reference)
    if not math.isfinite(distance):
        return 0.0
    return float(math.exp(-distance / (len(reference) * threshold)))


# ----------------------------------------------------------------------------------------------------------
# Simple measures
# ----------------------------------------------------------------------------------------------------------
@registry.register_measure
class PathLength(Measure):
    """TL: metres the agent travelled (sum of 3-D displacements between steps)."""

    cls_uuid: str = "path_length"

    def __init__(self, sim: Any, config: Any, *args: Any, **kwargs: Any) -> None:
        self._sim = sim
        self._previous: Optional[np.ndarray] = None
        super().__init__()

    def _get_uuid(self, *args: Any, **kwargs: Any) -> str:
        return self.cls_uuid

    def reset_metric(self, *args: Any, **kwargs: Any) -> None:
        self._previous = _agent_position(self._sim)
        self._metric = 0.0

    def update_metric(self, *args: Any, **kwargs: Any) -> None:
        current = _agent_position(self._sim)
        self._metric += _finite(np.linalg.norm(current - self._previous))
        self._previous = current


@registry.register_measure
class StepsTaken(Measure):
    """Number of actions taken in the episode (STOP included)."""

    cls_uuid: str = "steps_taken"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__()

    def _get_uuid(self, *args: Any, **kwargs: Any) -> str:
        return self.cls_uuid

    def reset_metric(self, *args: Any, **kwargs: Any) -> None:
        self._metric = 0

    def update_metric(self, *args: Any, **kwargs: Any) -> None:
        self._metric += 1


class _DistanceToGoalMeasure(Measure):
    """Base of the measures that read habitat's ``distance_to_goal`` (which must come before them)."""

    def __init__(
        self, sim: Any, config: Any, *args: Any, task: Any = None, name: Optional[str] = None, **kwargs: Any
    ) -> None:
        self._sim = sim
        self._config = config
        self._success_distance = float(
            _measure_setting(config, task, name, "success_distance", SUCCESS_DISTANCE_M)
        )
        #: Whether the latest value is the straight-line fallback (the geodesic was unreachable).
        self.fallback = False
        super().__init__()

    @staticmethod
    def _geodesic(task: Any) -> float:
        """habitat's distance_to_goal (geodesic; inf / NaN when the goal is unreachable)."""
        return float(task.measurements.measures[DISTANCE_TO_GOAL].get_metric())

    def _distance(self, task: Any, episode: Any) -> tuple[float, bool]:
        """(distance_to_goal, False), or (the straight-line distance, True) when the geodesic is unreachable."""
        distance = self._geodesic(task)
        if math.isfinite(distance):
            return distance, False
        goal = np.asarray(episode.goals[0].position, dtype=np.float64)
        return float(np.linalg.norm(_agent_position(self._sim) - goal)), True

    def reset_metric(self, *args: Any, episode: Any, task: Any, **kwargs: Any) -> None:
        task.measurements.check_measure_dependencies(self.uuid, [DISTANCE_TO_GOAL])
        self._reset()
        self.update_metric(*args, episode=episode, task=task, **kwargs)

    def _reset(self) -> None:
        self._metric = None


@registry.register_measure
class NavigationError(_DistanceToGoalMeasure):
    """NE: the current (at the end: final) distance_to_goal, never inf: the straight-line distance where the
    goal is unreachable (then :attr:`fallback` is True and the ``navigation_error_fallback`` measure is 1)."""

    cls_uuid: str = "navigation_error"

    def _get_uuid(self, *args: Any, **kwargs: Any) -> str:
        return self.cls_uuid

    def update_metric(self, *args: Any, episode: Any, task: Any, **kwargs: Any) -> None:
        self._metric, self.fallback = self._distance(task, episode)


@registry.register_measure
class NavigationErrorFallback(Measure):
    """1.0 when the current ``navigation_error`` is the straight-line fallback (unreachable goal), else 0.0;
    averaged over episodes: the fraction of NE values that are not geodesic. Depends on ``navigation_error``."""

    cls_uuid: str = "navigation_error_fallback"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__()

    def _get_uuid(self, *args: Any, **kwargs: Any) -> str:
        return self.cls_uuid

    def reset_metric(self, *args: Any, task: Any, **kwargs: Any) -> None:
        task.measurements.check_measure_dependencies(self.uuid, [NavigationError.cls_uuid])
        self.update_metric(*args, task=task, **kwargs)

    def update_metric(self, *args: Any, task: Any, **kwargs: Any) -> None:
        self._metric = float(task.measurements.measures[NavigationError.cls_uuid].fallback)


@registry.register_measure
class OracleNavigationError(_DistanceToGoalMeasure):
    """Oracle NE: the smallest distance_to_goal over the episode so far."""

    cls_uuid: str = "oracle_navigation_error"

    def _get_uuid(self, *args: Any, **kwargs: Any) -> str:
        return self.cls_uuid

    def _reset(self) -> None:
        self._metric = math.inf

    def update_metric(self, *args: Any, episode: Any, task: Any, **kwargs: Any) -> None:
        distance, fallback = self._distance(task, episode)
        if distance < self._metric:
            self._metric, self.fallback = distance, fallback


@registry.register_measure
class OracleSuccess(_DistanceToGoalMeasure):
    """OS: 1 if the agent was ever closer than ``success_distance`` (3 m) to the goal, else 0 (strictly closer,
    like habitat's Success and VLN-CE's OracleSuccess). Geodesic distance only, as Success: an unreachable goal
    (distance_to_goal inf) is never an oracle success, however close in a straight line."""

    cls_uuid: str = "oracle_success"

    def _get_uuid(self, *args: Any, **kwargs: Any) -> str:
        return self.cls_uuid

    def _reset(self) -> None:
        self._metric = 0.0

    def update_metric(self, *args: Any, episode: Any, task: Any, **kwargs: Any) -> None:
        if self._geodesic(task) < self._success_distance:  # False for inf and NaN
            self._metric = 1.0


@registry.register_measure
class SafeSPL(Measure):
    """SPL = success * d0 / max(d0, travelled), guarded: 0 instead of NaN when d0 is 0 or unreachable.

    d0 is the start's distance_to_goal; depends on habitat's ``distance_to_goal`` and ``success``.
    """

    cls_uuid: str = "safe_spl"

    def __init__(self, sim: Any, config: Any, *args: Any, **kwargs: Any) -> None:
        self._sim = sim
        self._start_distance = 0.0
        self._travelled = 0.0
        self._previous: Optional[np.ndarray] = None
        super().__init__()

    def _get_uuid(self, *args: Any, **kwargs: Any) -> str:
        return self.cls_uuid

    def reset_metric(self, *args: Any, episode: Any, task: Any, **kwargs: Any) -> None:
        task.measurements.check_measure_dependencies(self.uuid, [DISTANCE_TO_GOAL, SUCCESS])
        self._previous = _agent_position(self._sim)
        self._travelled = 0.0
        self._start_distance = float(task.measurements.measures[DISTANCE_TO_GOAL].get_metric())
        self.update_metric(*args, episode=episode, task=task, **kwargs)

    def update_metric(self, *args: Any, episode: Any, task: Any, **kwargs: Any) -> None:
        current = _agent_position(self._sim)
        self._travelled += _finite(np.linalg.norm(current - self._previous))
        self._previous = current
        success = _finite(task.measurements.measures[SUCCESS].get_metric())
        self._metric = spl(success, self._start_distance, self._travelled)


def spl(success: float, start_distance: float, travelled: float) -> float:
    """success * d0 / max(d0, travelled); 0 when d0 is not a positive finite number (NaN-free)."""
    if not success or not math.isfinite(start_distance) or start_distance <= 0.0:
        return 0.0
    return float(success) * start_distance / max(start_distance, travelled)


# ----------------------------------------------------------------------------------------------------------
# nDTW / SDTW
# ----------------------------------------------------------------------------------------------------------
_GT_CACHE: dict[str, dict[str, Any]] = {}


def load_gt_locations(path: str) -> dict[str, Any]:
    """``{split}_gt.json.gz`` (episode id -> {"locations": [[x, y, z], ...], ...}), loaded once per process."""
    if path not in _GT_CACHE:
        _GT_CACHE[path] = {str(k): v for k, v in read_json_gz(path).items()}
    return _GT_CACHE[path]


def _measure_setting(config: Any, task: Any, name: Optional[str], key: str, default: Any) -> Any:
    """A measure config field, resolving interpolations (``${habitat.dataset.split}``,
    ``${habitat.task.measurements.success.success_distance}``) through the task config, which, unlike the
    detached copy a measure receives, is still attached to the full habitat config; then the copy itself;
    then ``default`` (also when the field is empty or its interpolation cannot be resolved)."""
    candidates = []
    task_config = getattr(task, "_config", None)
    if task_config is not None and name is not None:
        candidates.append(lambda: task_config.measurements[name][key])
    candidates.append(lambda: config_get(config, key, None))
    for get in candidates:
        try:
            value = get()
        except Exception:  # missing keys, unresolvable interpolations: config layouts vary
            continue
        if value is not None and value != "":
            return value
    return default


def _resolve_split(config: Any, task: Any, name: Optional[str]) -> str:
    """The ``split`` field (``${habitat.dataset.split}`` by default), see :func:`_measure_setting`."""
    return str(_measure_setting(config, task, name, "split", ""))


@registry.register_measure
class NDTW(Measure):
    """nDTW of the agent's path (positions where it moved) against the episode's ``locations`` in
    ``gt_path`` (VLN-CE's ``{split}_gt.json.gz``); falls back to ``episode.reference_path`` (with one warning)
    when the file or the episode is missing and ``fallback_to_reference_path`` is set."""

    cls_uuid: str = "ndtw"

    def __init__(
        self, sim: Any, config: Any, *args: Any, task: Any = None, name: Optional[str] = None, **kwargs
    ):
        self._sim = sim
        self._threshold = float(_measure_setting(config, task, name, "success_distance", SUCCESS_DISTANCE_M))
        self._fallback = bool(config_get(config, "fallback_to_reference_path", True))
        pattern = str(config_get(config, "gt_path", ""))
        split = _resolve_split(config, task, name)
        self._gt_path = pattern.format(split=split) if pattern else ""
        self._gt: Optional[dict[str, Any]] = None
        if self._gt_path and Path(self._gt_path).is_file():
            self._gt = load_gt_locations(self._gt_path)
        elif self._gt_path and not self._fallback:
            raise FileNotFoundError(f"ndtw: ground-truth file {self._gt_path} not found")
        self._warned = False
        self._locations: list[np.ndarray] = []
        self._reference: Optional[np.ndarray] = None
        super().__init__()

    def _get_uuid(self, *args: Any, **kwargs: Any) -> str:
        return self.cls_uuid

    def _reference_for(self, episode: Any) -> Optional[np.ndarray]:
        entry = self._gt.get(str(episode.episode_id)) if self._gt is not None else None
        if entry is not None:
            return np.asarray(entry["locations"], dtype=np.float64).reshape(-1, 3)
        if not self._fallback:
            raise KeyError(f"ndtw: episode {episode.episode_id} is not in {self._gt_path}")
        if not self._warned:
            logger.warning("ndtw: no gt locations for episode %s in %r; using reference_path", episode.episode_id,
                           self._gt_path)  # fmt: skip
            self._warned = True
        path = getattr(episode, "reference_path", None)
        return None if path is None or len(path) == 0 else np.asarray(path, dtype=np.float64).reshape(-1, 3)

    def reset_metric(self, *args: Any, episode: Any, **kwargs: Any) -> None:
        self._locations = []
        self._reference = self._reference_for(episode)
        self.update_metric(*args, episode=episode, **kwargs)

    def update_metric(self, *args: Any, **kwargs: Any) -> None:
        current = _agent_position(self._sim)
        if self._locations and np.max(np.abs(current - self._locations[-1])) <= 1e-6:
            return  # VLN-CE appends a location only when the agent moved (1e-6 m: float noise, not a move)
        self._locations.append(current)
        if self._reference is None:
            self._metric = 0.0
            return
        self._metric = ndtw(np.stack(self._locations), self._reference, self._threshold)


@registry.register_measure
class SDTW(Measure):
    """SDTW = success * nDTW (depends on ``ndtw`` and habitat's ``success``)."""

    cls_uuid: str = "sdtw"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__()

    def _get_uuid(self, *args: Any, **kwargs: Any) -> str:
        return self.cls_uuid

    def reset_metric(self, *args: Any, episode: Any, task: Any, **kwargs: Any) -> None:
        task.measurements.check_measure_dependencies(self.uuid, [NDTW.cls_uuid, SUCCESS])
        self.update_metric(*args, episode=episode, task=task, **kwargs)

    def update_metric(self, *args: Any, task: Any, **kwargs: Any) -> None:
        success = _finite(task.measurements.measures[SUCCESS].get_metric())
        self._metric = success * _finite(task.measurements.measures[NDTW.cls_uuid].get_metric())


# ----------------------------------------------------------------------------------------------------------
# PCW
# ----------------------------------------------------------------------------------------------------------
def pcw_fraction(
    predicted_xz: np.ndarray, reference_xz: np.ndarray, threshold: float = PCW_THRESHOLD_M
) -> float:
    """Fraction of predicted waypoints (k, 2) within ``threshold`` (ground-plane metres) of their reference."""
    predicted_xz = np.asarray(predicted_xz, dtype=np.float64)
    reference_xz = np.asarray(reference_xz, dtype=np.float64)
    distances = np.linalg.norm(predicted_xz - reference_xz, axis=-1)
    return float(np.mean(np.nan_to_num(distances, nan=np.inf) <= threshold))


@registry.register_measure
class PCW(Measure):
    """Percentage of Correct Waypoints (CM2): the mean over the steps where the agent reported predictions
    (``action["action_args"]["predicted_waypoints"]``, (k, 3) or (k, 2) world x[, y], z) of the fraction of
    waypoints within ``threshold`` (1.92 m, on the ground plane) of the same-index ground-truth waypoint,
    waypoints.sample_path_waypoints(episode.reference_path, k). A fraction in [0, 1], 0 (not NaN) when nothing
    was reported; the number of reporting steps is :attr:`steps` and the ``pcw_steps`` measure."""

    cls_uuid: str = "pcw"

    def __init__(self, sim: Any, config: Any, *args: Any, **kwargs: Any) -> None:
        self._threshold = float(config_get(config, "threshold", PCW_THRESHOLD_M))
        self._path: Optional[np.ndarray] = None
        self._reference: dict[int, np.ndarray] = {}
        self._total = 0.0
        self.steps = 0
        super().__init__()

    def _get_uuid(self, *args: Any, **kwargs: Any) -> str:
        return self.cls_uuid

    def reset_metric(self, *args: Any, episode: Any, **kwargs: Any) -> None:
        path = getattr(episode, "reference_path", None)
        self._path = (
            None if path is None or len(path) == 0 else np.asarray(path, dtype=np.float64).reshape(-1, 3)
        )
        self._reference = {}
        self._total, self.steps = 0.0, 0
        self._metric = 0.0

    def update_metric(self, *args: Any, action: Any = None, **kwargs: Any) -> None:
        action_args = action.get("action_args") if isinstance(action, dict) else None
        predicted = action_args.get("predicted_waypoints") if isinstance(action_args, dict) else None
        if predicted is None or self._path is None:
            return
        predicted = np.asarray(predicted, dtype=np.float64)
        predicted = predicted.reshape(-1, predicted.shape[-1])
        k = len(predicted)
        if k < 2:
            return
        if k not in self._reference:
            self._reference[k] = sample_path_waypoints(self._path, k)[:, [0, 2]]
        predicted_xz = predicted[:, [0, 2]] if predicted.shape[1] == 3 else predicted[:, :2]
        self._total += pcw_fraction(predicted_xz, self._reference[k], self._threshold)
        self.steps += 1
        self._metric = self._total / self.steps


@registry.register_measure
class PCWSteps(Measure):
    """Number of steps in the episode where the agent reported predicted waypoints (depends on ``pcw``)."""

    cls_uuid: str = "pcw_steps"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__()

    def _get_uuid(self, *args: Any, **kwargs: Any) -> str:
        return self.cls_uuid

    def reset_metric(self, *args: Any, task: Any, **kwargs: Any) -> None:
        task.measurements.check_measure_dependencies(self.uuid, [PCW.cls_uuid])
        self.update_metric(*args, task=task, **kwargs)

    def update_metric(self, *args: Any, task: Any, **kwargs: Any) -> None:
        self._metric = task.measurements.measures[PCW.cls_uuid].steps


__all__ = [
    "NDTW",
    "PCW",
    "SDTW",
    "NavigationError",
    "NavigationErrorFallback",
    "OracleNavigationError",
    "OracleSuccess",
    "PCWSteps",
    "PathLength",
    "SafeSPL",
    "StepsTaken",
    "dtw_distance",
    "load_gt_locations",
    "ndtw",
    "pcw_fraction",
    "spl",
]
