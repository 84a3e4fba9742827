"""Vector environments for CM2: habitat VectorEnv workers that import our registrations first.

``CM2VectorEnvFactory`` is a habitat-baselines ``VectorEnvFactory`` (select it with
``habitat_baselines.vector_env_factory._target_: cm2_habitat.envs.CM2VectorEnvFactory``). It splits scenes over
workers like ``HabitatVectorEnvFactory`` but builds :class:`CM2Env` (a habitat ``RLEnv``) instead of the gym
wrapper, because CM2 steps with ``{"action": a, "action_args": {"predicted_waypoints": ...}}`` for the PCW
measure, which the gym wrapper's discrete action space rejects. Workers are separate processes and do not
inherit the parent's registry: :func:`make_cm2_env` registers the Habitat extensions (sensors, measures, the
embedded simulator and dataset) and CM2's own ``segmented_semantics`` sensor inside the worker.
"""

from __future__ import annotations

import os
import random
from collections import Counter
from collections.abc import Collection
from typing import Any

import habitat
import numpy as np
import torch
from habitat import ThreadedVectorEnv, VectorEnv, logger
from habitat.config import read_write
from habitat_baselines.common.env_factory import VectorEnvFactory
from hydra.utils import instantiate
from omegaconf import DictConfig

import cm2_habitat.sensors  # noqa: F401  (registers CM2's lab sensor in the workers too)
from cm2_habitat.local_ranks import available_cores
from habitat_extensions.conventions import quaternion_to_coeffs
from habitat_extensions.registration import register_all
from habitat_extensions.task.follower import GreedyFollower
from habitat_extensions.task.sensors import InstanceToClass

AGENT_STATE_KEY = "_cm2_agent_state"


# A folder where a failing environment worker leaves one line naming its episode, scene and error, for the main
# process to raise as one error (a worker that dies is otherwise only an EOFError in the main process).
WORKER_ERRORS_ENV = "CM2_WORKER_ERRORS_DIR"


def report_worker_error(episode: Any, during: str, err: BaseException) -> None:
    """Leave the line for the main process (``episode`` None: while the environment was being built)."""
    folder = os.environ.get(WORKER_ERRORS_ENV)
    if not folder or not os.path.isdir(folder):
        return
    where = ""
    if episode is not None:
        where = f"episode {getattr(episode, 'episode_id', '?')} (scene {getattr(episode, 'scene_id', '?')}), "
    line = f"{where}during {during}: {type(err).__name__}: {err}"
    with open(os.path.join(folder, f"worker_{os.getpid()}.txt"), "a") as f:
        f.write(line + "\n")


def read_worker_errors(folder: str) -> list[str]:
    """The lines failing workers left in ``folder`` (see :func:`report_worker_error`)."""
    lines: list[str] = []
    for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
        with open(os.path.join(folder, name)) as f:
            lines += [line.strip() for line in f if line.strip()]
    return lines


class CM2Env(habitat.RLEnv):
    """habitat.Env as an RLEnv with no reward; ``info`` is the task's metrics after every step."""

    def __init__(self, config: DictConfig, dataset: habitat.Dataset | None = None) -> None:
        super().__init__(config, dataset)
        self.original_action_space = self.action_space  # VectorEnv asks every worker for it

        self._semantic_frames = False
        self._to_class: Any = None
        self._follower: Any = None
        self._follower_target = 0

    # ---- optional extras, switched on by the caller through VectorEnv.call --------------------------------
    def enable_semantic_frames(self) -> bool:
        """Add "semantic_frame" (H, W) uint8 CM2 class ids of the semantic camera to every observation."""
        self._semantic_frames, self._to_class = True, InstanceToClass()
        return True

    def scene_map(self) -> Any:
        """The ground-truth map of the current episode's floor (a task/gt_maps SceneMap, from the task's
        ground-truth map sensor; None without one), for the episode pictures."""
        for sensor in self.habitat_env.task.sensor_suite.sensors.values():
            if callable(getattr(sensor, "scene_map", None)):
                return sensor.scene_map(self.habitat_env.current_episode)[0]
        return None

    def _extras(self, observations: Any) -> Any:
        if self._semantic_frames:
            semantic = np.asarray(observations["semantic"])
            observations["semantic_frame"] = self._to_class(
                self.habitat_env.sim,
                self.habitat_env.current_episode.scene_id,
                semantic.reshape(semantic.shape[:2]),
            )
        return observations

    def reset(self, *args: Any, **kwargs: Any) -> Any:
        self._follower_target = 0
        try:
            return self._extras(super().reset(*args, **kwargs))
        except Exception as err:
            report_worker_error(self.habitat_env.current_episode, "reset", err)
            raise

    def step(self, *args: Any, **kwargs: Any) -> tuple[Any, float, bool, dict]:
        try:
            observations, reward, done, info = super().step(*args, **kwargs)
            # The state after this step, taken before VectorEnv's auto-reset (the leaderboard path needs it).
            info = {**info, AGENT_STATE_KEY: self.agent_state()}
            return self._extras(observations), reward, done, info
        except Exception as err:
            report_worker_error(self.habitat_env.current_episode, "step", err)
            raise

    def follower_action(self, goal_radius: float = 0.5) -> int:
        """The greedy geodesic follower's action towards the next reference-path node (STOP at the last)."""
        if self._follower is None:
            self._follower = GreedyFollower(self.habitat_env.sim, goal_radius)
        path = self.habitat_env.current_episode.reference_path
        while self._follower_target < len(path) - 1:
            action = self._follower.get_next_action(path[self._follower_target])
            if int(action) != 0:
                return int(action)
            self._follower_target += 1  # reached this node: on to the next one
        return int(self._follower.get_next_action(path[-1]))

    def get_reward_range(self) -> tuple[float, float]:
        return (0.0, 0.0)

    def get_reward(self, observations: Any) -> float:
        return 0.0

    def get_done(self, observations: Any) -> bool:
        return self.habitat_env.episode_over

    def get_info(self, observations: Any) -> dict:
        return self.habitat_env.get_metrics()

    def agent_state(self) -> dict[str, list[float]]:
        """World position (x, y, z) and rotation [x, y, z, w] of the agent (for the leaderboard file)."""
        state = self.habitat_env.sim.get_agent_state()
        return {
            "position": [float(v) for v in state.position],
            "rotation": [float(v) for v in quaternion_to_coeffs(state.rotation)],
        }


def make_cm2_env(
    config: DictConfig, episode_ids: Collection[str] | None = None, errors_folder: str | None = None
) -> CM2Env:
    """Worker-side constructor: registrations, the dataset (optionally filtered to ``episode_ids``), the env.
    ``errors_folder``: where this worker reports a failure (:func:`report_worker_error`)."""
    if errors_folder is not None:
        # Handed over, not inherited: habitat's workers come from a forkserver, which keeps the environment
        # of the first VectorEnv of the process (a later run's folder would never reach its workers).
        os.environ[WORKER_ERRORS_ENV] = errors_folder
    # One thread per worker: the sensors' torch ops on small tensors run ~10x slower when every worker
    # spawns a thread per core (measured on 2 cores: 0.61 s -> 0.065 s per step at 192 x 192).
    torch.set_num_threads(1)
    register_all()
    dataset = habitat.make_dataset(config.habitat.dataset.type, config=config.habitat.dataset)
    if episode_ids is not None:
        wanted = {str(e) for e in episode_ids}
        dataset.episodes = [e for e in dataset.episodes if str(e.episode_id) in wanted]
    try:  # the simulator, the task and its sensors (e.g. segmented_semantics' camera check) are built here
        env = CM2Env(config, dataset)
    except Exception as err:
        report_worker_error(None, "the construction of the environment", err)
        raise
    env.seed(config.habitat.seed)
    return env


def dataset_episodes(config: DictConfig) -> list[Any]:
    """The episodes of ``config.habitat.dataset`` (loaded in the calling process)."""
    dataset = habitat.make_dataset(config.habitat.dataset.type, config=config.habitat.dataset)
    return list(dataset.episodes)


def leave_cores_to_workers(num_workers: int) -> int:
    """Cap this process's torch threads so that it and ``num_workers`` env workers fit the CPU cores.

    With more busy threads than cores, every parallel torch op waits for a descheduled OpenMP thread: on 2
    cores with 2 workers the main process's mapping step went from 7 ms to 386 ms (collection 10.3 -> 2.2
    samples/s). OMP_NUM_THREADS, when set, wins. Returns the thread count in use.
    """
    if "OMP_NUM_THREADS" not in os.environ:
        spare = max(1, available_cores() - num_workers)
        torch.set_num_threads(min(torch.get_num_threads(), spare))
    return torch.get_num_threads()


def use_all_cores() -> int:
    """This process's torch threads on every core (OMP_NUM_THREADS, when set, wins), for a main process whose
    env workers wait while it computes. Returns the thread count in use."""
    if "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(available_cores())
    return torch.get_num_threads()


# How a dead env worker shows in the main process (its pipe).
WORKER_GONE = (EOFError, BrokenPipeError, ConnectionResetError)


class CM2VectorEnv(VectorEnv):
    """habitat's VectorEnv that can be abandoned after a worker died: the others are ended without waiting on
    the dead one's pipe, so no "Exception ignored in VectorEnv.__del__" follows the worker's own error."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        try:
            super().__init__(*args, **kwargs)
        except WORKER_GONE:  # a worker died while its environment was built
            self.abandon()
            raise

    def abandon(self) -> None:
        """End every worker process now (a worker has died; close() would wait on its pipe)."""
        for process in [*self._workers, *(entry[3] for entry in getattr(self, "_paused", []))]:
            process.terminate()
        self._is_closed = True


class CM2VectorEnvFactory(VectorEnvFactory):
    def construct_envs(
        self,
        config: DictConfig,
        workers_ignore_signals: bool = False,
        enforce_scenes_greater_eq_environments: bool = False,
        is_first_rank: bool = True,
        episode_ids: Collection[str] | None = None,
        shuffle_scenes: bool = True,
        leave_cores: bool = True,
    ) -> VectorEnv:
        """One worker per scene group (at most ``habitat_baselines.num_environments``).

        leave_cores: cap this process's threads to leave a core to each worker (:func:`leave_cores_to_workers`);
        False: use every core (:func:`use_all_cores`).

        episode_ids: run only these episodes (resumed collection / evaluation); scenes without any are dropped.
        Each worker gets a disjoint set of scenes when there are enough; otherwise fewer workers are made (so an
        episode is never run twice, which evaluation and collection both rely on).
        """
        num_environments = int(config.habitat_baselines.num_environments)
        if num_environments < 1:
            raise RuntimeError("habitat_baselines.num_environments must be strictly positive")
        episodes = dataset_episodes(config)
        if episode_ids is not None:
            wanted = {str(e) for e in episode_ids}
            episodes = [e for e in episodes if str(e.episode_id) in wanted]
        scenes = sorted({e.scene_id for e in episodes})
        if not scenes:
            raise RuntimeError(
                f"no episodes to run in {config.habitat.dataset.data_path} (split {config.habitat.dataset.split})"
            )
        if shuffle_scenes:
            random.Random(config.habitat.seed).shuffle(scenes)
        splits = balanced_scene_splits(scenes, [e.scene_id for e in episodes], num_environments)

        configs = []
        for index, scene_split in enumerate(splits):
            proc_config = config.copy()
            with read_write(proc_config):
                task_config = proc_config.habitat
                task_config.seed = task_config.seed + index
                # The dataset loader matches content_scenes against the scene file's basename.
                task_config.dataset.content_scenes = [
                    os.path.splitext(os.path.basename(s))[0] for s in scene_split
                ]
            configs.append(proc_config)
        ids = None if episode_ids is None else [str(e.episode_id) for e in episodes]
        if leave_cores:
            leave_cores_to_workers(len(splits))
        else:
            use_all_cores()
        vector_env_cls = ThreadedVectorEnv if int(os.environ.get("HABITAT_ENV_DEBUG", 0)) else CM2VectorEnv
        if vector_env_cls is ThreadedVectorEnv:
            logger.warn("HABITAT_ENV_DEBUG: threaded vector env")
        return vector_env_cls(
            make_env_fn=make_cm2_env,
            env_fn_args=tuple((c, ids, os.environ.get(WORKER_ERRORS_ENV)) for c in configs),
            workers_ignore_signals=workers_ignore_signals,
        )


def balanced_scene_splits(scenes: list[str], episode_scenes: list[str], num_splits: int) -> list[list[str]]:
    """``scenes`` in at most ``num_splits`` disjoint groups with episode counts as even as the scenes allow
    (largest scene first into the group with the fewest episodes, ties to the first group): the workers finish
    together instead of one running alone at the end. Each group keeps the order of ``scenes``."""
    counts = Counter(episode_scenes)
    num_splits = min(num_splits, len(scenes))
    load, groups = [0] * num_splits, [set() for _ in range(num_splits)]
    for scene in sorted(scenes, key=lambda sc: -counts[sc]):  # stable: equal counts keep the given order
        k = load.index(min(load))
        groups[k].add(scene)
        load[k] += counts[scene]
    return [[sc for sc in scenes if sc in group] for group in groups]


def construct_envs(config: DictConfig, **kwargs: Any) -> VectorEnv:
    """Instantiate ``habitat_baselines.vector_env_factory`` (ours by default) and build the envs."""
    factory = instantiate(config.habitat_baselines.vector_env_factory)
    if not isinstance(factory, CM2VectorEnvFactory):
        raise TypeError(
            "CM2 needs habitat_baselines.vector_env_factory._target_=cm2_habitat.envs.CM2VectorEnvFactory "
            f"(got {type(factory).__name__}): its workers register CM2's sensors and accept action_args"
        )
    return factory.construct_envs(config, **kwargs)
