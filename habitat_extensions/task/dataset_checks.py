"""Structural checks of an R2R-VLNCE split (the embedded one or the real R2R_VLNCE_v1-3), with a hook for
navigability.

Each problem names the file and the episode id. Scene files are resolved exactly as habitat's ``R2RVLN-v1``
loader does (strip a leading ``data/scene_datasets/``, join ``scenes_dir``). Start, goal and reference nodes
are checked for navigability where a registered *pathfinder provider* (:func:`register_pathfinder_provider`)
returns a pathfinder for the scene: the embedded world registers one for its houses when
:mod:`habitat_extensions.embedded.scenes` is imported (:mod:`habitat_extensions.registration` imports it), so this
module never imports a simulator. A scene no
provider knows (a real MP3D scene without habitat-sim) gets only its file checked. The ``_gt`` checks
(:func:`check_gt_file`) need no scene at all.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np
from habitat.datasets.vln.r2r_vln_dataset import DEFAULT_SCENE_PATH_PREFIX  # what R2RVLN-v1 strips

from habitat_extensions.conventions import Action
from habitat_extensions.io import DatasetError, read_json_gz

NAVIGABLE_TOLERANCE_M = 0.3  # a point counts as navigable if it snaps this close on the scene's navmesh

# scene file -> a pathfinder with habitat-sim's ``is_navigable`` / ``snap_point``, or None (not its scene).
PathfinderProvider = Callable[[str], Optional[Any]]
_PATHFINDER_PROVIDERS: list[PathfinderProvider] = []


def register_pathfinder_provider(provider: PathfinderProvider) -> PathfinderProvider:
    """Add a source of pathfinders for the navigability checks (idempotent; usable as a decorator)."""
    if provider not in _PATHFINDER_PROVIDERS:
        _PATHFINDER_PROVIDERS.append(provider)
    return provider


@dataclass(frozen=True)
class Problem:
    file: str
    episode_id: Any
    message: str

    def __str__(self) -> str:
        where = self.file if self.episode_id is None else f"{self.file}: episode {self.episode_id}"
        return f"{where}: {self.message}"


def dataset_scene_path(scene_id: str, scenes_dir: str) -> str:
    """The scene file habitat's R2RVLN-v1 loader opens for an episode's ``scene_id`` (not the embedded
    simulator's own look-up of ``config.scene``: that is ``simulator.find_embedded_scene_file``)."""
    if scene_id.startswith(DEFAULT_SCENE_PATH_PREFIX):
        scene_id = scene_id[len(DEFAULT_SCENE_PATH_PREFIX) :]
    return os.path.join(scenes_dir, scene_id)


def _is_vec(v: Any, n: int) -> bool:
    return (
        isinstance(v, (list, tuple))
        and len(v) == n
        and all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in v)
    )


class _SceneCache:
    """Pathfinders by scene file from the registered providers, loaded once; None where none knows it."""

    def __init__(self) -> None:
        self._cache: dict[str, Any] = {}

    def pathfinder(self, scene_path: str) -> Optional[Any]:
        if scene_path not in self._cache:
            pf = None
            for provider in _PATHFINDER_PROVIDERS:
                pf = provider(scene_path)
                if pf is not None:
                    break
            self._cache[scene_path] = pf
        return self._cache[scene_path]


def _navigable(pf: Any, p: Sequence[float]) -> bool:
    p = np.asarray(p, dtype=np.float64)
    if pf.is_navigable(p):
        return True
    snapped = np.asarray(pf.snap_point(p), dtype=np.float64)
    return bool(np.all(np.isfinite(snapped)) and np.linalg.norm(snapped - p) <= NAVIGABLE_TOLERANCE_M)


def _check_episode(
    ep: Any,
    file: str,
    scenes_dir: str,
    scenes: _SceneCache,
    num_vocab: Optional[int],
    problems: list[Problem],
) -> None:
    eid = ep.get("episode_id") if isinstance(ep, dict) else None

    def bad(msg: str) -> None:
        problems.append(Problem(file, eid, msg))

    if not isinstance(ep, dict):
        bad(f"episode is a {type(ep).__name__}, not an object")
        return
    for key in ("episode_id", "trajectory_id", "scene_id", "start_position", "start_rotation", "goals",
                "reference_path", "instruction"):  # fmt: skip
        if ep.get(key) is None:
            bad(f"missing field {key!r} (habitat's loader needs it non-null)")
    if not _is_vec(ep.get("start_position"), 3):
        bad(f"start_position {ep.get('start_position')!r} is not [x, y, z]")
    rot = ep.get("start_rotation")
    if not _is_vec(rot, 4):
        bad(f"start_rotation {rot!r} is not [x, y, z, w]")
    elif abs(float(np.linalg.norm(rot)) - 1.0) > 1e-3:
        bad(f"start_rotation {rot!r} is not a unit quaternion")
    goals = ep.get("goals")
    if goals is not None and not isinstance(goals, list):
        bad("goals is not a list")
        goals = None
    for g in goals or []:
        if not isinstance(g, dict) or not _is_vec(g.get("position"), 3):
            bad(f"goal {g!r} has no position [x, y, z]")
    ref = ep.get("reference_path")
    if ref is not None and (not isinstance(ref, list) or not all(_is_vec(p, 3) for p in ref)):
        bad("reference_path is not a list of [x, y, z]")
        ref = None
    ins = ep.get("instruction")
    if isinstance(ins, dict):
        if not isinstance(ins.get("instruction_text"), str) or not ins["instruction_text"].strip():
            bad("instruction.instruction_text is missing or empty")
        toks = ins.get("instruction_tokens")
        if toks is not None:
            if not isinstance(toks, list) or not all(isinstance(t, int) for t in toks):
                bad("instruction.instruction_tokens is not a list of ints")
            elif num_vocab is not None and toks and (min(toks) < 0 or max(toks) >= num_vocab):
                bad(
                    f"instruction token {max(toks) if max(toks) >= num_vocab else min(toks)} outside vocab 0..{num_vocab - 1}"
                )
    elif ins is not None:
        bad("instruction is not an object")
    scene_id = ep.get("scene_id")
    if not isinstance(scene_id, str):
        return
    scene_path = dataset_scene_path(scene_id, scenes_dir)
    if not os.path.isfile(scene_path):
        bad(f"unknown scene {scene_id!r}: scene file {scene_path} not found")
        return
    try:
        pf = scenes.pathfinder(scene_path)
    except Exception as err:  # a broken house json is a problem of the dataset, reported, not raised
        bad(f"scene {scene_path}: cannot load its house ({err})")
        return
    if pf is None:
        return
    if _is_vec(ep.get("start_position"), 3) and not _navigable(pf, ep["start_position"]):
        bad(f"start_position {ep['start_position']} is not navigable in {scene_id}")
    for g in goals or []:
        if isinstance(g, dict) and _is_vec(g.get("position"), 3) and not _navigable(pf, g["position"]):
            bad(f"goal {g['position']} is not navigable in {scene_id}")
    for i, p in enumerate(ref or []):
        if not _navigable(pf, p):
            bad(f"reference_path[{i}] {p} is not navigable in {scene_id}")
    if ref and _is_vec(ep.get("start_position"), 3):
        if np.linalg.norm(np.subtract(ref[0], ep["start_position"])) > 1e-3:
            bad("reference_path[0] is not the start position")
        if goals and np.linalg.norm(np.subtract(ref[-1], goals[0]["position"])) > 1e-3:
            bad("reference_path[-1] is not the goal position")


def check_gt_file(gt_file: str, episodes: list[Any], problems: list[Problem]) -> None:
    """Append the problems of a ``{split}_gt.json.gz`` file (locations start at the start position, actions
    end with STOP, forward_steps counts MOVE_FORWARD) for the split's ``episodes``."""
    try:
        gt = read_json_gz(gt_file)
    except DatasetError as err:
        problems.append(Problem(gt_file, None, str(err).split(": ", 1)[-1]))
        return
    if not isinstance(gt, dict):
        problems.append(Problem(gt_file, None, "top level is not an object keyed by episode id"))
        return
    for ep in episodes:
        if not isinstance(ep, dict):
            continue
        eid = ep.get("episode_id")
        entry = gt.get(str(eid))
        if entry is None:
            problems.append(Problem(gt_file, eid, "no ground-truth entry"))
            continue
        locs, acts = entry.get("locations"), entry.get("actions")
        if not isinstance(locs, list) or not locs or not all(_is_vec(p, 3) for p in locs):
            problems.append(Problem(gt_file, eid, "locations is not a non-empty list of [x, y, z]"))
            continue
        if not isinstance(acts, list) or not acts or not all(isinstance(a, int) for a in acts):
            problems.append(Problem(gt_file, eid, "actions is not a non-empty list of ints"))
            continue
        if acts[-1] != Action.STOP:
            problems.append(Problem(gt_file, eid, f"actions end with {acts[-1]}, not STOP (0)"))
        if entry.get("forward_steps") != sum(1 for a in acts if a == Action.MOVE_FORWARD):
            problems.append(
                Problem(gt_file, eid, "forward_steps differs from the number of MOVE_FORWARD actions")
            )
        start = ep.get("start_position")
        if _is_vec(start, 3) and np.linalg.norm(np.subtract(locs[0], start)) > 1e-3:
            problems.append(Problem(gt_file, eid, "locations[0] is not the episode's start_position"))


def check_split_data(data: Any, file: str, scenes_dir: str) -> list[Problem]:
    """The problems of an already parsed split file (``file`` only names it in the reports)."""
    problems: list[Problem] = []
    if not isinstance(data, dict) or not isinstance(data.get("episodes"), list):
        return [Problem(file, None, "top level has no 'episodes' list")]
    vocab = data.get("instruction_vocab")
    num_vocab = None
    if not isinstance(vocab, dict) or not isinstance(vocab.get("word_list"), list):
        problems.append(
            Problem(file, None, "missing instruction_vocab.word_list (habitat's VocabDict needs it)")
        )
    else:
        num_vocab = len(vocab["word_list"])
        if "<unk>" not in vocab["word_list"]:
            num_vocab += 1  # VocabDict prepends <unk>
    if not os.path.isdir(scenes_dir):
        problems.append(Problem(file, None, f"scenes_dir {scenes_dir} is not a directory"))
    seen: set[Any] = set()
    scenes = _SceneCache()
    for ep in data["episodes"]:
        eid = ep.get("episode_id") if isinstance(ep, dict) else None
        if eid is not None and eid in seen:
            problems.append(Problem(file, eid, "duplicate episode_id"))
        seen.add(eid)
        _check_episode(ep, file, scenes_dir, scenes, num_vocab, problems)
    return problems
