"""Procedural houses, scene files and the navigation grid of the embedded world."""

from __future__ import annotations

import json
import math
from collections import deque

import numpy as np
import pytest
from conftest import CORRIDOR_HALF_LENGTH, corridor_house

from habitat_extensions.embedded.worlds.house import generate_house
from habitat_extensions.embedded.worlds.mesh import house_mesh
from habitat_extensions.embedded.worlds.model import MIN_DOOR_WIDTH, WALL_THICKNESS, House
from habitat_extensions.embedded.worlds.navigation import GridPathfinder, NavGrid, semantic_topdown
from habitat_extensions.embedded.worlds.scene_files import load_house, write_scene
from habitat_extensions.semantics import MPCAT40_ID


def test_house_is_deterministic_per_seed() -> None:
    a, b, c = generate_house(7), generate_house(7), generate_house(8)
    assert json.dumps(a.to_json()) == json.dumps(b.to_json())
    assert json.dumps(a.to_json()) != json.dumps(c.to_json())
    assert House.from_json(a.to_json()).to_json() == a.to_json()


@pytest.mark.parametrize("seed", [0, 3, 11])
def test_room_graph_and_navigable_grid_are_connected(seed: int) -> None:
    house = generate_house(seed)
    assert 4 <= len(house.rooms) <= 10
    names = [r.name for r in house.rooms]
    adj: dict[str, set[str]] = {n: set() for n in names}
    for d in house.doorways:
        assert d.width >= MIN_DOOR_WIDTH - 1e-9
        adj[d.rooms[0]].add(d.rooms[1])
        adj[d.rooms[1]].add(d.rooms[0])
    seen, todo = {names[0]}, deque([names[0]])
    while todo:
        for m in adj[todo.popleft()] - seen:
            seen.add(m)
            todo.append(m)
    assert seen == set(names)
    grid = NavGrid.from_house(house)
    for d in house.doorways:
        assert grid.is_navigable_xz(*d.center_xz), f"doorway {d} not in the main navigable component"
    for room in house.rooms:
        free, main = grid.room_coverage(*room.min_xz, *room.max_xz)
        assert main >= 0.5 * free > 0, room


def test_objects_follow_room_types_and_mpcat40() -> None:
    rooms_of: dict[str, set[str]] = {}
    for seed in range(6):
        house = generate_house(seed)
        types = {r.name: r.room_type for r in house.rooms}
        ids = [o.object_id for o in house.objects]
        assert ids == list(range(1, len(ids) + 1))
        for o in house.objects:
            assert o.mpcat40_id == MPCAT40_ID[o.category]
            rooms_of.setdefault(o.category, set()).add(types[o.room])
            assert all(lo <= hi for lo, hi in zip(o.bbox_min, o.bbox_max))
    assert rooms_of["toilet"] == {"bathroom"}
    assert rooms_of["bed"] == {"bedroom"}
    assert {"wall", "floor", "ceiling", "door", "window", "chair", "table", "sink"} <= set(rooms_of)


def test_glb_round_trip(tmp_path) -> None:
    import trimesh

    house = generate_house(5, min_rooms=4, max_rooms=5)
    glb = write_scene(house, tmp_path)
    assert glb == tmp_path / house.scene_id / f"{house.scene_id}.glb"
    assert not list(tmp_path.glob("**/*.tmp"))
    mesh = next(iter(trimesh.load(glb).geometry.values()))
    n_tris = len(house_mesh(house)["positions"]) // 3
    assert len(mesh.faces) == n_tris < 20000
    inst = np.asarray(mesh.vertex_attributes["_INSTANCE_ID"]).reshape(-1)[mesh.faces[:, 0]].astype(int)
    assert set(np.unique(inst)) == {o.object_id for o in house.objects}
    cats = np.asarray(mesh.vertex_attributes["_MPCAT40_ID"]).reshape(-1)[mesh.faces[:, 0]].astype(int)
    by_id = {o.object_id: o.mpcat40_id for o in house.objects}
    assert all(by_id[i] == c for i, c in zip(inst[:200], cats[:200]))
    assert load_house(glb).to_json() == house.to_json()
    assert load_house(glb.with_suffix(".json")).to_json() == house.to_json()


def test_load_house_errors_name_the_file(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match=r"nowhere\.json"):
        load_house(tmp_path / "nowhere.glb")
    bad = tmp_path / "bad.json"
    bad.write_text('{"scene_id": "x"')
    with pytest.raises(ValueError, match=r"bad\.json"):
        load_house(bad)
    bad.write_text('{"scene_id": "x"}')
    with pytest.raises(ValueError, match=r"bad\.json"):
        load_house(bad)


def test_geodesic_is_euclidean_in_a_straight_corridor() -> None:
    pf = GridPathfinder.from_house(corridor_house(False))
    a, b = np.array([0.0, 0.0, -4.0]), np.array([0.0, 0.0, 4.0])
    assert pf.geodesic_distance(a, b) == pytest.approx(8.0, rel=1e-6)  # line of sight: exact
    # The fast-marching field itself (used around corners) is within 2% too.
    field = pf._field(np.array([[0.0, 4.0]]))
    assert pf._field_value(field, 0.0, -4.0) == pytest.approx(8.0, rel=0.02)
    assert pf._field_value(field, 0.3, -2.0) == pytest.approx(math.hypot(0.3, 6.0), rel=0.02)
    path = pf.find_path(a, b)
    assert len(path) == 2 and np.allclose(path[0], a) and np.allclose(path[-1], b)


def test_geodesic_goes_around_an_obstacle() -> None:
    pf = GridPathfinder.from_house(corridor_house(True))
    a, b = np.array([-0.5, 0.0, -3.0]), np.array([-0.5, 0.0, 3.0])
    d = pf.geodesic_distance(a, b)
    path = pf.find_path(a, b)
    length = sum(float(np.linalg.norm(p - q)) for p, q in zip(path[1:], path[:-1]))
    # Around the box through the gap at x in [0.54, 0.84] (grown by the 0.1 m radius).
    corner = (0.44 + 0.1, 0.3 + 0.1)
    expected = 2 * math.hypot(corner[0] + 0.5, 3.0 - corner[1]) + 2 * corner[1]
    assert d > 6.3  # Euclidean: 6.0
    assert length == pytest.approx(expected, rel=0.01)
    assert d == pytest.approx(expected, rel=0.03)
    assert np.allclose(path[0], a) and np.allclose(path[-1], b) and len(path) >= 3
    assert pf.geodesic_distance(a, [b, a + np.array([0.0, 0.0, 1.0])]) == pytest.approx(1.0, rel=1e-6)
    # Unreachable (outside the house, snapped to the nearest navigable cell) is still finite; a goal cell
    # that exists but the query point snaps: geodesic from a point inside the obstacle snaps out of it.
    assert math.isfinite(pf.geodesic_distance(np.array([0.0, 0.0, 0.0]), b))


def test_pathfinder_api_shapes() -> None:
    pf = GridPathfinder.from_house(generate_house(2, max_rooms=6))
    pf.seed(3)
    p1 = pf.get_random_navigable_point()
    pf.seed(3)
    assert np.array_equal(p1, pf.get_random_navigable_point())
    assert pf.is_navigable(p1) and not pf.is_navigable(p1 + np.array([0, 2.0, 0]))
    lo, hi = pf.get_bounds()
    assert lo.shape == hi.shape == (3,) and np.all(hi[[0, 2]] > lo[[0, 2]])
    view = pf.get_topdown_view(0.1, float(p1[1]))
    assert view.dtype == bool
    # habitat-sim's PathFinder::getTopDownView: int(span / mpp) pixels (truncated), pixel (h, w) samples the
    # corner point (min_x + w mpp, min_z + h mpp).
    assert view.shape == (int((hi[2] - lo[2]) / 0.1), int((hi[0] - lo[0]) / 0.1))
    assert view.any()
    for h, w in [(0, 0), *np.argwhere(view)[:: max(1, int(view.sum()) // 40)], *np.argwhere(~view)[::97]]:
        x, z = float(lo[0]) + w * 0.1, float(lo[2]) + h * 0.1
        assert view[h, w] == pf.grid.is_navigable_xz(x + 1e-7, z + 1e-7), (h, w)
    # At the grid's own resolution every navigable cell's lower corner is its sample: the view is the grid.
    fine = pf.get_topdown_view(pf.grid.cell_size, float(p1[1]))
    r0, c0 = pf.grid.cell_of(float(lo[0]) + 1e-6, float(lo[2]) + 1e-6)
    expect = pf.grid.nav[r0 : r0 + fine.shape[0], c0 : c0 + fine.shape[1]]
    assert np.array_equal(fine, expect)
    far = pf.snap_point([100.0, 0.0, 100.0])
    assert pf.is_navigable(far)


def test_semantic_topdown_is_exact() -> None:
    house = corridor_house(True)
    st = semantic_topdown(house, cell_size=0.05)

    def at(x: float, z: float) -> int:
        return int(st.ids[int((z - st.origin_xz[1]) / 0.05), int((x - st.origin_xz[0]) / 0.05)])

    assert at(0.0, 0.0) == MPCAT40_ID["cabinet"]
    assert at(0.7, 0.0) == MPCAT40_ID["floor"]
    assert at(0.0, -CORRIDOR_HALF_LENGTH) == MPCAT40_ID["wall"]
    assert at(0.0, 3.0) == MPCAT40_ID["floor"]
    assert st.ids.dtype == np.int16
    assert st.origin_xz[0] == pytest.approx(-1.0 - WALL_THICKNESS / 2)
    # Doorways stay open in generated houses (lintels are ignored).
    g = generate_house(4)
    gt = semantic_topdown(g)
    for d in g.doorways:
        r = int((d.center_xz[1] - gt.origin_xz[1]) / 0.05)
        c = int((d.center_xz[0] - gt.origin_xz[0]) / 0.05)
        assert gt.ids[r, c] == MPCAT40_ID["floor"]


def test_furniture_recipes_are_named_data_and_relative_ones_sit_on_their_parent() -> None:
    from habitat_extensions.embedded.worlds.furniture import RECIPES, RELATIVE_PLACEMENTS, Placement, Recipe

    # A relative placement names a category placed before it in the same room type.
    for room_type, recipes in RECIPES.items():
        for k, recipe in enumerate(recipes):
            if recipe.placement in RELATIVE_PLACEMENTS:
                assert recipe.relative_to in {r.category for r in recipes[:k]}, (room_type, recipe)
    with pytest.raises(ValueError, match=r"recipe 'cushion': placement 'on' needs relative_to"):
        Recipe("cushion", (0.4, 0.5), (0.15, 0.2), (0.4, 0.45), Placement.ON, 1.0, (1, 2))
    with pytest.raises(ValueError, match=r"recipe 'bed': placement 'wall' takes no relative_to \('sofa'\)"):
        Recipe("bed", (1.4, 1.8), (1.9, 2.1), (0.5, 0.6), Placement.WALL, 1.0, (1, 1), relative_to="sofa")
    with pytest.raises(ValueError, match=r"recipe 'bed': mount_height is for mounted pieces, not 'wall'"):
        Recipe(
            "bed", (1.4, 1.8), (1.9, 2.1), (0.5, 0.6), Placement.WALL, 1.0, (1, 1), mount_height=(0.8, 1.0)
        )
    # Placement.ON puts a cushion on top of its room's sofa / bed: its bottom is the parent's top, inside its
    # footprint (where the connectivity repair kept the parent: it may drop a bed and leave the cushion).
    on_parent = 0
    for seed in range(12):
        house = generate_house(seed)
        for cushion in (o for o in house.objects if o.category == "cushion"):
            parents = [o for o in house.objects if o.room == cushion.room and o.category in ("sofa", "bed")]
            if not parents:
                continue
            assert any(
                cushion.bbox_min[1] == pytest.approx(p.bbox_max[1], abs=1e-3)
                and p.bbox_min[0] - 1e-3 <= cushion.bbox_min[0]
                and cushion.bbox_max[0] <= p.bbox_max[0] + 1e-3
                for p in parents
            ), (seed, cushion.name)
            on_parent += 1
    assert on_parent >= 10
    # Towels hang lower than pictures (their recipe's mount_height), every mounted piece within its range.
    objects = [o for seed in range(12) for o in generate_house(seed).objects]
    towels = [o for o in objects if o.category == "towel"]
    pictures = [o for o in objects if o.category == "picture"]
    assert towels and pictures
    assert all(0.8 <= o.bbox_min[1] <= 1.0 for o in towels)
    assert all(1.2 <= o.bbox_min[1] <= 1.5 for o in pictures)


def _box_world(*boxes: tuple[float, float, float, float]) -> GridPathfinder:
    """A 4 m x 4 m floor around the origin with the given obstacle footprints (agent radius 0.1 m)."""
    return GridPathfinder(NavGrid(np.array([[-2.0, -2.0, 2.0, 2.0]]), np.array(boxes), floor_y=0.0))


def _step(pf: GridPathfinder, start: tuple[float, float], end: tuple[float, float]) -> np.ndarray:
    out = pf.try_step(np.array([start[0], 0.0, start[1]]), np.array([end[0], 0.0, end[1]]))
    assert out[1] == 0.0
    return out[[0, 2]].astype(np.float64)


def test_obstacles_grow_round_corners_like_recasts_erosion() -> None:
    grid = _box_world((0.0, 0.0, 1.0, 1.0)).grid
    # Cell centres at -0.075 and -0.025: (-0.075, -0.075) is 0.106 m from the corner (free; a square
    # footprint grown by the radius covered it), (-0.075, -0.025) is 0.079 m from the box.
    assert grid.free[grid.cell_of(-0.075, -0.075)]
    assert not grid.free[grid.cell_of(-0.075, -0.025)]
    assert not grid.free[grid.cell_of(0.5, -0.075)]
    assert grid.line_of_sight(np.array([-0.09, -0.3]), np.array([-0.09, -0.05]))  # past the round corner
    assert not grid.line_of_sight(np.array([-0.05, -0.3]), np.array([-0.05, -0.05]))


def test_try_step_ends_at_the_reachable_free_point_nearest_the_target() -> None:
    r2 = 0.1 + 2e-4  # where a stopped agent stays: the radius and a margin
    pf = _box_world((0.0, 0.0, 1.0, 1.0))
    # A face at 45 degrees: slide along it, to the target's projection on the grown face.
    assert np.allclose(_step(pf, (0.5, -0.2), (0.677, -0.023)), (0.677, -r2), atol=1e-9)
    # Into the round corner: out along the corner's normal through the target (a square corner stops at z=-0.1).
    assert np.allclose(_step(pf, (-0.05, -0.3), (-0.05, -0.05)), np.full(2, -r2 / math.sqrt(2)), atol=1e-6)
    # Past the corner within the radius of a square footprint: a free move, no collision.
    assert np.allclose(_step(pf, (-0.09, -0.3), (-0.09, -0.05)), (-0.09, -0.05), atol=1e-6)
    # A concave corner (the box against a wall): stop in the corner, clear of both.
    pf = _box_world((0.0, 0.0, 1.0, 1.0), (-1.0, 1.0, 1.0, 1.2))
    end = _step(pf, (-0.25, 0.75), (-0.073, 0.927))
    assert np.allclose(end, (-r2, 1.0 - r2), atol=1e-6)
    assert np.array_equal(
        _step(pf, tuple(end), tuple(end + np.array([0.177, 0.177]))), end
    )  # pinned: it stays put
    # A thin wall with the target beyond it: the way round is far, so stop on this side (never through).
    pf = _box_world((-1.0, 0.0, 1.0, 0.02))
    assert np.allclose(_step(pf, (0.0, -0.11), (0.0, 0.14)), (0.0, -r2), atol=1e-6)
    # Without sliding: stop where the move first meets the grown face (z = -0.1), 0.8 of the way there.
    stopped = pf.try_step_no_sliding(np.array([0.3, 0.0, -0.3]), np.array([0.5, 0.0, -0.05]))
    assert np.allclose(stopped[[0, 2]], (0.3 + 0.2 * 0.8, -0.1), atol=1e-3)
    # Round a corner from every heading: clear of the box, and at most a few mm beyond the step's length.
    pf = _box_world((0.0, 0.0, 1.0, 1.0))
    for heading in np.linspace(0.0, 2 * math.pi, 73):
        start = np.array([-0.15, -0.15])
        end = _step(pf, tuple(start), tuple(start + 0.25 * np.array([math.cos(heading), math.sin(heading)])))
        assert np.hypot(*(end - start)) <= 0.26
        assert float(pf.grid.clearance(end[None])[0]) > 0.1


def test_format_1_scenes_keep_the_square_footprint_motion(tmp_path) -> None:
    """A scene written before round corners (format 1: no "obstacle_corners") loads with square footprints and
    the face slide, so its dataset's recorded reference actions still replay to the recorded locations."""
    house = generate_house(3, max_rooms=5)
    glb = write_scene(house, tmp_path)
    assert load_house(glb).obstacle_corners == "round"
    description = json.loads(glb.with_suffix(".json").read_text())
    assert description["format"] == "cm2_embedded_house/2"
    del description["obstacle_corners"]
    description["format"] = "cm2_embedded_house/1"
    glb.with_suffix(".json").write_text(json.dumps(description))
    old = load_house(glb)
    assert old.obstacle_corners == "square"
    pf = GridPathfinder(
        NavGrid(np.array([[-2.0, -2.0, 2.0, 2.0]]), np.array([[0.0, 0.0, 1.0, 1.0]]), 0.0, corners="square")
    )
    assert not pf.grid.free[pf.grid.cell_of(-0.075, -0.075)]  # the square covers the corner
    stop = pf.try_step(np.array([-0.05, 0.0, -0.3]), np.array([-0.05, 0.0, -0.05]))
    assert np.allclose(
        stop[[0, 2]], (-0.05, -0.1 - 1e-4), atol=1e-6
    )  # head-on into the face: no slide round it
    # Face slide: the motion along the face that was hit goes on past the corner in a straight line; round
    # corners reach the target itself, round the corner.
    start, target = np.array([0.9, 0.0, -0.2]), np.array([1.15, 0.0, -0.05])
    assert np.allclose(pf.try_step(start, target)[[0, 2]], (1.15, -0.1), atol=1e-4)
    assert np.allclose(_box_world((0.0, 0.0, 1.0, 1.0)).try_step(start, target), target, atol=1e-6)
    assert round(float(GridPathfinder.from_house(old).navigable_area), 4) < round(
        float(GridPathfinder.from_house(house).navigable_area), 4
    )
    with pytest.raises(ValueError, match="obstacle corners must be one of"):
        NavGrid(np.array([[-2.0, -2.0, 2.0, 2.0]]), np.zeros((0, 4)), 0.0, corners="rounded")
