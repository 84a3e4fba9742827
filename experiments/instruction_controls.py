"""Controls that separate following a route from finding the object an instruction names.

The embedded instructions end with a stop clause that usually names an object near the goal ("... wait by the
bathtub in the bathroom."), and that object is often the only one of its kind in the house, so an agent that
only searches for the named object can pass for one that follows the route. On the episodes of an evaluation
this module writes, with no training, R2R-VLNCE-format copies whose instruction is changed in one way each
(:data:`KINDS`):

- ``stop_only``: the stop clause alone;
- ``route_only``: the route without its stop clause;
- ``route_swapped_object``: the route with the stop clause's object replaced by another nameable class present
  in the same house;
- ``stop_on_other_route``: the true stop clause after the route of another path of the same house;
- ``same_house_wrong``: the whole instruction of another path of the same house, the closest in word count;

and scores a scripted **object-search** agent that walks to the named object (the navigable point nearest a
copy of it, found on the ground truth) and stops: its success rate is what object search alone can reach.
Every episode's facts (path, house, named class, whether it is unique in the house) go beside them, so each row
of an evaluation can be split by them (:mod:`experiments.paired_stats` for the paired statistics).

    python -m experiments.instruction_controls write --data-path DATA/{split}/{split}.json.gz \\
        --gt-path DATA/{split}/{split}_gt.json.gz --scenes-dir SCENES --split val_unseen --out OUT
"""

from __future__ import annotations

import argparse
import json
import re
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from experiments import paired_stats
from habitat_extensions.embedded.datasets.instructions import (
    LANDMARK_PRIORITY,
    LANDMARK_WORDS,
    encode,
    word_count,
)
from habitat_extensions.embedded.worlds.model import House
from habitat_extensions.embedded.worlds.navigation import GridPathfinder
from habitat_extensions.embedded.worlds.scene_files import load_house
from habitat_extensions.io import read_json_gz, write_json_gz
from habitat_extensions.utils import atomic_write_bytes

KINDS: tuple[str, ...] = (
    "stop_only",
    "route_only",
    "route_swapped_object",
    "stop_on_other_route",
    "same_house_wrong",
)
# What each row's instructions are, in the reports' words (the true and shuffled rows, the controls, the
# object-search agent's rows).
ROW_LABELS: dict[str, str] = {
    "subset": "instructions as given",
    "subset_shuffled": "shuffled: another path's instruction (no-language control)",
    "stop_only": "the stop clause alone",
    "route_only": "the route without its stop clause",
    "route_swapped_object": "the route, its object swapped for another class in the house",
    "stop_on_other_route": "the true stop clause after another route of the house",
    "same_house_wrong": "another path's instruction of the same house, closest in length",
    "object_search_nearest": "no model: a scripted walk to the nearest copy of the named object",
    "object_search_random": "no model: a scripted walk to a random copy of the named object",
}
SUCCESS_DISTANCE_M = 3.0  # R2R-CE's success radius (geodesic distance to the goal)

_CONNECTORS = ("and then", "then", "after that", "next")  # how the generator joins two clauses in a sentence
_STOP_START = re.compile(r"^(stop|wait)\b", re.IGNORECASE)


class InstructionFormatError(ValueError):
    """An instruction without the stop clause the embedded generator always ends with."""


def _sentences(text: str) -> list[str]:
    parts = [s.strip() for s in re.split(r"(?<=\.)\s+", text.strip()) if s.strip()]
    return [p[:-1] if p.endswith(".") else p for p in parts]


def _as_sentence(clause: str) -> str:
    clause = clause.strip()
    return clause[:1].upper() + clause[1:] + "."


def split_stop_clause(text: str) -> tuple[str, str]:
    """(route, stop clause) of an embedded instruction: the stop clause is its last clause (a sentence of its
    own, or the second clause of the last sentence after a connector); the route is the text before it, in
    whole sentences. Raises :class:`InstructionFormatError` naming the text when there is no stop clause."""
    sentences = _sentences(text)
    if not sentences:
        raise InstructionFormatError(f"empty instruction: {text!r}")
    last = sentences[-1]
    if _STOP_START.match(last):
        return " ".join(_as_sentence(s) for s in sentences[:-1]), _as_sentence(last)
    for connector in _CONNECTORS:
        head, sep, tail = last.partition(f", {connector} ")
        if sep and _STOP_START.match(tail):
            route = [*sentences[:-1], head]
            return " ".join(_as_sentence(s) for s in route), _as_sentence(tail)
    raise InstructionFormatError(f"no stop clause (a last clause starting 'stop' or 'wait') in {text!r}")


def _category_words() -> list[tuple[str, str]]:
    """(word, category) for every nameable category, longest words first (so 'potted plant' wins over 'plant')."""
    pairs = [
        (word, cat) for cat in LANDMARK_PRIORITY for word in LANDMARK_WORDS.get(cat, (cat.replace("_", " "),))
    ]
    return sorted(pairs, key=lambda p: -len(p[0]))


def named_object(stop_clause: str) -> Optional[tuple[str, str]]:
    """(word as written, category) of the object a stop clause names ("the <word>"), or None (a room or
    'stop there')."""
    low = stop_clause.lower()
    for word, cat in _category_words():
        if re.search(rf"\bthe {re.escape(word)}\b", low):
            return word, cat
    return None


def replace_object(stop_clause: str, word: str, category: str) -> str:
    """The stop clause with its object ``word`` replaced by the first English word of ``category``."""
    new = LANDMARK_WORDS.get(category, (category.replace("_", " "),))[0]
    out, n = re.subn(rf"\bthe {re.escape(word)}\b", f"the {new}", stop_clause, count=1, flags=re.IGNORECASE)
    if n != 1:
        raise InstructionFormatError(f"{word!r} not in the stop clause {stop_clause!r}")
    return out


# ------------------------------------------------------------------------------------------- episode facts
@dataclass
class EpisodeFacts:
    episode_id: str
    trajectory_id: str
    house: str
    words: int
    named_class: Optional[str]  # None: the stop clause names no object
    copies_in_house: int  # instances of the named class in the house
    unique_in_house: bool


def scene_name(episode: Mapping[str, Any]) -> str:
    return Path(str(episode["scene_id"])).stem


def house_categories(house: House) -> dict[str, int]:
    """Nameable category -> number of instances in ``house``."""
    counts: dict[str, int] = defaultdict(int)
    for obj in house.objects:
        if obj.category in LANDMARK_PRIORITY:
            counts[str(obj.category)] += 1
    return dict(counts)


def episode_facts(episode: Mapping[str, Any], house: House) -> EpisodeFacts:
    text = episode["instruction"]["instruction_text"]
    _, stop = split_stop_clause(text)
    named = named_object(stop)
    copies = house_categories(house).get(named[1], 0) if named else 0
    return EpisodeFacts(
        episode_id=str(episode["episode_id"]),
        trajectory_id=str(episode["trajectory_id"]),
        house=scene_name(episode),
        words=word_count(text),
        named_class=named[1] if named else None,
        copies_in_house=copies,
        unique_in_house=copies == 1,
    )


# ------------------------------------------------------------------------------------------- control texts
def control_texts(
    episodes: Sequence[Mapping[str, Any]],
    houses: Mapping[str, House],
    seed: int,
    pool: Optional[Sequence[Mapping[str, Any]]] = None,
) -> dict[str, dict[str, str]]:
    """kind -> episode id -> the control instruction, for every kind of :data:`KINDS`. The other paths of a
    house are drawn from ``pool`` (default: ``episodes``; e.g. the whole split), deterministically from ``seed``."""
    rng = np.random.default_rng(seed)
    by_house: dict[str, list[Mapping[str, Any]]] = defaultdict(list)
    for ep in episodes if pool is None else pool:
        by_house[scene_name(ep)].append(ep)
    out: dict[str, dict[str, str]] = {kind: {} for kind in KINDS}
    for ep in episodes:
        eid, text = str(ep["episode_id"]), ep["instruction"]["instruction_text"]
        house = houses[scene_name(ep)]
        route, stop = split_stop_clause(text)
        out["stop_only"][eid] = stop
        out["route_only"][eid] = route if route else stop  # a one-clause instruction is its stop clause
        named = named_object(stop)
        present = sorted(house_categories(house))
        if named is not None:
            others = [c for c in present if c != named[1]]
            swapped = (
                replace_object(stop, named[0], others[int(rng.integers(len(others)))]) if others else stop
            )
        else:
            swapped = stop
        out["route_swapped_object"][eid] = " ".join(s for s in (route, swapped) if s)
        others_eps = [o for o in by_house[scene_name(ep)] if o["trajectory_id"] != ep["trajectory_id"]]
        if not others_eps:
            raise ValueError(
                f"episode {eid}: no other path in house {scene_name(ep)} to borrow a route from "
                "(the controls need at least two paths per house)"
            )
        other = others_eps[int(rng.integers(len(others_eps)))]
        other_route, _ = split_stop_clause(other["instruction"]["instruction_text"])
        out["stop_on_other_route"][eid] = " ".join(s for s in (other_route, stop) if s)
        n_words = word_count(text)
        gaps = [abs(word_count(o["instruction"]["instruction_text"]) - n_words) for o in others_eps]
        closest = [o for o, g in zip(others_eps, gaps) if g == min(gaps)]
        out["same_house_wrong"][eid] = closest[int(rng.integers(len(closest)))]["instruction"][
            "instruction_text"
        ]
    return out


def with_instruction(episode: Mapping[str, Any], text: str, vocab: Mapping[str, Any], kind: str) -> dict:
    """A copy of ``episode`` whose instruction is ``text`` (tokens from the dataset's vocabulary)."""
    length = len(episode["instruction"].get("instruction_tokens") or []) or None
    tokens = encode(text, dict(vocab)) if length is None else encode(text, dict(vocab), length)
    return {
        **episode,
        "instruction": {**episode["instruction"], "instruction_text": text, "instruction_tokens": tokens},
        "info": {**episode.get("info", {}), "control": kind},
    }


# ------------------------------------------------------------------------------------------- object search
REACH_M = (
    0.5  # an agent "at" an object: within this of its footprint (or as close as the floor allows, +0.1 m)
)


def stop_point(obj: Any, house: House, pathfinder: GridPathfinder, start: np.ndarray) -> np.ndarray:
    """Where an agent that walks from ``start`` up to ``obj`` stops: of the navigable cells of the object's
    room (any navigable cells when the room has none) within reach of its footprint, the one it reaches first
    (the shortest geodesic from ``start``), at floor height."""
    grid = pathfinder.grid
    rows, cols = np.nonzero(grid.nav)
    xz = np.stack(
        [grid.origin[0] + (cols + 0.5) * grid.cell_size, grid.origin[1] + (rows + 0.5) * grid.cell_size],
        axis=1,
    )
    from_start = pathfinder.geodesic_field(start)[rows, cols]
    room = next((r for r in house.rooms if r.name == obj.room), None)
    if room is not None:
        inside = (
            (xz[:, 0] >= room.min_xz[0]) & (xz[:, 0] <= room.max_xz[0])
            & (xz[:, 1] >= room.min_xz[1]) & (xz[:, 1] <= room.max_xz[1])
        )  # fmt: skip
        if inside.any():
            xz, from_start = xz[inside], from_start[inside]
    boxes = np.array([[lo[0], lo[2], hi[0], hi[2]] for lo, hi in obj.boxes], dtype=np.float64)
    dx = np.maximum(np.maximum(boxes[None, :, 0] - xz[:, :1], xz[:, :1] - boxes[None, :, 2]), 0.0)
    dz = np.maximum(np.maximum(boxes[None, :, 1] - xz[:, 1:], xz[:, 1:] - boxes[None, :, 3]), 0.0)
    gap = np.sqrt(dx**2 + dz**2).min(axis=1)
    near = gap <= max(REACH_M, float(gap.min()) + 0.1)
    first = xz[near][int(np.argmin(from_start[near]))]
    return np.array([first[0], grid.floor_y, first[1]], dtype=np.float64)


def object_search(
    episode: Mapping[str, Any], house: House, pathfinder: GridPathfinder, seed: int
) -> dict[str, Any]:
    """The scripted object-search agent on one episode: it walks to a copy of the named object and stops there
    (:func:`stop_point`). Returns its success for the nearest copy (geodesic from the start), for one copy drawn at
    random, and the expected success over all copies; a stop clause naming no object (or an object absent
    from the house) fails (the agent stops where it starts)."""
    facts = episode_facts(episode, house)
    goal = np.asarray(episode["goals"][0]["position"], dtype=np.float64)
    start = np.asarray(episode["start_position"], dtype=np.float64)
    record: dict[str, Any] = {"episode_id": facts.episode_id, "named_class": facts.named_class}
    copies = [o for o in house.objects if facts.named_class is not None and o.category == facts.named_class]
    if not copies:
        d = pathfinder.geodesic_distance(start, goal)
        ok = bool(d <= SUCCESS_DISTANCE_M)
        return {
            **record,
            "copies": 0,
            "success_nearest": ok,
            "success_random": ok,
            "success_expected": float(ok),
        }
    from_start, successes = [], []
    for obj in copies:
        stop = stop_point(obj, house, pathfinder, start)
        from_start.append(pathfinder.geodesic_distance(start, stop))
        successes.append(bool(pathfinder.geodesic_distance(stop, goal) <= SUCCESS_DISTANCE_M))
    nearest = int(np.argmin(from_start))
    drawn = int(np.random.default_rng([seed, int(facts.episode_id)]).integers(len(copies)))
    return {
        **record,
        "copies": len(copies),
        "success_nearest": successes[nearest],
        "success_random": successes[drawn],
        "success_expected": float(np.mean(successes)),
    }


# ------------------------------------------------------------------------------------------- writing
def write_controls(
    data_path: str, gt_path: str, scenes_dir: Path, split: str, out: Path, seed: int = 0,
    episode_ids: Optional[Sequence[str]] = None, pool_path: Optional[str] = None,
) -> dict[str, Any]:  # fmt: skip
    """Write ``<out>/<kind>/<split>/<split>.json.gz`` (+ ``_gt``) for every control kind, and
    ``<out>/facts_<split>.jsonl`` and ``<out>/object_search_<split>.jsonl``; returns a summary. Other paths'
    instructions come from ``pool_path``'s episodes (with ``{split}``; default: ``data_path``'s)."""
    data = read_json_gz(data_path.format(split=split))
    pool = None if pool_path is None else read_json_gz(pool_path.format(split=split))["episodes"]
    gt = read_json_gz(gt_path.format(split=split))
    episodes = data["episodes"]
    if episode_ids is not None:
        wanted = {str(i) for i in episode_ids}
        episodes = [e for e in episodes if str(e["episode_id"]) in wanted]
        missing = wanted - {str(e["episode_id"]) for e in episodes}
        if missing:
            raise KeyError(f"episodes {sorted(missing)[:5]} are not in {data_path.format(split=split)}")
    houses: dict[str, House] = {}
    for ep in episodes:
        name = scene_name(ep)
        if name not in houses:
            scene_file = scenes_dir / str(ep["scene_id"])
            if not scene_file.with_suffix(".json").is_file():
                raise FileNotFoundError(
                    f"scene {ep['scene_id']!r} of episode {ep['episode_id']} not under {scenes_dir}"
                )
            houses[name] = load_house(scene_file)
    texts = control_texts(episodes, houses, seed, pool)
    ids = [str(e["episode_id"]) for e in episodes]
    for kind in KINDS:
        folder = out / kind / split
        folder.mkdir(parents=True, exist_ok=True)
        eps = [
            with_instruction(e, texts[kind][str(e["episode_id"])], data["instruction_vocab"], kind)
            for e in episodes
        ]
        write_json_gz(folder / f"{split}.json.gz", {**data, "episodes": eps})
        write_json_gz(folder / f"{split}_gt.json.gz", {i: gt[i] for i in ids})
    facts = [episode_facts(e, houses[scene_name(e)]) for e in episodes]
    pathfinders = {name: GridPathfinder.from_house(h) for name, h in houses.items()}
    search = [object_search(e, houses[scene_name(e)], pathfinders[scene_name(e)], seed) for e in episodes]
    _write_jsonl(out / f"facts_{split}.jsonl", [asdict(f) for f in facts])
    _write_jsonl(out / f"object_search_{split}.jsonl", search)
    named = [f for f in facts if f.named_class is not None]
    summary = {
        "split": split,
        "episodes": len(facts),
        "paths": len({f.trajectory_id for f in facts}),
        "houses": len(houses),
        "naming_an_object": len(named),
        "object_unique_in_house": sum(f.unique_in_house for f in facts),
        "object_absent_from_house": sum(1 for f in named if f.copies_in_house == 0),
        "object_search_success": {
            key: float(np.mean([r[key] for r in search]))
            for key in ("success_nearest", "success_random", "success_expected")
        },
        "data_path": {kind: str(out / kind / "{split}" / "{split}.json.gz") for kind in KINDS},
        "gt_path": {kind: str(out / kind / "{split}" / "{split}_gt.json.gz") for kind in KINDS},
    }
    atomic_write_bytes(out / f"summary_{split}.json", json.dumps(summary, indent=1).encode())
    return summary


# ------------------------------------------------------------------------------------------- summary
def summarize(
    successes: Mapping[str, Mapping[str, bool]], facts: Sequence[Mapping[str, Any]], reference: str
) -> dict[str, Any]:
    """Every row's SR with its Wilson interval, split by whether the named object is unique in its house and
    per house, and each row against ``reference`` on the shared episodes: McNemar's exact test and the SR
    difference with 95 % intervals from resampling paths and houses (:mod:`experiments.paired_stats`).
    ``successes``: row -> episode id -> success; ``facts``: the :class:`EpisodeFacts` records."""
    if reference not in successes:
        raise KeyError(f"summarize: no reference row {reference!r} among {sorted(successes)}")
    by_id = {str(f["episode_id"]): f for f in facts}
    missing = sorted({e for row in successes.values() for e in row} - set(by_id))
    if missing:
        raise KeyError(f"summarize: no facts for episodes {missing[:5]}")
    named = {
        e: (
            "no object named" if f["named_class"] is None else "unique" if f["unique_in_house"] else "several"
        )
        for e, f in by_id.items()
    }
    path = {e: f["trajectory_id"] for e, f in by_id.items()}
    house = {e: f["house"] for e, f in by_id.items()}
    out: dict[str, Any] = {"reference": reference, "rows": {}}
    for name, row in successes.items():
        entry: dict[str, Any] = {
            **paired_stats.success_row(row),
            "by_named_object": paired_stats.split_rows(row, named),
            "by_house": paired_stats.split_rows(row, house),
        }
        if name != reference:
            ref = successes[reference]
            entry["vs_reference"] = {
                "mcnemar": paired_stats.mcnemar_exact(ref, row),
                "difference_by_path": paired_stats.cluster_bootstrap_difference(ref, row, path),
                "difference_by_house": paired_stats.cluster_bootstrap_difference(ref, row, house),
            }
        out["rows"][name] = entry
    return out


def success_records(successes: Mapping[str, Mapping[str, bool]]) -> list[dict[str, Any]]:
    """One ``{"row", "episode_id", "success"}`` record per row and episode (the JSONL kept with a summary)."""
    return [
        {"row": name, "episode_id": e, "success": bool(ok)}
        for name, row in successes.items()
        for e, ok in sorted(row.items(), key=lambda kv: int(kv[0]) if kv[0].isdigit() else kv[0])
    ]


def _write_jsonl(path: Path, records: Sequence[Mapping[str, Any]]) -> None:
    atomic_write_bytes(path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in records).encode())


def main(argv: Optional[Sequence[str]] = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    w = sub.add_parser(
        "write", help="write the control datasets, the episode facts and the object-search scores"
    )
    w.add_argument("--data-path", required=True, help="R2R-VLNCE episodes, with {split}")
    w.add_argument("--gt-path", required=True, help="their _gt files, with {split}")
    w.add_argument(
        "--scenes-dir", type=Path, required=True, help="the folder the episodes' scene_id is under"
    )
    w.add_argument("--split", default="val_unseen")
    w.add_argument("--out", type=Path, required=True)
    w.add_argument("--seed", type=int, default=0)
    w.add_argument(
        "--pool-path", default=None, help="episodes other paths' instructions come from, with {split}"
    )
    args = parser.parse_args(argv)
    summary = write_controls(
        args.data_path,
        args.gt_path,
        args.scenes_dir,
        args.split,
        args.out,
        args.seed,
        pool_path=args.pool_path,
    )
    print(json.dumps({k: v for k, v in summary.items() if k not in ("data_path", "gt_path")}, indent=1))


if __name__ == "__main__":
    main()
