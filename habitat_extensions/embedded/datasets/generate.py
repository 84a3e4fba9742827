"""Generate the embedded world's R2R-VLNCE dataset: procedural houses + episodes in R2R_VLNCE_v1-3's format.

Usage::

    python -m habitat_extensions.embedded.datasets.generate --out data --scenes 30 --episodes-per-scene 90 --seed 0
    python -m habitat_extensions.embedded.datasets.generate --out data --large --workers 2   # 300 scenes, ~1e5 episodes

Layout written under ``--out`` (the paths VLN-CE uses, with ``mp3d`` -> ``cm2_embedded``)::

    scene_datasets/cm2_embedded/<scene>/<scene>.glb (+ .json, the House); <scene> = cm2e_s<seed>_<index>
    scene_datasets_habitat_sim/cm2_embedded/<scene>/<scene>.glb, .house, _semantic.ply (+ .navmesh where
        habitat_sim is importable): the same house as habitat-sim loads an MP3D scan (embedded.habitat_sim_export);
        habitat.dataset.scenes_dir=<out>/scene_datasets_habitat_sim runs the same episodes on Sim-v0
    datasets/R2R_VLNCE_v1-3_embedded/{train,val_seen,val_unseen}/{split}.json.gz, {split}_gt.json.gz
    datasets/R2R_VLNCE_v1-3_embedded/test/test.json.gz (goals / reference_path withheld), test_withheld.json.gz
    datasets/R2R_VLNCE_v1-3_embedded/manifest.json (written last: generator version, params, statistics)
    datasets/.R2R_VLNCE_v1-3_embedded.work/ (manifest + one shard per finished scene; what a resume reuses;
                                             removed after success unless --keep-work)

Resumable and atomic: every shard and final file is written to a temp file and ``os.replace``d; the final
split folder is assembled in a staging folder and renamed into place only when every file is complete, so a
killed run never leaves a partial split, and a rerun skips finished scenes and gives byte-identical files.

Scene names carry the generation seed, so datasets of other seeds (another ``--name``) share ``--out``
without touching each other's houses; a scene file that exists with other content (e.g. another
``--min-rooms``) is never overwritten: the run stops with an error naming the file.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import re
import shutil
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from habitat_extensions.conventions import (
    MAX_EPISODE_STEPS,
    SUCCESS_DISTANCE_M,
    Action,
    quaternion_coeffs_from_yaw,
)
from habitat_extensions.embedded.datasets import _world
from habitat_extensions.embedded.datasets import instructions as instr
from habitat_extensions.embedded.habitat_sim_export import HABITAT_SIM_SCENES_ROOT, habitat_sim_available
from habitat_extensions.io import DatasetError, read_json_gz, write_json, write_json_gz
from habitat_extensions.utils import FolderLockedError, folder_lock

GENERATOR_VERSION = "1.0"
# The manifest's generator identity: the module path of the first layout, kept so that datasets generated
# before the package split still match their manifest (it names the generator, not an import path).
GENERATOR_ID = "habitat_extensions.datasets.generate"
DATASET_NAME = "R2R_VLNCE_v1-3_embedded"
SCENE_DATASET = "cm2_embedded"
SPLITS: tuple[str, ...] = ("train", "val_seen", "val_unseen", "test")
GOAL_RADIUS_M = SUCCESS_DISTANCE_M  # R2R-CE's goal radius is its success distance
WAYPOINT_RADIUS_M = 0.5  # the follower counts an intermediate reference node reached within this
STOP_RADIUS_M = 0.25  # ... and stops this close to the goal (one forward step)


@dataclass(frozen=True)
class GenerationParams:
    """Everything that determines the output; a resume with different params is refused."""

    scenes: int = 30
    episodes_per_scene: int = 90
    seed: int = 0
    instructions_per_path: int = 3
    min_geodesic_m: float = 5.0
    max_geodesic_m: float = 15.0
    min_nodes: int = 4
    max_nodes: int = 7
    val_seen_fraction: float = 0.1
    val_unseen_fraction: float = 0.12
    test_fraction: float = 0.12
    min_rooms: int = 4
    max_rooms: int = 10
    max_follower_steps: int = MAX_EPISODE_STEPS
    # Train-only houses added after the ``scenes`` above (indices scenes .. scenes + extra - 1): more training
    # data while val_seen / val_unseen / test stay the base dataset's, file for file (see :func:`assemble`).
    extra_train_scenes: int = 0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if not d["extra_train_scenes"]:
            del d["extra_train_scenes"]  # datasets (and experiment hashes) from before the field stay valid
        return d

    @property
    def total_scenes(self) -> int:
        return self.scenes + self.extra_train_scenes


@dataclass
class Layout:
    """Where everything goes under ``--out``."""

    out: Path
    name: str = DATASET_NAME

    @property
    def scenes_root(self) -> Path:
        return self.out / "scene_datasets"

    @property
    def scenes_dir(self) -> Path:
        return self.scenes_root / SCENE_DATASET

    @property
    def dataset_dir(self) -> Path:
        return self.out / "datasets" / self.name

    @property
    def work_dir(self) -> Path:
        return self.out / "datasets" / f".{self.name}.work"

    @property
    def staging_dir(self) -> Path:
        return self.out / "datasets" / f".{self.name}.staging"

    @property
    def lock_file(self) -> Path:
        return self.out / "datasets" / f".{self.name}.lock"

    def shard(self, scene: str) -> Path:
        return self.work_dir / "shards" / f"{scene}.json.gz"

    def data_path_pattern(self) -> str:
        return str(self.dataset_dir / "{split}" / "{split}.json.gz")


def scene_name(index: int, seed: int) -> str:
    """The house of scene ``index`` of a generation ``seed``: unique per (seed, index), so datasets generated
    with other seeds under the same ``--out`` never share (and overwrite) a scene."""
    return f"cm2e_s{seed}_{index:04d}"


_SCENE_INDEX = re.compile(r"_(\d+)$")


def scene_index(scene: str) -> int:
    """Inverse of :func:`scene_name` (also reads the seedless ``cm2e_<index>`` of generator 1.0 datasets)."""
    m = _SCENE_INDEX.search(scene)
    if m is None:
        raise ValueError(f"{scene!r} is not a generated scene name")
    return int(m.group(1))


def scene_id_for(scene: str) -> str:
    """The stored scene_id, VLN-CE style (``mp3d/<scan>/<scan>.glb``), relative to ``scenes_dir``."""
    return f"{SCENE_DATASET}/{scene}/{scene}.glb"


# The role of the extra train houses: train trajectories only (no val_seen paths, so val_seen stays the base's).
EXTRA_TRAIN_ROLE = "train_extra"


def assign_scene_splits(params: GenerationParams) -> dict[str, str]:
    """Scene -> "train" | "val_unseen" | "test" (disjoint scene sets, as in R2R), deterministic from the seed;
    the extra train houses (``params.extra_train_scenes``) are ``train_extra``."""
    n = params.scenes
    order = np.random.default_rng(np.random.SeedSequence([params.seed, 0xC0FFEE])).permutation(n)
    n_unseen = max(1, round(params.val_unseen_fraction * n)) if n >= 2 else 0
    n_test = max(1, round(params.test_fraction * n)) if n >= 3 else 0
    roles = {}
    for rank, idx in enumerate(order):
        role = "val_unseen" if rank < n_unseen else "test" if rank < n_unseen + n_test else "train"
        roles[scene_name(int(idx), params.seed)] = role
    for idx in range(n, params.total_scenes):
        roles[scene_name(idx, params.seed)] = EXTRA_TRAIN_ROLE
    return dict(sorted(roles.items()))


def trajectories_per_split(params: GenerationParams, role: str) -> dict[str, int]:
    """How many paths a scene of ``role`` gets per split (each path gets ``instructions_per_path`` episodes)."""
    n = max(1, math.ceil(params.episodes_per_scene / params.instructions_per_path))
    if role == EXTRA_TRAIN_ROLE:
        return {"train": n}
    if role == "train":
        return {"train": n, "val_seen": max(1, round(params.val_seen_fraction * n))}
    return {role: n}


# ------------------------------------------------------------------------------------------------------------
# Paths
# ------------------------------------------------------------------------------------------------------------


def _arc(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def _turn_abs(points: np.ndarray, i: int) -> float:
    a, b = points[i] - points[i - 1], points[i + 1] - points[i]
    return abs(instr.signed_turn_deg((a[0], a[2]), (b[0], b[2])))


def choose_reference_nodes(path: Sequence[Any], n_nodes: int) -> list[np.ndarray]:
    """``n_nodes`` points along a shortest path: start, the sharpest corners, midpoints of long legs, goal.

    Corners are kept first (the turns an instruction describes happen at nodes); if there are too few, the
    longest leg is split at its arc-length midpoint (a point on the path, hence navigable).
    """
    pts = np.asarray([np.asarray(p, dtype=np.float64) for p in path])
    if len(pts) < 2:
        raise ValueError("a path needs at least two points")
    s = _arc(pts)
    keep = list(range(len(pts)))
    while len(keep) > n_nodes:  # drop the gentlest interior corner
        interior = keep[1:-1]
        sub = pts[keep]
        turns = [_turn_abs(sub, j) for j in range(1, len(keep) - 1)]
        keep.remove(interior[int(np.argmin(turns))])
    nodes_s = [float(s[k]) for k in keep]
    while len(nodes_s) < n_nodes:  # split the longest leg
        gaps = np.diff(nodes_s)
        j = int(np.argmax(gaps))
        nodes_s.insert(j + 1, nodes_s[j] + gaps[j] / 2.0)
    return [np.array([np.interp(v, s, pts[:, d]) for d in range(3)]) for v in nodes_s]


def n_nodes_for(length_m: float, rng: np.random.Generator, params: GenerationParams) -> int:
    """R2R-like node counts: ~2.25 m between nodes (R2R's nav-graph spacing), jittered, within bounds."""
    n = round(length_m / 2.25) + 1 + int(rng.integers(-1, 2))
    return int(np.clip(n, params.min_nodes, params.max_nodes))


# ------------------------------------------------------------------------------------------------------------
# One scene
# ------------------------------------------------------------------------------------------------------------


def _follow(agent: Any, start: np.ndarray, rotation: np.ndarray, nodes: Sequence[np.ndarray], max_steps: int):
    """Greedy-follow the reference nodes; ``(locations, actions)`` or None if not finished within max_steps.

    ``locations[0]`` is the start, then the position after every non-STOP action, so
    ``len(locations) == len(actions)`` and ``actions[-1] == STOP``.
    """
    pos = agent.reset(start, rotation)
    locations = [pos]
    actions: list[int] = []
    for k, node in enumerate(nodes[1:]):
        last = k == len(nodes) - 2
        radius = STOP_RADIUS_M if last else WAYPOINT_RADIUS_M
        while True:
            action = agent.next_action(node, radius)
            if action is None:
                return None
            if action == Action.STOP:
                break
            pos = agent.step(int(action))
            actions.append(int(action))
            locations.append(pos)
            if len(actions) >= max_steps:
                return None
    actions.append(int(Action.STOP))
    if float(np.linalg.norm(np.asarray(locations[-1]) - np.asarray(nodes[-1]))) > SUCCESS_DISTANCE_M:
        return None
    return locations, actions


def _as_list(p: Any) -> list[float]:
    return [float(v) for v in np.asarray(p, dtype=np.float64).reshape(-1)]


def build_scene(index: int, role: str, params: GenerationParams, layout: Layout) -> dict[str, Any]:
    """Build one house and its paths (with instructions and follower ground truth); returns the shard."""
    scene = scene_name(index, params.seed)
    house = _world.make_house(params, index, scene)
    glb = _world.write_scene_files(house, layout.scenes_dir)
    agent = _world.make_agent(glb)
    pathfinder = agent.pathfinder  # the simulator's own, so sampled points obey its agent radius
    ss = np.random.SeedSequence([params.seed, index, 1])
    rng = np.random.default_rng(ss)
    pathfinder.seed(int(rng.integers(0, 2**31 - 1)))
    stats: Counter[str] = Counter()
    trajectories: list[dict[str, Any]] = []
    for split, wanted in trajectories_per_split(params, role).items():
        made = 0
        tries = 0
        while made < wanted and tries < wanted * 60:
            tries += 1
            start = np.asarray(pathfinder.get_random_navigable_point(), dtype=np.float64)
            goal = np.asarray(pathfinder.get_random_navigable_point(), dtype=np.float64)
            geo = float(pathfinder.geodesic_distance(start, goal))
            # Mostly 5-15 m as R2R; after many misses (a small house) accept >= 3 m paths too.
            lo = params.min_geodesic_m if tries < wanted * 30 else min(3.0, params.min_geodesic_m)
            if not math.isfinite(geo) or not lo <= geo <= params.max_geodesic_m:
                stats["rejected_length"] += 1
                continue
            path = pathfinder.find_path(start, goal)
            if len(path) < 2:
                stats["rejected_path"] += 1
                continue
            nodes = choose_reference_nodes(path, n_nodes_for(geo, rng, params))
            nodes = [np.asarray(pathfinder.snap_point(p), dtype=np.float64) for p in nodes]
            nodes[0], nodes[-1] = start, goal
            yaw = float(rng.uniform(-math.pi, math.pi))
            rotation = quaternion_coeffs_from_yaw(yaw)
            followed = _follow(agent, start, rotation, nodes, params.max_follower_steps)
            if followed is None:
                stats["rejected_follower"] += 1
                continue
            locations, actions = followed
            legs = [pathfinder.find_path(nodes[i], nodes[i + 1]) for i in range(len(nodes) - 1)]
            facts = instr.describe_path(house, legs)
            text_seed = int(rng.integers(0, 2**31 - 1))
            texts = instr.generate_instructions(facts, seed=text_seed, count=params.instructions_per_path)
            trajectories.append(
                {
                    "split": split,
                    "start_position": _as_list(start),
                    "start_rotation": _as_list(rotation),
                    "geodesic_distance": geo,
                    "goal": _as_list(goal),
                    "reference_path": [_as_list(p) for p in nodes],
                    "instructions": texts,
                    "locations": [_as_list(p) for p in locations],
                    "actions": actions,
                }
            )
            made += 1
        stats[f"short_{split}"] += wanted - made
    return {
        "version": GENERATOR_VERSION,
        "params": params.to_dict(),
        "scene": scene,
        "index": index,
        "role": role,
        "trajectories": trajectories,
        "stats": dict(sorted(stats.items())),
    }


def _scene_job(job: tuple[int, str, dict[str, Any], str, str]) -> str:
    """Pool worker: build one scene and write its shard atomically; returns the scene name."""
    index, role, params_dict, out, name = job
    params = GenerationParams(**params_dict)
    layout = Layout(Path(out), name)
    shard = build_scene(index, role, params, layout)
    write_json_gz(layout.shard(shard["scene"]), shard, compresslevel=1)
    # Test hook: slow a run down so a test can kill it between shards (never set in normal use).
    delay = float(os.environ.get("CM2_GENERATE_SCENE_DELAY_S", "0") or 0)
    if delay > 0:
        time.sleep(delay)
    return shard["scene"]


# ------------------------------------------------------------------------------------------------------------
# Assembly
# ------------------------------------------------------------------------------------------------------------


@dataclass
class Assembled:
    files: dict[str, Any] = field(default_factory=dict)  # relative path -> JSON object
    stats: dict[str, Any] = field(default_factory=dict)


def _histogram(values: Sequence[float], edges: Sequence[float]) -> dict[str, int]:
    counts, _ = np.histogram(np.asarray(values, dtype=np.float64), bins=np.asarray(edges, dtype=np.float64))
    return {f"{edges[i]:g}-{edges[i + 1]:g}": int(c) for i, c in enumerate(counts)}


def assemble(shards: Sequence[dict[str, Any]]) -> Assembled:
    """Shards (sorted by scene index) -> the final split files; episode / trajectory ids unique across splits."""
    shards = sorted(shards, key=lambda s: s["index"])
    base = [s for s in shards if s["role"] != EXTRA_TRAIN_ROLE]
    extra = [s for s in shards if s["role"] == EXTRA_TRAIN_ROLE]
    by_split: dict[str, list[tuple[str, dict[str, Any]]]] = {s: [] for s in SPLITS}
    for shard in base:
        for traj in shard["trajectories"]:
            by_split[traj["split"]].append((shard["scene"], traj))
    # The vocabulary and every id come from the base houses first, so a dataset with extra train houses has
    # the base's val_seen / val_unseen / test files unchanged; the extra train episodes are numbered after.
    vocab = instr.build_vocab(text for _, t in by_split["train"] for text in t["instructions"])
    ordered = [(split, scene, traj) for split in SPLITS for scene, traj in by_split[split]]
    ordered += [("train", s["scene"], traj) for s in extra for traj in s["trajectories"]]
    out = Assembled()
    episode_id = 0
    trajectory_id = 0
    words: list[int] = []
    lengths: list[float] = []
    nodes: list[int] = []
    steps: list[int] = []
    counts: dict[str, int] = {}
    split_episodes: dict[str, list[dict[str, Any]]] = {s: [] for s in SPLITS}
    split_gt: dict[str, dict[str, Any]] = {s: {} for s in SPLITS}
    for split, scene, traj in ordered:
        episodes, gt = split_episodes[split], split_gt[split]
        trajectory_id += 1
        goals = [{"position": traj["goal"], "radius": GOAL_RADIUS_M}]
        forward_steps = sum(1 for a in traj["actions"] if a == Action.MOVE_FORWARD)
        lengths.append(traj["geodesic_distance"])
        nodes.append(len(traj["reference_path"]))
        steps.append(len(traj["actions"]))
        for text in traj["instructions"]:
            episode_id += 1
            words.append(instr.word_count(text))
            withheld = split == "test"
            episodes.append(
                {
                    "episode_id": episode_id,
                    "trajectory_id": trajectory_id,
                    "scene_id": scene_id_for(scene),
                    "start_position": traj["start_position"],
                    "start_rotation": traj["start_rotation"],
                    "info": {} if withheld else {"geodesic_distance": traj["geodesic_distance"]},
                    "goals": [] if withheld else goals,
                    "reference_path": [] if withheld else traj["reference_path"],
                    "instruction": {
                        "instruction_text": text,
                        "instruction_tokens": instr.encode(text, vocab),
                    },
                }
            )
            entry = {
                "locations": traj["locations"],
                "actions": traj["actions"],
                "forward_steps": forward_steps,
            }
            if withheld:
                entry = {
                    "goals": goals,
                    "reference_path": traj["reference_path"],
                    "info": {"geodesic_distance": traj["geodesic_distance"]},
                    **entry,
                }
            gt[str(episode_id)] = entry
    for split in SPLITS:
        counts[split] = len(split_episodes[split])
        out.files[f"{split}/{split}.json.gz"] = {
            "episodes": split_episodes[split],
            "instruction_vocab": vocab,
        }
        out.files[
            f"{split}/{split}_withheld.json.gz" if split == "test" else f"{split}/{split}_gt.json.gz"
        ] = split_gt[split]
    w = np.asarray(words, dtype=np.float64)
    out.stats = {
        "episodes": counts,
        "trajectories": trajectory_id,
        "scenes": {
            s: sorted({sh["scene"] for sh in shards if sh["role"] in roles})
            for s, roles in (
                ("train", ("train", EXTRA_TRAIN_ROLE)),
                ("val_unseen", ("val_unseen",)),
                ("test", ("test",)),
            )
        },
        "vocab_size": vocab["num_vocab"],
        "instruction_words_mean": float(w.mean()) if w.size else 0.0,
        "instruction_words_std": float(w.std()) if w.size else 0.0,
        "geodesic_m_mean": float(np.mean(lengths)) if lengths else 0.0,
        "geodesic_m_histogram": _histogram(lengths, [0, 3, 5, 7.5, 10, 12.5, 15, 20]),
        "reference_nodes_histogram": {str(k): v for k, v in sorted(Counter(nodes).items())},
        "follower_steps_mean": float(np.mean(steps)) if steps else 0.0,
        "follower_steps_max": int(max(steps)) if steps else 0,
        "rejections": dict(sorted(sum((Counter(s["stats"]) for s in shards), Counter()).items())),
    }
    return out


# ------------------------------------------------------------------------------------------------------------
# Driver
# ------------------------------------------------------------------------------------------------------------


class ManifestMismatchError(RuntimeError):
    """The output folder holds a run with another generator version or other parameters."""


def _manifest_core(params: GenerationParams, name: str) -> dict[str, Any]:
    return {"generator": GENERATOR_ID, "version": GENERATOR_VERSION, "name": name,
            "params": params.to_dict()}  # fmt: skip


def _check_manifest(path: Path, core: dict[str, Any]) -> bool:
    """True if ``path`` exists and matches; raise if it exists and differs; False if absent."""
    if not path.is_file():
        return False
    try:
        found = read_json_gz(path)
    except DatasetError as err:
        raise ManifestMismatchError(
            f"{path}: unreadable manifest ({err}); delete the folder to start again"
        ) from err
    mismatch = {k: (found.get(k), v) for k, v in core.items() if found.get(k) != v}
    if mismatch:
        lines = []
        for key, (was, now) in mismatch.items():
            if key == "params" and isinstance(was, dict):
                diffs = [f"{p}={was.get(p)!r} (now {now[p]!r})" for p in now if was.get(p) != now[p]]
                lines.append("params " + ", ".join(diffs))
            else:
                lines.append(f"{key}={was!r} (now {now!r})")
        raise ManifestMismatchError(
            f"{path} was written with different settings: {'; '.join(lines)}. Rerun with the same settings to "
            "resume, or choose another --out / --name (or delete that folder) to build a different dataset."
        )
    return True


def generate(
    out: Path | str,
    params: GenerationParams,
    workers: int = 1,
    name: str = DATASET_NAME,
    progress: bool = True,
    keep_work: bool = False,
) -> dict[str, Any]:
    """Build (or resume, or confirm) the dataset under ``out``; returns the final manifest.

    One run at a time per dataset folder: a second run into the same ``--out`` / ``--name`` while the first
    is alive gets a :class:`~habitat_extensions.utils.FolderLockedError`; after a killed run the next one takes
    the lock over, resumes from the shards and removes the staging folder the killed run left.
    """
    layout = Layout(Path(out), name)
    with folder_lock(layout.lock_file, f"dataset {layout.dataset_dir}"):
        return _generate_locked(layout, params, workers, progress, keep_work)


def _generate_locked(
    layout: Layout, params: GenerationParams, workers: int, progress: bool, keep_work: bool
) -> dict[str, Any]:
    from tqdm import tqdm

    name = layout.name
    core = _manifest_core(params, name)
    final_manifest = layout.dataset_dir / "manifest.json"
    if _check_manifest(final_manifest, core):
        # Leftovers of a run killed after the split folder was in place.
        shutil.rmtree(layout.staging_dir, ignore_errors=True)
        if not keep_work:
            shutil.rmtree(layout.work_dir, ignore_errors=True)
        manifest = read_json_gz(final_manifest)
        # In case scene_datasets/ was deleted: the scenes this dataset names (its own names, whatever they are).
        _restore_scene_files(sorted(manifest.get("scene_splits", {})), params, layout)
        return manifest
    if layout.dataset_dir.exists():
        raise ManifestMismatchError(
            f"{layout.dataset_dir} exists but has no manifest.json (not written by this generator, or damaged); "
            "move it away or choose another --out / --name"
        )
    roles = assign_scene_splits(params)
    layout.work_dir.mkdir(parents=True, exist_ok=True)
    work_manifest = layout.work_dir / "manifest.json"
    if not _check_manifest(work_manifest, core):
        write_json(work_manifest, {**core, "scene_splits": roles})

    shards: dict[str, dict[str, Any]] = {}
    pending: list[tuple[int, str, dict[str, Any], str, str]] = []
    for index in range(params.total_scenes):
        scene = scene_name(index, params.seed)
        path = layout.shard(scene)
        if path.is_file():
            try:
                shard = read_json_gz(path)
                if shard.get("params") == params.to_dict() and shard.get("version") == GENERATOR_VERSION:
                    shards[scene] = shard
                    continue
            except DatasetError:
                pass  # unreadable shard: rebuild it
        pending.append((index, roles[scene], params.to_dict(), str(layout.out), name))
    _restore_scene_files(sorted(shards), params, layout)

    bar = tqdm(
        total=params.total_scenes, initial=len(shards), desc="scenes", unit="scene", disable=not progress
    )
    if workers <= 1 or len(pending) <= 1:
        for job in pending:
            scene = _scene_job(job)
            shards[scene] = read_json_gz(layout.shard(scene))
            bar.update(1)
    else:
        # spawn: workers start clean (no forked GL / thread state); results come back through the shards.
        with mp.get_context("spawn").Pool(processes=workers) as pool:
            for scene in pool.imap_unordered(_scene_job, pending):
                shards[scene] = read_json_gz(layout.shard(scene))
                bar.update(1)
    bar.close()

    assembled = assemble(list(shards.values()))
    staging = layout.staging_dir
    if staging.exists():
        shutil.rmtree(staging)
    for rel, obj in tqdm(assembled.files.items(), desc="writing splits", disable=not progress):
        write_json_gz(staging / rel, obj)
    manifest = {
        **core,
        "scene_splits": roles,
        "statistics": assembled.stats,
        "files": sorted(assembled.files),
    }
    write_json(staging / "manifest.json", manifest)
    # The split folder appears complete or not at all.
    os.replace(staging, layout.dataset_dir)
    if not keep_work:
        shutil.rmtree(layout.work_dir, ignore_errors=True)  # the shards are only needed to resume
    return manifest


def _restore_scene_files(scenes: Sequence[str], params: GenerationParams, layout: Layout) -> None:
    """Finished scenes whose files are gone (deleted, or a kill between shard and scene): rewrite them.

    Houses are deterministic from (seed, index, scene name), so the rewritten files equal the lost ones.
    """
    for scene in scenes:
        if not (layout.scenes_dir / scene / f"{scene}.glb").is_file():
            house = _world.make_house(params, scene_index(scene), scene)
            _world.write_scene_files(house, layout.scenes_dir)
        elif _world.habitat_sim_files_missing(scene, layout.scenes_dir):
            _world.write_habitat_sim_files(
                _world.make_house(params, scene_index(scene), scene), layout.scenes_dir
            )


def _parse(argv: Optional[Sequence[str]]) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m habitat_extensions.embedded.datasets.generate", description=__doc__.split("\n")[0]
    )
    p.add_argument("--out", default="data", help="root folder (gets scene_datasets/ and datasets/)")
    p.add_argument("--scenes", type=int, default=None, help="number of houses (default 30; 300 with --large)")
    p.add_argument(
        "--episodes-per-scene", type=int, default=None, help="episodes per house (default 90; 333 --large)"
    )
    p.add_argument(
        "--extra-train-scenes",
        type=int,
        default=0,
        help="train-only houses added after --scenes; val_seen / val_unseen / test stay those of --scenes alone",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None, help="processes (default 1; all cores with --large)")
    p.add_argument("--large", action="store_true", help="hundreds of scenes / ~1e5 episodes")
    p.add_argument("--name", default=DATASET_NAME, help="dataset folder name under <out>/datasets/")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--keep-work", action="store_true", help="keep the per-scene shards after completion")
    return p.parse_args(argv)


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = _parse(argv)
    scenes = args.scenes if args.scenes is not None else (300 if args.large else 30)
    eps = args.episodes_per_scene if args.episodes_per_scene is not None else (333 if args.large else 90)
    workers = args.workers if args.workers is not None else ((os.cpu_count() or 1) if args.large else 1)
    if scenes < 1 or eps < 1 or workers < 1:
        print("error: --scenes, --episodes-per-scene and --workers must be >= 1", file=sys.stderr)
        return 2
    if args.extra_train_scenes < 0:
        print("error: --extra-train-scenes must be >= 0", file=sys.stderr)
        return 2
    params = GenerationParams(
        scenes=scenes, episodes_per_scene=eps, seed=args.seed, extra_train_scenes=args.extra_train_scenes
    )
    t0 = time.perf_counter()
    try:
        manifest = generate(
            args.out,
            params,
            workers=workers,
            name=args.name,
            progress=not args.no_progress,
            keep_work=args.keep_work,
        )
    except (ManifestMismatchError, DatasetError, FolderLockedError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    stats = manifest["statistics"]
    layout = Layout(Path(args.out), args.name)
    print(f"dataset: {layout.dataset_dir} ({time.perf_counter() - t0:.1f} s)")
    print(f"  data_path: {layout.data_path_pattern()}\n  scenes_dir: {layout.scenes_root}")
    navmesh = (
        "with recast navmeshes" if habitat_sim_available() else "no navmeshes: habitat_sim is not installed"
    )
    print(f"  habitat-sim scenes_dir: {layout.out / HABITAT_SIM_SCENES_ROOT} ({navmesh})")
    for split, n in stats["episodes"].items():
        print(f"  {split:>10}: {n} episodes")
    print(
        f"  instruction words: {stats['instruction_words_mean']:.1f} +- {stats['instruction_words_std']:.1f}; "
        f"geodesic mean {stats['geodesic_m_mean']:.2f} m; vocab {stats['vocab_size']}"
    )
    print(f"  geodesic histogram (m): {stats['geodesic_m_histogram']}")
    print(f"  reference nodes: {stats['reference_nodes_histogram']}; rejections: {stats['rejections']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
