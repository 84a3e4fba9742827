"""English route instructions built from a path through a House, and R2R-CE-style tokenisation.

An instruction is read off the geometry of the path it describes: the rooms it passes (``House.room_at``), the
doorways it crosses (room changes), the signed heading change at each reference node (left = counter-clockwise
seen from above, habitat's yaw), landmarks near the path (``House.objects_near``, distinctive furniture only),
and the stopping spot. Several templates with synonyms give each path ~3 differently worded instructions,
deterministic from a seed.

Tokens follow R2R-CE: words as habitat's ``tokenize`` means them (lower-cased, commas dropped, punctuation split off), a
vocabulary built on the train split with ``<pad>`` = 0 and ``<unk>`` = 1, token lists padded with 0 to
:data:`MAX_INSTRUCTION_TOKENS` (200, the fixed length of R2R_VLNCE_v1-3, so batches stack).
"""

from __future__ import annotations

import math
import random
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from habitat_extensions.conventions import yaw_of_direction

PAD_TOKEN = "<pad>"
UNK_TOKEN = "<unk>"
PAD_INDEX = 0
UNK_INDEX = 1
MAX_INSTRUCTION_TOKENS = 200

# Landmark categories worth naming, most distinctive first; structure (wall, floor, ceiling, beam, column,
# window, door, stairs, railing) and vague classes (objects, misc, furniture, lighting) are never named.
LANDMARK_PRIORITY: tuple[str, ...] = (
    "bed", "bathtub", "toilet", "fireplace", "sofa", "tv_monitor", "shower", "sink", "counter",
    "chest_of_drawers", "gym_equipment", "table", "cabinet", "plant", "shelving", "seating", "stool",
    "mirror", "picture", "chair", "appliances", "board_panel", "clothes", "towel", "cushion",
)  # fmt: skip
_LANDMARK_RANK = {name: i for i, name in enumerate(LANDMARK_PRIORITY)}

# How a category (or room type) reads in English; anything not listed reads with "_" -> " ".
LANDMARK_WORDS: dict[str, tuple[str, ...]] = {
    "tv_monitor": ("tv", "television"),
    "chest_of_drawers": ("chest of drawers", "dresser"),
    "gym_equipment": ("exercise machine", "gym equipment"),
    "board_panel": ("board",),
    "appliances": ("appliance",),
    "shelving": ("shelves", "bookshelf"),
    "seating": ("bench",),
    "sofa": ("sofa", "couch"),
    "plant": ("plant", "potted plant"),
    "picture": ("picture", "painting"),
    "counter": ("counter",),
    "cabinet": ("cabinet",),
    "clothes": ("clothes rack",),
}
ROOM_WORDS: dict[str, tuple[str, ...]] = {
    "living_room": ("living room", "lounge"),
    "livingroom": ("living room", "lounge"),
    "dining_room": ("dining room",),
    "diningroom": ("dining room",),
    "hallway": ("hallway", "hall", "corridor"),
    "corridor": ("hallway", "corridor"),
    "bathroom": ("bathroom",),
    "familyroom": ("family room",),
    "family_room": ("family room",),
    "laundryroom": ("laundry room",),
    "laundry_room": ("laundry room",),
    "entryway": ("entryway", "foyer"),
    "office": ("office", "study"),
}


def _words(table: dict[str, tuple[str, ...]], key: str) -> tuple[str, ...]:
    norm = key.strip().lower().replace(" ", "_")  # house room types read "living room", MP3D's "livingroom"
    return table.get(norm, (norm.replace("_", " "),))


@dataclass
class LegFacts:
    """What an instruction can say about one leg (reference node i -> i+1)."""

    turn_deg: Optional[float]  # signed heading change at the leg's first node (+ = left); None on leg 0
    rooms: list[str]  # room types entered along the leg, in order (the start room excluded)
    start_room: Optional[str]  # room type at the leg's first node
    end_room: Optional[str]  # room type at the leg's last node
    passed: Optional[str] = None  # landmark category passed mid-leg
    towards: Optional[str] = None  # landmark category near the leg's end
    length_m: float = 0.0


@dataclass
class PathFacts:
    """Everything the templates read, computed once per path (shared by its ~3 instructions)."""

    legs: list[LegFacts]
    goal_room: Optional[str]
    goal_landmark: Optional[str]
    start_room: Optional[str]
    length_m: float = 0.0
    used_landmarks: list[str] = field(default_factory=list)


def signed_turn_deg(d_in: Sequence[float], d_out: Sequence[float]) -> float:
    """Signed heading change from travelling along ``d_in`` to ``d_out`` (x, z), degrees in (-180, 180]."""
    delta = yaw_of_direction(d_out[0], d_out[1]) - yaw_of_direction(d_in[0], d_in[1])
    deg = math.degrees(math.atan2(math.sin(delta), math.cos(delta)))
    return 180.0 if deg <= -180.0 else deg


def _xz(p: Any) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    return np.array([p[0], p[2]]) if p.shape[-1] == 3 else p[:2]


def _polyline_xz(points: Sequence[Any]) -> np.ndarray:
    pts = np.stack([_xz(p) for p in points])
    if len(pts) >= 2:  # drop repeated points so every segment has a direction
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])
        pts = pts[keep]
    return pts


def _resample(pts: np.ndarray, step: float) -> np.ndarray:
    """Points every ``step`` metres along a polyline (both ends included)."""
    if len(pts) < 2:
        return pts
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.append(np.arange(0.0, cum[-1], step), cum[-1])
    return np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], axis=1)


def _room_type(house: Any, xz: np.ndarray) -> Optional[str]:
    room = house.room_at(float(xz[0]), float(xz[1]))
    return None if room is None else str(room.room_type)


def _object_room_type(house: Any, obj: Any) -> Optional[str]:
    room = getattr(obj, "room", None)
    if room is None:
        return None
    if hasattr(room, "room_type"):
        return str(room.room_type)
    for r in house.rooms:  # ``room`` may be a room name
        if r.name == room:
            return str(r.room_type)
    return None


def _landmark(
    house: Any, xz: np.ndarray, radius: float, room_type: Optional[str], exclude: Iterable[str]
) -> Optional[str]:
    """The most distinctive nameable category near ``xz`` in the same room, skipping ``exclude``."""
    exclude = set(exclude)
    best: Optional[tuple[tuple[int, float], str]] = None
    for obj in house.objects_near(float(xz[0]), float(xz[1]), radius):
        cat = str(obj.category)
        if cat not in _LANDMARK_RANK or cat in exclude:
            continue
        centre = (np.asarray(obj.bbox_min, dtype=np.float64) + np.asarray(obj.bbox_max, dtype=np.float64)) / 2
        dist = float(np.hypot(centre[0] - xz[0], centre[2] - xz[1]))
        if room_type is not None and _object_room_type(house, obj) not in (None, room_type):
            continue  # behind a wall: a follower could not see it from the path
        key = (_LANDMARK_RANK[cat], dist)
        if best is None or key < best[0]:
            best = (key, cat)
    return None if best is None else best[1]


def describe_path(house: Any, legs: Sequence[Sequence[Any]], landmark_radius: float = 1.5) -> PathFacts:
    """Read the facts of a path given as one polyline per leg (the geodesic from node i to node i+1).

    ``legs[i][0]`` is reference node i and ``legs[i][-1]`` node i+1 (3-D points or (x, z) pairs).
    """
    if not legs:
        raise ValueError("a path needs at least one leg")
    polylines = [_polyline_xz(leg) for leg in legs]
    goal_xz = polylines[-1][-1]
    goal_room = _room_type(house, goal_xz)
    goal_landmark = _landmark(house, goal_xz, 2.0, goal_room, [])
    facts: list[LegFacts] = []
    # The stopping landmark is said once, in the stop clause; the legs name other things.
    used: list[str] = [] if goal_landmark is None else [goal_landmark]
    prev_dir: Optional[np.ndarray] = None
    total = 0.0
    for pts in polylines:
        dense = _resample(pts, 0.25)
        length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) if len(pts) > 1 else 0.0
        total += length
        out_dir = pts[1] - pts[0] if len(pts) > 1 else None
        turn = None
        if prev_dir is not None and out_dir is not None:
            turn = signed_turn_deg(prev_dir, out_dir)
        if len(pts) > 1:
            prev_dir = pts[-1] - pts[-2]
        types = [_room_type(house, p) for p in dense]
        start_room, end_room = types[0], types[-1]
        entered: list[str] = []
        last = start_room
        for t in types[1:]:
            if t is not None and t != last:
                entered.append(t)
            if t is not None:
                last = t
        mid = dense[len(dense) // 2]
        passed = None
        if length > 1.5:
            passed = _landmark(house, mid, 1.2, _room_type(house, mid), used)
            if passed is not None:
                used.append(passed)
        towards = _landmark(house, dense[-1], landmark_radius, end_room, used)
        if towards is not None:
            used.append(towards)
        facts.append(LegFacts(turn, entered, start_room, end_room, passed, towards, length))
    return PathFacts(facts, goal_room, goal_landmark, facts[0].start_room, total, used)


# ----------------------------------------------------------------------------------------------------
# Templates
# ----------------------------------------------------------------------------------------------------

STRAIGHT_DEG = 20.0  # |heading change| below this reads "go straight"
SLIGHT_DEG = 40.0  # ... below this "bear left/right"; up to 140 "turn"; above "turn around"
_STRAIGHT = (
    "go straight",
    "continue straight",
    "keep going straight",
    "walk straight ahead",
    "continue forward",
)
_SLIGHT = ("bear {d}", "veer slightly {d}", "turn slightly {d}", "make a slight {d}")
_TURN = ("turn {d}", "take a {d}", "make a {d} turn", "turn to the {d}", "go {d}", "hang a {d}")
_AROUND = ("turn around", "make a u-turn", "turn all the way around")
_EXIT = ("exit the {a}", "walk out of the {a}", "leave the {a}", "step out of the {a}")
_ENTER = (
    "go through the doorway into the {b}",
    "walk into the {b}",
    "enter the {b}",
    "head into the {b}",
    "go into the {b}",
    "continue into the {b}",
)
_THROUGH = (
    "walk through the {a} into the {b}",
    "go through the {a} and into the {b}",
    "cross the {a} to the {b}",
)
_PASS = ("walk past the {obj}", "go past the {obj}", "pass the {obj}", "walk by the {obj}")
_TOWARDS = ("walk towards the {obj}", "head toward the {obj}", "walk to the {obj}", "go up to the {obj}")
_FORWARD = ("walk forward", "go forward a few steps", "walk ahead", "move forward", "keep walking")
_STOP_LR = (
    "stop next to the {obj} in the {r}",
    "wait by the {obj} in the {r}",
    "stop in front of the {obj} in the {r}",
    "stop beside the {obj} in the {r}",
)
_STOP_L = (
    "stop next to the {obj}",
    "wait by the {obj}",
    "stop in front of the {obj}",
    "stop when you reach the {obj}",
    "stop beside the {obj}",
    "wait near the {obj}",
)
_STOP_R = (
    "stop in the {r}",
    "wait in the middle of the {r}",
    "stop once you are inside the {r}",
    "wait in the {r}",
)
_STOP = ("stop there", "wait there", "stop")
_THEN = ("then", "and then", "after that", "next")


def _turn_phrase(rng: random.Random, turn_deg: float) -> str:
    a = abs(turn_deg)
    d = "left" if turn_deg > 0 else "right"
    if a < STRAIGHT_DEG:
        return rng.choice(_STRAIGHT)
    if a < SLIGHT_DEG:
        return rng.choice(_SLIGHT).format(d=d)
    if a <= 140.0:
        return rng.choice(_TURN).format(d=d)
    return rng.choice(_AROUND)


def _room(rng: random.Random, room_type: str) -> str:
    return rng.choice(_words(ROOM_WORDS, room_type))


def _thing(rng: random.Random, category: str) -> str:
    return rng.choice(_words(LANDMARK_WORDS, category))


def _motion(rng: random.Random, leg: LegFacts, first: bool, detail: float) -> Optional[str]:
    """The movement clause of a leg, or None when the leg has nothing worth saying."""
    parts: list[str] = []
    if leg.rooms:
        if first and leg.start_room is not None and len(leg.rooms) >= 2 and rng.random() < 0.4:
            parts.append(
                rng.choice(_EXIT).format(a=_room(rng, leg.start_room))
                + rng.choice(
                    (" and go through the {a} into the {b}", " and cross the {a} to the {b}")
                ).format(a=_room(rng, leg.rooms[-2]), b=_room(rng, leg.rooms[-1]))
            )
        elif first and leg.start_room is not None and len(leg.rooms) == 1 and rng.random() < 0.6:
            parts.append(
                rng.choice(_EXIT).format(a=_room(rng, leg.start_room))
                + rng.choice((" and enter the {b}", " and go into the {b}")).format(
                    b=_room(rng, leg.rooms[0])
                )
            )
        elif len(leg.rooms) >= 2:
            parts.append(
                rng.choice(_THROUGH).format(a=_room(rng, leg.rooms[-2]), b=_room(rng, leg.rooms[-1]))
            )
        else:
            parts.append(rng.choice(_ENTER).format(b=_room(rng, leg.rooms[-1])))
    # A room change is the main event of a leg; a landmark is added to it only sometimes (R2R-like length).
    p_landmark = detail * (0.25 if parts else 1.0)
    if leg.passed is not None and rng.random() < p_landmark:
        parts.append(rng.choice(_PASS).format(obj=_thing(rng, leg.passed)))
    elif leg.towards is not None and rng.random() < (0.2 + 0.6 * detail if not parts else p_landmark * 0.5):
        parts.append(rng.choice(_TOWARDS).format(obj=_thing(rng, leg.towards)))
    if not parts:
        if first or rng.random() < 0.2:
            return rng.choice(_FORWARD)
        return None
    return " and ".join(parts[:2])


def _stop(rng: random.Random, facts: PathFacts) -> str:
    if facts.goal_landmark is not None:
        thing = _thing(rng, facts.goal_landmark)
        if facts.goal_room is not None and rng.random() < 0.35:
            return rng.choice(_STOP_LR).format(obj=thing, r=_room(rng, facts.goal_room))
        return rng.choice(_STOP_L).format(obj=thing)
    if facts.goal_room is not None:
        return rng.choice(_STOP_R).format(r=_room(rng, facts.goal_room))
    return rng.choice(_STOP)


def _sentence(text: str) -> str:
    text = text.strip()
    return text[:1].upper() + text[1:] + "."


def render_instruction(facts: PathFacts, seed: int, detail: float = 0.7) -> str:
    """One instruction for ``facts``; ``detail`` in [0, 1] is how often optional landmarks are mentioned."""
    rng = random.Random(seed)
    clauses: list[str] = []
    for i, leg in enumerate(facts.legs):
        motion = _motion(rng, leg, i == 0, detail)
        turn = None if leg.turn_deg is None else _turn_phrase(rng, leg.turn_deg)
        straight = leg.turn_deg is not None and abs(leg.turn_deg) < STRAIGHT_DEG
        slight = leg.turn_deg is not None and not straight and abs(leg.turn_deg) < SLIGHT_DEG
        if straight and (motion is None or rng.random() < 0.6):
            turn = None  # "go straight" adds words, rarely information
            if motion is None:
                continue
        elif slight and motion is not None and rng.random() < 0.5:
            turn = None  # people rarely mention a gentle bend when the leg has a clearer event
        if turn is not None and motion is not None:
            clauses.append(f"{turn} and {motion}")
        else:
            clauses.append(turn or motion or "")
    clauses.append(_stop(rng, facts))
    # Group clauses into sentences of one or two clauses joined by a connector, as people write.
    sentences: list[str] = []
    i = 0
    while i < len(clauses):
        if i + 1 < len(clauses) and rng.random() < 0.35:
            sentences.append(_sentence(f"{clauses[i]}, {rng.choice(_THEN)} {clauses[i + 1]}"))
            i += 2
        else:
            sentences.append(_sentence(clauses[i]))
            i += 1
    return " ".join(sentences)


def generate_instructions(facts: PathFacts, seed: int, count: int = 3) -> list[str]:
    """``count`` differently worded instructions for one path; a given seed always gives the same texts."""
    out: list[str] = []
    details = (0.4, 0.15, 0.65, 0.3, 0.5)
    for k in range(count):
        text = render_instruction(facts, seed=seed * 7919 + k, detail=details[k % len(details)])
        for retry in range(1, 4):  # avoid duplicate wordings within a path when the path is simple
            if text not in out:
                break
            text = render_instruction(facts, seed=seed * 7919 + k + 1000 * retry, detail=details[k % 5])
        out.append(text)
    return out


# ----------------------------------------------------------------------------------------------------
# Vocabulary and tokens (R2R-CE's format, habitat's VocabDict)
# ----------------------------------------------------------------------------------------------------


_SPLIT = re.compile(r"([^\w-]+)")


def tokenize(text: str) -> list[str]:
    """Words of ``text`` as habitat's ``habitat.datasets.utils.tokenize`` means them: lower-cased, "'s" split
    off, commas and "?" dropped, other punctuation kept as tokens.

    Not habitat's function itself: its ``keep=("'s")`` is a string, not a tuple, so it splits at every "s"
    ("class" -> "cla", "s", "s"); R2R-CE's vocabulary has whole words.
    """
    text = text.lower().replace("'s", " 's")
    for drop in (",", "?"):
        text = text.replace(drop, "")
    return [t.strip() for t in _SPLIT.split(text) if t.strip()]


def build_vocab(texts: Iterable[str]) -> dict[str, Any]:
    """The ``instruction_vocab`` dict of R2R_VLNCE_v1-3: ``<pad>`` = 0, ``<unk>`` = 1, then sorted words."""
    words = sorted({tok for text in texts for tok in tokenize(text)} - {PAD_TOKEN, UNK_TOKEN})
    word_list = [PAD_TOKEN, UNK_TOKEN, *words]
    word2idx = {w: i for i, w in enumerate(word_list)}
    return {
        "word_list": word_list,
        "word2idx_dict": word2idx,
        "stoi": dict(word2idx),
        "itos": list(word_list),
        "num_vocab": len(word_list),
        "UNK_INDEX": UNK_INDEX,
        "PAD_INDEX": PAD_INDEX,
    }


def encode(text: str, vocab: dict[str, Any], length: int = MAX_INSTRUCTION_TOKENS) -> list[int]:
    """Token ids of ``text`` (unknown words -> ``<unk>``), truncated/padded with ``<pad>`` to ``length``."""
    stoi = vocab["stoi"]
    ids = [stoi.get(tok, UNK_INDEX) for tok in tokenize(text)][:length]
    return ids + [PAD_INDEX] * (length - len(ids))


def word_count(text: str) -> int:
    """Words as R2R's statistics count them (whitespace-separated)."""
    return len(text.split())
