"""habitat-sim's navmesh read without habitat-sim, and its tryStep ported: checked against what habitat-sim
answered on the same file (``tests/data/navmesh``, written by ``python -m experiments.record_navmesh_fixture``; the live
comparison is in ``test_habitat_sim_parity.py``)."""

from __future__ import annotations

import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

from habitat_extensions.embedded.worlds.house import generate_house
from habitat_extensions.embedded.worlds.navmesh import DetourNavMesh, NavMeshFormatError
from habitat_extensions.embedded.worlds.scene_files import write_scene

DATA = Path(__file__).parent / "data" / "navmesh"
DNAV = ord("D") << 24 | ord("N") << 16 | ord("A") << 8 | ord("V")


@pytest.fixture(scope="module")
def recorded() -> dict:
    return dict(np.load(DATA / "habitat_sim.npz"))


@pytest.fixture(scope="module")
def navmesh() -> DetourNavMesh:
    return DetourNavMesh.load(DATA / "house.navmesh")


def test_the_file_habitat_sim_wrote_is_read(navmesh: DetourNavMesh, recorded: dict) -> None:
    """The tile's agent is habitat-lab's (radius 0.1 m, height 1.5 m, climb 0.2 m); every polygon is convex
    and lies on the floor; the recorded starts lie on polygons of one island."""
    assert (navmesh.walkable_radius, navmesh.walkable_height) == pytest.approx((0.1, 1.5))
    assert navmesh.walkable_climb == pytest.approx(0.2)
    assert len(navmesh.polys) > 100 and (navmesh.polys["vert_count"] >= 3).all()
    seed, lo, hi = (int(v) for v in recorded["house"])
    house = generate_house(seed, min_rooms=lo, max_rooms=hi)
    assert np.abs(navmesh.verts[:, 1] - house.floor_y).max() < 0.05
    for verts in navmesh._poly_verts[:200]:
        e = np.roll(verts[:, [0, 2]], -1, axis=0) - verts[:, [0, 2]]
        cross = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)
        assert (cross <= 1e-9).all() or (cross >= -1e-9).all()
    polys = [navmesh.find_nearest_poly(p)[0] for p in recorded["starts"]]
    assert None not in polys and len({int(navmesh.island[p]) for p in polys}) == 1


def test_try_step_answers_as_habitat_sim_did(navmesh: DetourNavMesh, recorded: dict) -> None:
    """200 one-step moves (0.25 m) from near obstacles, with and without sliding: habitat-sim's answers to
    1e-5 m. 60 are blocked: those test the slide."""
    blocked = 0
    for start, target, slide, stop in zip(
        recorded["starts"], recorded["targets"], recorded["try_step"], recorded["try_step_no_sliding"]
    ):
        assert navmesh.try_step(start, target) == pytest.approx(slide, abs=1e-5)
        assert navmesh.try_step(start, target, allow_sliding=False) == pytest.approx(stop, abs=1e-5)
        blocked += int(np.linalg.norm(slide - target) > 1e-3)
    assert blocked >= 50


def test_the_embedded_agent_walks_as_habitat_sims_did(recorded: dict, make_sim, tmp_path: Path) -> None:
    """The house's embedded scene with the navmesh beside it: the embedded simulator's agent takes the
    recorded walks step for step as habitat-sim's agent did (positions to 1e-5 m, every collision; measured:
    1.4e-6 m at worst, the headings' float32 rounding; computed in float64, a slide into a corner where two
    wall points tie in float32 ended 2.1e-5 m off); the same scene without the file moves on the grid."""
    from habitat_extensions.conventions import quaternion_coeffs_from_yaw

    seed, lo, hi = (int(v) for v in recorded["house"])
    glb = write_scene(generate_house(seed, min_rooms=lo, max_rooms=hi), tmp_path / "scenes")
    shutil.copy(DATA / "house.navmesh", glb.with_suffix(".navmesh"))
    sim = make_sim(glb, size=16, semantic=False)
    assert sim.pathfinder.navmesh is not None
    collisions = 0
    for start, yaw, actions, positions, collided in zip(
        recorded["walk_starts"], recorded["walk_yaws"], recorded["walk_actions"],
        recorded["walk_positions"], recorded["walk_collided"],
    ):  # fmt: skip
        sim.set_agent_state(start, quaternion_coeffs_from_yaw(float(yaw)))
        for step, (a, want, hit) in enumerate(zip(actions, positions, collided)):
            sim.step(int(a))
            got = np.asarray(sim.get_agent_state().position, dtype=np.float64)
            assert got == pytest.approx(want, abs=1e-5), step
            assert sim.previous_step_collided == bool(hit), step
            collisions += int(hit)
    assert collisions >= 100  # the walks slid along walls
    glb.with_suffix(".navmesh").unlink()
    assert make_sim(glb, size=16, semantic=False).pathfinder.navmesh is None


def _tile_offsets(data: bytes) -> dict[str, int]:
    """Byte offsets in the fixture file of its tile, its polygons and its BV tree (Detour's layout)."""
    tile = data.find(struct.pack("<i", DNAV))
    counts = struct.unpack_from("<9i", data, tile + 24)  # polyCount ... offMeshConCount
    polys = tile + 100 + counts[1] * 12
    links = polys + counts[0] * 32
    detail = links + counts[2] * 12
    bv = detail + counts[3] * 12 + counts[4] * 12 + counts[5] * 4
    return {"tile": tile, "polys": polys, "bv": bv, "poly_count": counts[0]}


def test_polygons_the_filter_refuses_are_walls(
    navmesh: DetourNavMesh, recorded: dict, tmp_path: Path
) -> None:
    """habitat-sim's filter passes walkable polygons only: with the polygon a free move ends on marked
    disabled (flags 4, as habitat-sim marks zero-area ones), the same move stops short of it."""
    data = bytearray((DATA / "house.navmesh").read_bytes())
    at = _tile_offsets(bytes(data))
    for start, target, slide in zip(recorded["starts"], recorded["targets"], recorded["try_step"]):
        a, b = navmesh.find_nearest_poly(start)[0], navmesh.find_nearest_poly(target)[0]
        if np.linalg.norm(slide - target) < 1e-6 and a != b:
            break
    struct.pack_into("<H", data, at["polys"] + b * 32 + 28, 4)  # dtPoly.flags
    (tmp_path / "disabled.navmesh").write_bytes(bytes(data))
    refused = DetourNavMesh.load(tmp_path / "disabled.navmesh")
    assert not refused.passable[b] and refused.passable.sum() == navmesh.passable.sum() - 1
    moved = refused.try_step(start, target)
    assert np.linalg.norm(moved - target) > 1e-3
    assert refused.find_nearest_poly(moved)[0] != b and refused.find_nearest_poly(target)[0] != b


def test_a_damaged_navmesh_is_refused_by_name(tmp_path: Path, make_sim) -> None:
    data = (DATA / "house.navmesh").read_bytes()
    at = _tile_offsets(data)
    version1 = bytearray(data[:44])
    struct.pack_into("<i", version1, 4, 1)  # version 1: the tile header right after the set header
    bad_vert_count, bad_leaf = bytearray(data), bytearray(data)
    bad_vert_count[at["polys"] + 30] = 7  # dtPoly.vertCount of polygon 0
    struct.pack_into("<i", bad_leaf, at["bv"] + 12, at["poly_count"] + 5)  # dtBVNode.i of node 0
    cases = {
        "short.navmesh": data[:20],
        "not_mset.navmesh": b"XXXX" + data[4:],
        "truncated.navmesh": data[: len(data) // 2],
        "version1_short.navmesh": bytes(version1),
        "seven_vertices.navmesh": bytes(bad_vert_count),
        "leaf_past_polygons.navmesh": bytes(bad_leaf),
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(NavMeshFormatError, match=name):
            DetourNavMesh.load(tmp_path / name)
    # A scene whose navmesh is damaged does not load silently on the grid: the error names the file.
    glb = write_scene(generate_house(4, min_rooms=3, max_rooms=4), tmp_path / "scenes")
    glb.with_suffix(".navmesh").write_bytes(data[: len(data) // 2])
    with pytest.raises(NavMeshFormatError, match=glb.stem + ".navmesh"):
        make_sim(glb, size=16, semantic=False)
