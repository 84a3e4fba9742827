"""The one VectorEnv episode loop: collection, evaluation and inference each run every episode of a list once.

:func:`run_episodes` owns the environments (construction, reset, stepping, pausing an env once its episodes are
done, closing); what happens at each step is an :class:`EpisodeAgent`'s: it chooses the actions and keeps its
own per-environment state, which the loop tells it to reset (``first``), finish (:meth:`EpisodeAgent.end_episode`)
or drop (:meth:`EpisodeAgent.drop_env`, when an env is paused). An agent whose actions do not depend on the
observations (collection replaying the reference actions) gives them first, and the workers step while it takes
the observations in.

Past one machine (torchrun or SLURM's variables, a torch.distributed group): :func:`episode_share` gives each rank
its share of a split's sorted episode ids and :func:`gather_episode_results` merges what every rank finished, so
that rank 0 writes the same files a single process does.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from typing import Any

import torch
import tqdm
from habitat import VectorEnv
from habitat.config import read_write
from habitat_baselines.utils.common import batch_obs
from omegaconf import OmegaConf

from cm2_habitat.envs import (
    WORKER_ERRORS_ENV,
    WORKER_GONE,
    CM2VectorEnv,
    construct_envs,
    dataset_episodes,
    read_worker_errors,
)
from habitat_extensions.conventions import Action


def split_config(config: Any, split: str) -> Any:
    """A copy of ``config`` on ``split``, with a fixed, non-repeating episode order (no shuffling, no scene
    switching by step count): collection and evaluation each run every episode exactly once."""
    cfg = config.copy()
    with read_write(cfg):
        cfg.habitat.dataset.split = split
        # Workers see only ``habitat.*`` (RLEnv takes that subtree): resolve ${cm2.*} interpolations here
        # (after setting the split, which measures such as ndtw interpolate).
        OmegaConf.resolve(cfg)
        it = cfg.habitat.environment.iterator_options
        it.shuffle = False
        it.group_by_scene = True
        it.max_scene_repeat_episodes = -1
        it.max_scene_repeat_steps = -1
        # habitat's InstructionSensor returns a raw string that batch_obs cannot batch; instruction_tokens
        # carries the instruction instead.
        cfg.habitat.task.lab_sensors = {
            k: v for k, v in cfg.habitat.task.lab_sensors.items() if v.type != "InstructionSensor"
        }
    return cfg


def split_episodes(cfg: Any, limit: int = -1, spread_over_scenes: bool = False) -> list[Any]:
    """The episodes of ``cfg``'s split in sorted id order; an empty split is an error. With ``limit`` > 0 only
    that many: the first ids, or with ``spread_over_scenes`` a round-robin over the scenes (sorted) of each
    scene's sorted ids, so that every scene gives its share."""
    episodes = sorted(dataset_episodes(cfg), key=lambda e: str(e.episode_id))
    if not episodes:
        raise ValueError(
            f"split {cfg.habitat.dataset.split!r} of {cfg.habitat.dataset.data_path} has no episodes"
        )
    if limit <= 0 or limit >= len(episodes):
        return episodes
    if not spread_over_scenes:
        return episodes[:limit]
    by_scene: dict[str, list[Any]] = {}
    for e in episodes:  # each scene's list stays in id order
        by_scene.setdefault(str(e.scene_id), []).append(e)
    queues = [by_scene[scene] for scene in sorted(by_scene)]
    picked: list[Any] = []
    for depth in range(max(len(q) for q in queues)):
        picked += [q[depth] for q in queues if depth < len(q)]
    return sorted(picked[:limit], key=lambda e: str(e.episode_id))


def split_episode_ids(cfg: Any, limit: int = -1, spread_over_scenes: bool = False) -> list[str]:
    """The ids of :func:`split_episodes`."""
    return [str(e.episode_id) for e in split_episodes(cfg, limit, spread_over_scenes)]


def data_episodes(config: Any) -> list[Any]:
    """The episodes training data comes from: ``cm2.data.num_episodes`` of ``cm2.data.split``, picked as
    ``cm2.data.spread_over_scenes`` says (collection and ground-truth samples alike)."""
    dc = config.cm2.data
    return split_episodes(split_config(config, dc.split), int(dc.num_episodes), bool(dc.spread_over_scenes))


def distributed_ranks() -> tuple[int, int]:
    """(rank, world size) in the initialised torch.distributed group; (0, 1) without one."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def episode_share(episode_ids: list[str], rank: int, world_size: int) -> list[str]:
    """Rank ``rank``'s share of ``episode_ids``: every ``world_size``-th id from its rank on (sizes differ by at
    most one). Dealt out rather than cut in blocks, so that each rank gets a share of every house: houses differ
    in how long their episodes run (a house whose episodes time out at 500 steps), and blocks of whole houses can
    leave one rank working alone for much of an evaluation. Each rank's environments still take their episodes
    grouped by scene (:func:`split_config`).
    The share depends only on the list, never on what is already done: a resumed run hands every rank the same
    episodes again and each skips those it (or any rank) finished."""
    return episode_ids[rank::world_size]


def gather_episode_results(local: dict[str, Any]) -> dict[str, Any]:
    """Every rank's ``{episode_id: result}`` merged (a collective: every rank calls it); ``local`` itself in a
    single process. A rank that is done waits here for the others up to the group's timeout (evaluation's:
    :data:`~cm2_habitat.local_ranks.EXCHANGE_TIMEOUT`)."""
    _, world_size = distributed_ranks()
    if world_size == 1:
        return dict(local)
    parts: list[Any] = [None] * world_size
    torch.distributed.all_gather_object(parts, local)
    merged: dict[str, Any] = {}
    for part in parts:
        merged.update(part)
    return merged


def from_rank0(value: Any) -> Any:
    """Rank 0's ``value`` on every rank (a collective); ``value`` in a single process."""
    _, world_size = distributed_ranks()
    if world_size == 1:
        return value
    box = [value]
    torch.distributed.broadcast_object_list(box, src=0)
    return box[0]


def action_of(action: Any) -> int:
    """The discrete action of a step's action (an int, or habitat's ``{"action": a, "action_args": ...}``)."""
    return int(action["action"] if isinstance(action, dict) else action)


class EpisodeAgent:
    """What :func:`run_episodes` calls; the defaults do nothing. Env indices are those of the running envs."""

    # Whether this process's torch threads leave a core to every env worker (envs.leave_cores_to_workers), or
    # take every core (envs.use_all_cores, right when the loop alternates act here and step in the workers, so
    # that the workers are idle while this process computes; with planned actions both run at once).
    leaves_cores_to_workers: bool = True

    def begin(self, envs: VectorEnv) -> None:
        """Once, before the first reset."""

    def act(
        self, observations: dict, episodes: list[Any], steps: list[int], first: torch.Tensor
    ) -> list[Any]:
        """The actions of every running env. observations: batched (``batch_obs``); episodes: each env's
        current episode (all info); steps: the step index within it; first (B,) bool: an episode's first step."""
        raise NotImplementedError

    def planned_actions(self, episodes: list[Any], steps: list[int]) -> list[Any] | None:
        """This step's actions when they do not depend on its observations (replayed reference actions), else
        None. With them the loop sends the actions first, so the workers render the next step while
        :meth:`observe` takes this one in."""
        return None

    def observe(self, observations: dict, episodes: list[Any], steps: list[int], first: torch.Tensor) -> None:
        """Take a step's observations in; called instead of :meth:`act` when :meth:`planned_actions` gave the
        actions (same arguments). The envs are stepping meanwhile: never call them (``envs.call``) here."""
        raise NotImplementedError

    def should_stop(self) -> bool:
        """True ends every running episode after this step's :meth:`act` or :meth:`observe` (with an empty
        info)."""
        return False

    def after_step(self, infos: list[dict]) -> None:
        """The step's info of every env (taken in the worker before an auto-reset)."""

    def end_episode(self, i: int, episode: Any, info: dict, stopped: bool) -> None:
        """Env ``i`` finished ``episode``; stopped: its last action was STOP."""

    def drop_env(self, i: int) -> None:
        """Env ``i`` is paused (all its episodes are done): drop its state; later envs shift down by one."""


def _current_episodes(envs: VectorEnv) -> list[Any]:
    return envs.call(["current_episode"] * envs.num_envs, [{"all_info": True}] * envs.num_envs)


class EnvironmentWorkerError(RuntimeError):
    """An environment worker failed: the message names its episode, scene and error."""


@contextlib.contextmanager
def _worker_errors_reported(desc: str) -> Iterator[None]:
    """Workers started inside report their failures to a folder; a dead worker becomes one error naming its
    episode, scene and error instead of the pipes' EOFError."""
    with tempfile.TemporaryDirectory(prefix="cm2_worker_errors_") as folder:
        previous = os.environ.get(WORKER_ERRORS_ENV)
        os.environ[WORKER_ERRORS_ENV] = folder  # handed to the workers built inside (construct_envs)
        try:
            yield
        except WORKER_GONE as err:
            reported = read_worker_errors(folder) or [f"no report (the worker died: {type(err).__name__})"]
            raise EnvironmentWorkerError(
                f"an environment worker failed during {desc}: " + "; ".join(reported)
            ) from None
        finally:
            if previous is None:
                os.environ.pop(WORKER_ERRORS_ENV, None)
            else:
                os.environ[WORKER_ERRORS_ENV] = previous


def run_episodes(cfg: Any, episode_ids: list[str], agent: EpisodeAgent, desc: str) -> None:
    """Run every episode of ``episode_ids`` once (``cfg``: a :func:`split_config`), stepping with ``agent``.
    A worker that fails is an :class:`EnvironmentWorkerError` naming the episode, scene and error."""
    with _worker_errors_reported(desc):
        _run_episodes(cfg, episode_ids, agent, desc)


def _run_episodes(cfg: Any, episode_ids: list[str], agent: EpisodeAgent, desc: str) -> None:
    envs = construct_envs(
        cfg, episode_ids=episode_ids, shuffle_scenes=False, leave_cores=agent.leaves_cores_to_workers
    )
    failed = False
    try:
        agent.begin(envs)
        remaining = list(envs.number_of_episodes)
        observations = envs.reset()
        episodes = _current_episodes(envs)
        steps, first = [0] * envs.num_envs, [True] * envs.num_envs
        rank, world_size = distributed_ranks()
        if world_size > 1:
            desc = f"{desc} (rank {rank}/{world_size})"
        bar = tqdm.tqdm(total=sum(remaining), desc=desc, dynamic_ncols=True, position=rank)
        while envs.num_envs > 0:
            step = (batch_obs(observations), episodes, steps, torch.tensor(first))
            planned = agent.planned_actions(episodes, steps)
            if planned is None:
                actions = agent.act(*step)
            else:  # the workers step while this process takes the observations in
                actions = planned
                envs.async_step(actions)
                agent.observe(*step)
            if agent.should_stop():
                if planned is not None:
                    envs.wait_step()  # drain the pipes; the step is not counted
                for i in range(envs.num_envs):
                    agent.end_episode(i, episodes[i], {}, stopped=False)
                break
            results = envs.step(actions) if planned is None else envs.wait_step()
            observations = [r[0] for r in results]
            first = [bool(r[2]) for r in results]
            infos = [r[3] for r in results]
            agent.after_step(infos)
            finished = [i for i, done in enumerate(first) if done]
            for i in finished:
                agent.end_episode(i, episodes[i], infos[i], action_of(actions[i]) == int(Action.STOP))
                remaining[i] -= 1
                bar.update(1)
            steps = [0 if done else t + 1 for done, t in zip(first, steps)]
            if not finished:
                continue
            new = _current_episodes(envs)
            episodes = [new[i] if first[i] else episodes[i] for i in range(len(episodes))]
            for i in sorted((i for i in finished if remaining[i] <= 0), reverse=True):
                envs.pause_at(i)
                agent.drop_env(i)
                for per_env in (remaining, episodes, steps, first, observations):
                    del per_env[i]
        bar.close()
    except WORKER_GONE:
        failed = True
        raise
    finally:
        # After a worker died the others are alive: end them rather than wait on the dead one's pipe.
        if failed and isinstance(envs, CM2VectorEnv):
            envs.abandon()
        else:
            envs.close()


__all__ = [
    "EnvironmentWorkerError",
    "EpisodeAgent",
    "action_of",
    "data_episodes",
    "distributed_ranks",
    "episode_share",
    "from_rank0",
    "gather_episode_results",
    "run_episodes",
    "split_config",
    "split_episode_ids",
    "split_episodes",
]
