"""Agents that need no trained weights, run through ``habitat.Env`` (VLN-v0 + CM2Embedded-v0) with VLN-CE's
measures; per-episode metrics and the aggregates TL, NE, OS, SR, SPL, nDTW, SDTW.

- ``random``: VLN-CE's ``RandomAgent`` -- every step an action sampled from the *oracle action distribution of
  the training set*. VLN-CE hard-codes R2R's [STOP 0.02, FORWARD 0.68, LEFT 0.15, RIGHT 0.15]; here the
  distribution is counted from this dataset's ``train_gt.json.gz`` actions (the same definition, this data).
- ``handcrafted``: VLN-CE's ``HandcraftedAgent`` -- 0..24 right turns of 15 degrees (uniform: a random heading),
  then ``round(mean train oracle path length / 0.25 m)`` forward steps (VLN-CE: 9.27 m -> 37), then STOP.
- ``oracle_reference``: the greedy geodesic follower along the episode's ``reference_path`` nodes (the
  generator's own procedure: a node counts as reached within 0.5 m, STOP within 0.25 m of the goal). The upper
  bound: it follows the instruction's path exactly, so it also bounds nDTW.
- ``oracle_shortest``: the greedy follower straight to the goal (shortest path; SPL ~ 1, nDTW below the
  reference oracle wherever the instruction's path is not the shortest one).

Sensors are switched off (no agent here looks at observations), as VLN-CE's ``evaluate_agent`` does.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from cm2_habitat import episode_metrics
from cm2_habitat.episode_metrics import NAV_METRICS
from habitat_extensions.conventions import FORWARD_STEP_M, TURN_ANGLE_DEG, Action
from habitat_extensions.embedded.datasets.generate import DATASET_NAME, STOP_RADIUS_M, WAYPOINT_RADIUS_M
from habitat_extensions.io import read_json_gz

REPO = Path(__file__).resolve().parents[1]
ENV_CONFIG = REPO / "config" / "vln_r2r_embedded.yaml"
BASELINES: tuple[str, ...] = ("random", "handcrafted", "oracle_reference", "oracle_shortest")
# VLN-CE's RandomAgent default (R2R train's oracle action distribution), kept for reference in the report.
VLNCE_RANDOM_PROBS: tuple[float, float, float, float] = (0.02, 0.68, 0.15, 0.15)


# ----------------------------------------------------------------------------------------------- dataset
@dataclass(frozen=True)
class DataPaths:
    """Where the generated dataset lives under ``root`` (``--out`` of the generator)."""

    root: Path
    name: str = DATASET_NAME

    @property
    def dataset_dir(self) -> Path:
        return self.root / "datasets" / self.name

    @property
    def scenes_dir(self) -> Path:
        return self.root / "scene_datasets"

    def data_path(self) -> str:
        return str(self.dataset_dir / "{split}" / "{split}.json.gz")

    def gt_path(self) -> str:
        return str(self.dataset_dir / "{split}" / "{split}_gt.json.gz")

    def exists(self) -> bool:
        return (self.dataset_dir / "manifest.json").is_file()


@dataclass(frozen=True)
class TrainStatistics:
    """What the non-learning agents take from the train split."""

    action_probs: tuple[float, float, float, float]  # STOP, FORWARD, LEFT, RIGHT
    mean_path_length_m: float  # of the oracle (gt) trajectories
    forward_steps: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "action_probs": list(self.action_probs),
            "mean_path_length_m": self.mean_path_length_m,
            "forward_steps": self.forward_steps,
        }


def train_statistics(paths: DataPaths, split: str = "train") -> TrainStatistics:
    """Action distribution and mean oracle path length of ``split``'s ``{split}_gt.json.gz``."""
    gt = read_json_gz(paths.gt_path().format(split=split))
    counts: Counter[int] = Counter()
    lengths = []
    for entry in gt.values():
        counts.update(int(a) for a in entry["actions"])
        loc = np.asarray(entry["locations"], dtype=np.float64)
        lengths.append(float(np.linalg.norm(np.diff(loc, axis=0), axis=1).sum()) if len(loc) > 1 else 0.0)
    total = sum(counts.values())
    probs = tuple(counts.get(int(a), 0) / total for a in Action)
    mean_len = float(np.mean(lengths))
    return TrainStatistics(probs, mean_len, round(mean_len / FORWARD_STEP_M))  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------- agents
class Agent:
    """``reset(env, rng)`` at the start of an episode, then ``act(env) -> action id`` until the episode ends."""

    def reset(self, env: Any, rng: np.random.Generator) -> None:
        pass

    def act(self, env: Any) -> int:
        raise NotImplementedError


class RandomAgent(Agent):
    """VLN-CE's RandomAgent: i.i.d. actions from the train split's oracle action distribution."""

    def __init__(self, probs: Sequence[float]) -> None:
        p = np.asarray(probs, dtype=np.float64)
        self.probs = p / p.sum()
        self.rng = np.random.default_rng(0)

    def reset(self, env: Any, rng: np.random.Generator) -> None:
        self.rng = rng

    def act(self, env: Any) -> int:
        return int(self.rng.choice(len(self.probs), p=self.probs))


class HandcraftedAgent(Agent):
    """VLN-CE's HandcraftedAgent: a random heading (0..360/15 right turns), ``forward_steps`` forward, STOP."""

    def __init__(self, forward_steps: int) -> None:
        self.forward_steps = int(forward_steps)
        self._turns = self._forward = 0

    def reset(self, env: Any, rng: np.random.Generator) -> None:
        self._turns = int(rng.integers(0, int(360 / TURN_ANGLE_DEG) + 1))  # VLN-CE: randint(0, 25)
        self._forward = self.forward_steps

    def act(self, env: Any) -> int:
        if self._turns > 0:
            self._turns -= 1
            return int(Action.TURN_RIGHT)
        if self._forward > 0:
            self._forward -= 1
            return int(Action.MOVE_FORWARD)
        return int(Action.STOP)


class ReferencePathOracle(Agent):
    """Greedy geodesic follower through the episode's reference-path nodes (the instruction's path)."""

    def __init__(self, node_radius: float = WAYPOINT_RADIUS_M, stop_radius: float = STOP_RADIUS_M) -> None:
        self.node_radius, self.stop_radius = node_radius, stop_radius
        self._nodes: list[np.ndarray] = []
        self._k = 1
        self._followers: dict[float, Any] = {}

    def reset(self, env: Any, rng: np.random.Generator) -> None:
        from habitat_extensions.task.follower import GreedyFollower

        path = env.current_episode.reference_path or [env.current_episode.goals[0].position]
        self._nodes = [np.asarray(p, dtype=np.float64) for p in path]
        if len(self._nodes) == 1:
            self._nodes = [np.asarray(env.current_episode.start_position), *self._nodes]
        self._k = 1
        self._followers = {r: GreedyFollower(env.sim, r) for r in (self.node_radius, self.stop_radius)}

    def act(self, env: Any) -> int:
        while True:
            last = self._k >= len(self._nodes) - 1
            follower = self._followers[self.stop_radius if last else self.node_radius]
            action = int(follower.get_next_action(self._nodes[self._k]))
            if action != Action.STOP or last:
                return action
            self._k += 1  # intermediate node reached: head for the next one


class ShortestPathOracle(Agent):
    """Greedy geodesic follower straight to the goal."""

    def __init__(self, stop_radius: float = STOP_RADIUS_M) -> None:
        self.stop_radius = stop_radius
        self._follower: Any = None

    def reset(self, env: Any, rng: np.random.Generator) -> None:
        from habitat_extensions.task.follower import GreedyFollower

        self._follower = GreedyFollower(env.sim, self.stop_radius)
        self._goal = np.asarray(env.current_episode.goals[0].position, dtype=np.float64)

    def act(self, env: Any) -> int:
        return int(self._follower.get_next_action(self._goal))


def make_agent(name: str, stats: TrainStatistics) -> Agent:
    if name == "random":
        return RandomAgent(stats.action_probs)
    if name == "handcrafted":
        return HandcraftedAgent(stats.forward_steps)
    if name == "oracle_reference":
        return ReferencePathOracle()
    if name == "oracle_shortest":
        return ShortestPathOracle()
    raise ValueError(f"unknown baseline {name!r}; choose from {BASELINES}")


# ----------------------------------------------------------------------------------------------- running
def make_env(
    paths: DataPaths, split: str, data_path: Optional[str] = None, max_episode_steps: int = 500
) -> Any:
    """habitat.Env on ``split`` with VLN-CE's measures and no sensors (``config/vln_r2r_embedded.yaml``)."""
    import habitat
    from habitat.config import read_write

    import habitat_extensions.embedded.simulator  # (registers CM2Embedded-v0)
    import habitat_extensions.task.configs  # noqa: F401  (registers the lab sensor / measure configs)

    cfg = habitat.get_config(str(ENV_CONFIG), overrides=["+extensions=vlnce_measures"])
    with read_write(cfg):
        cfg.habitat.dataset.split = split
        cfg.habitat.dataset.data_path = data_path or paths.data_path()
        cfg.habitat.dataset.scenes_dir = str(paths.scenes_dir)
        cfg.habitat.task.measurements.ndtw.gt_path = paths.gt_path()
        cfg.habitat.task.measurements.ndtw.fallback_to_reference_path = False  # a missing gt file is an error
        cfg.habitat.simulator.agents.main_agent.sim_sensors = {}
        cfg.habitat.environment.max_episode_steps = int(max_episode_steps)
        it = cfg.habitat.environment.iterator_options
        it.shuffle = False
        it.max_scene_repeat_steps = -1
    return habitat.Env(cfg)


def episode_rng(seed: int, episode_id: Any) -> np.random.Generator:
    """Per-episode generator: results do not depend on episode order, subsets or resumes."""
    return np.random.default_rng(
        [int(seed), int(str(episode_id)) if str(episode_id).isdigit() else hash(episode_id)]
    )


def _clean(value: Any) -> Any:
    if isinstance(value, (bool, int, float, np.floating, np.integer)):
        return float(value)
    return None


def run_agent(
    env: Any, agent: Agent, seed: int = 0, episode_ids: Optional[Sequence[str]] = None, max_episodes: int = -1
) -> list[dict[str, Any]]:
    """Run ``agent`` once on each selected episode; per-episode ``{episode_id, scene_id, metrics}``.

    Episodes are visited in sorted-id order (``episode_ids`` restricts them; ``max_episodes`` > 0 keeps that many).
    """
    by_id = {str(e.episode_id): e for e in env.episodes}
    ids = sorted(by_id, key=lambda s: (len(s), s)) if episode_ids is None else [str(e) for e in episode_ids]
    if max_episodes > 0:
        ids = ids[:max_episodes]
    out = []
    for eid in ids:
        env.current_episode = by_id[eid]
        env.reset()
        agent.reset(env, episode_rng(seed, eid))
        while not env.episode_over:
            env.step(agent.act(env))
        metrics = {k: v for k, v in ((k, _clean(v)) for k, v in env.get_metrics().items()) if v is not None}
        out.append({"episode_id": eid, "scene_id": str(by_id[eid].scene_id), "metrics": metrics})
    return out


def aggregate(
    episodes: Sequence[dict[str, Any]], episode_ids: Optional[Sequence[str]] = None
) -> dict[str, Any]:
    """Means of TL, NE, OS, SR, SPL, nDTW, SDTW (fractions for the rates) over ``episode_ids`` (default all)."""
    if episode_ids is not None:
        wanted = {str(e) for e in episode_ids}
        episodes = [e for e in episodes if str(e["episode_id"]) in wanted]
    metrics = [e["metrics"] for e in episodes]
    return episode_metrics.aggregate(
        metrics, (*NAV_METRICS, "steps"), keep_absent=True, count_nonfinite=False
    )


@dataclass
class BaselineResult:
    name: str
    splits: dict[str, dict[str, Any]] = field(default_factory=dict)  # split -> {aggregate, episodes, wall_s}

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "splits": self.splits}


def run_baseline(
    name: str,
    paths: DataPaths,
    splits: Sequence[str],
    seed: int = 0,
    max_episodes: int = -1,
    stats: Optional[TrainStatistics] = None,
    max_episode_steps: int = 500,
) -> BaselineResult:
    """Run baseline ``name`` on each split; returns per-episode metrics and aggregates."""
    stats = stats or train_statistics(paths)
    result = BaselineResult(name)
    for split in splits:
        env = make_env(paths, split, max_episode_steps=max_episode_steps)
        try:
            t0 = time.perf_counter()
            episodes = run_agent(env, make_agent(name, stats), seed=seed, max_episodes=max_episodes)
            wall = time.perf_counter() - t0
        finally:
            env.close()
        result.splits[split] = {"aggregate": aggregate(episodes), "episodes": episodes, "wall_s": wall}
    return result


def format_row(stats: dict[str, Any]) -> str:
    """One line for logs: TL NE OS SR SPL nDTW SDTW (rates in %)."""
    parts = []
    for name in NAV_METRICS:
        v = stats.get(name, float("nan"))
        scale = 1.0 if name in ("TL", "NE") else 100.0
        parts.append(f"{name} {v * scale:.2f}" if math.isfinite(v) else f"{name} -")
    return ", ".join(parts)


__all__ = [
    "BASELINES",
    "VLNCE_RANDOM_PROBS",
    "DataPaths",
    "HandcraftedAgent",
    "RandomAgent",
    "ReferencePathOracle",
    "ShortestPathOracle",
    "TrainStatistics",
    "aggregate",
    "make_agent",
    "make_env",
    "run_agent",
    "run_baseline",
    "train_statistics",
]
