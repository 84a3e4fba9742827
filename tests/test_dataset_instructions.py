"""Instruction templates and tokens on a small hand-made house (no simulator needed)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from habitat_extensions.embedded.datasets import instructions as instr


@dataclass
class _Room:
    name: str
    room_type: str
    min_xz: tuple[float, float]
    max_xz: tuple[float, float]


@dataclass
class _Obj:
    object_id: int
    name: str
    category: str
    room: str
    bbox_min: tuple[float, float, float]
    bbox_max: tuple[float, float, float]


class _House:
    """Three rooms in a row along -z: bedroom (z 0..4), hallway (z -2..0), kitchen (x 0..6, z -6..-2)."""

    def __init__(self) -> None:
        self.rooms = [
            _Room("r0", "bedroom", (0.0, 0.0), (4.0, 4.0)),
            _Room("r1", "hallway", (0.0, -2.0), (4.0, 0.0)),
            _Room("r2", "kitchen", (0.0, -6.0), (6.0, -2.0)),
        ]
        self.objects = [
            _Obj(1, "bed_1", "bed", "r0", (0.2, 0.0, 2.5), (1.8, 0.6, 3.9)),
            _Obj(2, "wall_1", "wall", "r0", (0.0, 0.0, 0.0), (0.1, 2.5, 4.0)),
            _Obj(3, "sink_1", "sink", "r2", (5.0, 0.8, -5.6), (5.8, 1.0, -5.0)),
            _Obj(4, "floor", "floor", "r2", (0.0, -0.1, -6.0), (6.0, 0.0, -2.0)),
        ]

    def room_at(self, x: float, z: float):
        for r in self.rooms:
            if r.min_xz[0] <= x <= r.max_xz[0] and r.min_xz[1] <= z <= r.max_xz[1]:
                return r
        return None

    def objects_near(self, x: float, z: float, radius: float):
        out = []
        for o in self.objects:
            cx = min(max(x, o.bbox_min[0]), o.bbox_max[0])
            cz = min(max(z, o.bbox_min[2]), o.bbox_max[2])
            if np.hypot(cx - x, cz - z) <= radius:
                out.append(o)
        return out


# Start in the bedroom at (2, 0, 3) facing -z, walk to (2, 0, -3) (into the kitchen), turn left (-x is left
# when facing -z? no: facing -z, left is -x), so go to (0.5, 0, -3)... instead turn right towards +x: the sink.
_LEGS = [
    [np.array([2.0, 0.0, 3.0]), np.array([2.0, 0.0, -3.0])],
    [np.array([2.0, 0.0, -3.0]), np.array([5.0, 0.0, -5.0])],
]


def test_signed_turn_sign_follows_habitat_yaw():
    # Facing -z, a turn towards -x is a left turn (yaw increases, habitat's turn_left).
    assert instr.signed_turn_deg((0.0, -1.0), (-1.0, 0.0)) == pytest.approx(90.0)
    assert instr.signed_turn_deg((0.0, -1.0), (1.0, 0.0)) == pytest.approx(-90.0)
    assert instr.signed_turn_deg((0.0, -1.0), (0.0, 1.0)) == pytest.approx(180.0)
    assert instr.signed_turn_deg((1.0, 0.0), (1.0, 0.01)) == pytest.approx(-0.573, abs=1e-2)


def test_describe_path_reads_rooms_turns_landmarks():
    facts = instr.describe_path(_House(), _LEGS)
    assert facts.start_room == "bedroom"
    assert facts.legs[0].turn_deg is None
    assert facts.legs[0].rooms == ["hallway", "kitchen"]
    # Second leg heads to +x and +z... from facing -z to (3, -2): a right turn of ~56 degrees.
    assert facts.legs[1].turn_deg == pytest.approx(-56.3, abs=0.5)
    assert facts.goal_room == "kitchen"
    assert facts.goal_landmark == "sink"
    assert "wall" not in facts.used_landmarks and "floor" not in facts.used_landmarks
    assert facts.length_m == pytest.approx(6.0 + np.hypot(3.0, 2.0))


def test_instructions_mention_the_path_and_are_deterministic():
    facts = instr.describe_path(_House(), _LEGS)
    texts = instr.generate_instructions(facts, seed=3, count=3)
    assert texts == instr.generate_instructions(facts, seed=3, count=3)
    assert len(set(texts)) == 3
    for t in texts:
        low = t.lower()
        assert "kitchen" in low or "sink" in low, t
        assert "right" in low, t  # the only turn is a right turn
        assert "left" not in low, t
        assert t.endswith(".") and t[0].isupper()
    assert instr.generate_instructions(facts, seed=4, count=3) != texts


def test_vocab_and_tokens_follow_r2r_ce():
    vocab = instr.build_vocab(["Walk into the kitchen.", "Stop next to the sink, then wait."])
    assert vocab["word_list"][:2] == ["<pad>", "<unk>"]
    assert vocab["PAD_INDEX"] == 0 and vocab["UNK_INDEX"] == 1
    assert vocab["num_vocab"] == len(vocab["word_list"]) == len(vocab["itos"])
    assert "," not in vocab["stoi"] and "." in vocab["stoi"]
    # Whole words (habitat's own tokenize splits at every "s": its keep=("'s") is a string, not a tuple).
    assert instr.tokenize("Pass the glass sofas, then stop?") == [
        "pass",
        "the",
        "glass",
        "sofas",
        "then",
        "stop",
    ]
    toks = instr.encode("Walk into the bathroom.", vocab)
    assert len(toks) == instr.MAX_INSTRUCTION_TOKENS
    assert toks[:5] == [
        vocab["stoi"]["walk"],
        vocab["stoi"]["into"],
        vocab["stoi"]["the"],
        1,
        vocab["stoi"]["."],
    ]
    assert set(toks[5:]) == {0}
    # habitat's own VocabDict accepts the word list unchanged (no <unk> prepended, same indices).
    from habitat.datasets.utils import VocabDict

    vd = VocabDict(word_list=vocab["word_list"])
    assert vd.UNK_INDEX == 1 and vd.PAD_INDEX == 0 and vd.stoi == vocab["stoi"]
