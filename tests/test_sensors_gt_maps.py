"""Ground-truth scene maps from habitat-sim's APIs (a stand-in sim: pathfinder + semantic annotations), their
egocentric crops, the on-disk cache, and the pictures of visualization.py."""

from __future__ import annotations

import logging
import math
from types import SimpleNamespace

import numpy as np
import pytest

from habitat_extensions.conventions import DEFAULT_MAP, Occupancy, local_to_world
from habitat_extensions.semantics import CM2_CLASS_COLORS, CM2_CLASS_ID, MPCAT40_ID
from habitat_extensions.task.gt_maps import SceneMap, SceneMapProvider, build_scene_map, scene_fingerprint
from habitat_extensions.task.mapping import HeightBands
from habitat_extensions.task.visualization import colorize_occupancy, colorize_semantic_map, draw_episode

CELL = 0.05
LOWER = np.array([-2.0, 0.0, -1.5])
UPPER = np.array([2.0, 3.0, 1.5])
FLOOR_HALF = (1.79, 1.29)  # the floor inside the walls; its edges are not on a sample point
AGENT_RADIUS = 0.1
BAND = (0.2, 1.5)  # obstacle band of the navmesh (max climb .. agent height)
WALL_YAW = math.pi / 4
WALL_OBB = SimpleNamespace(
    center=np.array([-0.8, 1.0, 0.3]),
    half_extents=np.array([0.6, 1.0, 0.05]),
    rotation=np.array([0.0, math.sin(WALL_YAW / 2), 0.0, math.cos(WALL_YAW / 2)]),  # [x, y, z, w]
)


def _yaw_rotation(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def box(category, centre, sizes, obb=None):
    obj = SimpleNamespace(
        category=SimpleNamespace(index=lambda c=MPCAT40_ID[category]: c),
        aabb=SimpleNamespace(center=np.asarray(centre, float), sizes=np.asarray(sizes, float)),
    )
    if obb is not None:
        obj.obb = obb
    return obj


def diagonal_wall(with_obb=True):
    """A 1.2 m wall at 45 degrees: its AABB (0.92 m square) is mostly free floor."""
    rot = _yaw_rotation(WALL_YAW)
    sizes = 2 * np.abs(rot) @ WALL_OBB.half_extents
    wall = box("wall", WALL_OBB.center, sizes, WALL_OBB if with_obb else None)
    wall.true_obb = WALL_OBB  # the fake navmesh's geometry, annotated or not
    return wall


def _footprint_distance(obj, x, z):
    """Ground-plane distance from (x, z) to an object's true footprint (its OBB, else its AABB)."""
    obb = getattr(obj, "true_obb", None) or getattr(obj, "obb", None)
    if obb is not None:
        d = np.array([x, 0.0, z]) - obb.center
        local = _yaw_rotation(WALL_YAW).T @ d
        ex, ez = obb.half_extents[0], obb.half_extents[2]
    else:
        local = np.array([x, 0.0, z]) - obj.aabb.center
        ex, ez = obj.aabb.sizes[0] / 2, obj.aabb.sizes[2] / 2
    return math.hypot(max(abs(local[0]) - ex, 0.0), max(abs(local[2]) - ez, 0.0))


def _in_band(obj):
    if obj is None or obj.category.index() == MPCAT40_ID["floor"]:
        return False
    c, sz = obj.aabb.center, obj.aabb.sizes
    return c[1] + sz[1] / 2 >= BAND[0] and c[1] - sz[1] / 2 <= BAND[1]


class FakeHabitatSim:
    """habitat-sim's surface that gt_maps uses: a 3.58 m x 2.58 m floor at y = 0 inside 0.2 m walls, a few
    objects, and a navmesh like habitat-sim's: the floor minus every obstacle grown by the agent radius,
    sampled by ``get_topdown_view`` with PathFinder::getTopDownView's rule (int(span / mpp) pixels, pixel
    (h, w) = the corner point (min_x + w mpp, min_z + h mpp))."""

    def __init__(self, extra=(), wall_obb=True) -> None:
        self.topdown_calls = 0
        objects = [
            box("floor", [0, -0.05, 0], [4, 0.1, 3]),  # skipped: floor comes from the navmesh
            box("table", [1.01, 0.4, 0.51], [0.6, 0.8, 0.4]),  # x 0.71 .. 1.31, z 0.31 .. 0.71
            box("chair", [1.01, 0.5, 0.51], [0.2, 1.0, 0.2]),  # smaller: painted over the table
            box("picture", [-1.0, 1.9, -1.4], [0.5, 0.4, 0.05]),  # above the obstacle band
            box("sofa", [0.0, 3.4, 0.0], [1.0, 0.8, 1.0]),  # the storey above
            diagonal_wall(wall_obb),
            *extra,
            None,
        ]
        self.pathfinder = SimpleNamespace(get_bounds=lambda: (LOWER, UPPER), get_topdown_view=self._topdown)
        self._objects = objects
        self._obstacles = [o for o in objects if _in_band(o)]

    def navigable_at(self, x, z):
        if abs(x) > FLOOR_HALF[0] or abs(z) > FLOOR_HALF[1]:
            return False
        return all(_footprint_distance(o, x, z) > AGENT_RADIUS for o in self._obstacles)

    def _topdown(self, meters_per_pixel, height):
        self.topdown_calls += 1
        rows = int((UPPER[2] - LOWER[2]) / meters_per_pixel)
        cols = int((UPPER[0] - LOWER[0]) / meters_per_pixel)
        nav = np.zeros((rows, cols), dtype=bool)
        for h in range(rows):
            for w in range(cols):
                nav[h, w] = self.navigable_at(
                    LOWER[0] + w * meters_per_pixel, LOWER[2] + h * meters_per_pixel
                )
        return nav

    def semantic_annotations(self):
        return SimpleNamespace(objects=self._objects)


_SCENE = build_scene_map(FakeHabitatSim(), 0.0, CELL, HeightBands())


def cell_of(x, z, scene=_SCENE):
    row, col = scene.world_to_cell(np.array([x, z]))
    return int(row), int(col)


def centres(scene):
    rows, cols = scene.semantic.shape
    xs = scene.origin_xz[0] + (np.arange(cols) + 0.5) * scene.cell_size
    zs = scene.origin_xz[1] + (np.arange(rows) + 0.5) * scene.cell_size
    return xs, zs


def test_habitat_sim_scene_map_layers():
    scene = _SCENE
    assert scene.semantic.shape == (60 + 4, 80 + 4)  # the sampled area and a margin of 2 cells for walls
    assert scene.semantic[cell_of(0.0, 0.0)] == CM2_CLASS_ID["free-space"]
    assert scene.semantic[cell_of(0.85, 0.4)] == CM2_CLASS_ID["table"]
    assert scene.semantic[cell_of(1.0, 0.5)] == CM2_CLASS_ID["chair"]  # its top is higher: on top
    # One cell of wall closes the floor (|z| <= 1.29) off; the picture above the obstacle band is not painted.
    assert scene.semantic[cell_of(-1.0, -1.31)] == CM2_CLASS_ID["structure"]
    assert scene.semantic[cell_of(-1.0, -1.4)] == 0
    assert scene.semantic[cell_of(0.0, 0.0)] != CM2_CLASS_ID["sofa"] and not np.any(scene.semantic == 5)
    assert scene.occupancy[cell_of(0.85, 0.4)] == Occupancy.OCCUPIED
    assert scene.occupancy[cell_of(0.0, 0.0)] == Occupancy.FREE
    assert scene.occupancy[0, 0] == Occupancy.VOID and scene.semantic[0, 0] == 0  # outside the house


def test_egocentric_crop_of_the_scene_map_follows_the_pose():
    scene = build_scene_map(FakeHabitatSim(), 0.0, CELL, HeightBands())
    # Agent at the origin facing +x (yaw -90 deg: turned right): the chair at (1.0, 0.5) is 1 m ahead and
    # 0.5 m to the right.
    pose = np.array([0.0, 0.0, -math.pi / 2])
    crop = scene.egocentric_crop(pose, DEFAULT_MAP, "semantic")
    ahead_right = local_to_world(np.array([0.5, -1.0]), pose[:2], pose[2])
    np.testing.assert_allclose(ahead_right, [1.0, 0.5], atol=1e-12)
    row, col = DEFAULT_MAP.local_to_cell(0.5, -1.0)
    assert (
        crop[math.floor(row) - 1 : math.floor(row) + 1, math.floor(col) - 1 : math.floor(col) + 1].max()
        == (CM2_CLASS_ID["chair"])
    )
    assert crop[96, 96] == CM2_CLASS_ID["free-space"] and crop[0, 0] == 0  # 4.8 m away: outside the house
    occ = scene.egocentric_crop(pose, DEFAULT_MAP, "occupancy")
    assert set(np.unique(occ)) == {Occupancy.VOID, Occupancy.OCCUPIED, Occupancy.FREE}


def test_cell_centres_are_the_topdown_sample_points():
    """The cells' corner is the navmesh's lower bound, and their centres are get_topdown_view samples (taken at
    half the cell size): a half-cell shift puts the free/occupied edge one cell off on one side: caught here."""
    sim = FakeHabitatSim()
    scene = _SCENE
    np.testing.assert_allclose(scene.origin_xz, LOWER[[0, 2]] - 2 * CELL)  # 2 cells of margin
    xs, zs = centres(scene)
    for r, z in enumerate(zs):
        for c, x in enumerate(xs):
            assert (scene.occupancy[r, c] == Occupancy.FREE) == sim.navigable_at(x, z), (r, c, x, z)
    # The table's edge x = 0.71 lands in the exact cell: the first centre at or past it is table, the one
    # before is not.
    row = cell_of(0.85, 0.5)[0]
    first = int(np.searchsorted(xs, 0.71))
    assert scene.semantic[row, first] == CM2_CLASS_ID["table"]
    assert scene.semantic[row, first - 1] != CM2_CLASS_ID["table"]
    table = [
        (r, c)
        for r, z in enumerate(zs)
        for c, x in enumerate(xs)
        if 0.71 <= x <= 1.31 and 0.31 <= z <= 0.71 and not (0.91 <= x <= 1.11 and 0.41 <= z <= 0.61)
    ]
    assert {tuple(rc) for rc in np.argwhere(scene.semantic == CM2_CLASS_ID["table"])} == set(table)


@pytest.mark.parametrize("with_obb", [True, False])
def test_rotated_objects_never_cover_navigable_floor(with_obb):
    sim = FakeHabitatSim(wall_obb=with_obb)
    scene = build_scene_map(sim, 0.0, CELL, HeightBands())
    xs, zs = centres(scene)
    nav = np.array([[sim.navigable_at(x, z) for x in xs] for z in zs])
    assert nav.sum() > 1000 and np.all(scene.occupancy[nav] == Occupancy.FREE)
    # A corner of the wall's AABB, 0.5 m from the wall itself, stays free floor.
    corner = cell_of(-1.2, -0.1, scene)
    assert sim.navigable_at(-1.2, -0.1) and scene.occupancy[corner] == Occupancy.FREE
    # Cell centres on the wall itself are wall (structure).
    along = _yaw_rotation(WALL_YAW) @ np.array([1.0, 0.0, 0.0])
    for t in np.linspace(-0.55, 0.55, 12):
        p = WALL_OBB.center + t * along
        assert scene.semantic[cell_of(p[0], p[2], scene)] == CM2_CLASS_ID["structure"], t


def test_oriented_boxes_are_rasterised_when_given():
    # A cabinet turned 45 degrees far from the navmesh's edge: with its OBB only its own footprint is cabinet.
    rot = _yaw_rotation(WALL_YAW)
    half = np.array([0.3, 0.4, 0.1])
    obb = SimpleNamespace(center=np.array([-0.8, 0.4, -0.6]), half_extents=half, rotation=WALL_OBB.rotation)
    cabinet = box("cabinet", obb.center, 2 * np.abs(rot) @ half, obb)
    scene = build_scene_map(FakeHabitatSim(extra=[cabinet]), 0.0, CELL, HeightBands())
    xs, zs = centres(scene)
    got = {tuple(rc) for rc in np.argwhere(scene.semantic == CM2_CLASS_ID["cabinet"])}
    want = set()
    for r, z in enumerate(zs):
        for c, x in enumerate(xs):
            local = rot.T @ (np.array([x, 0.0, z]) - obb.center)
            if abs(local[0]) <= half[0] and abs(local[2]) <= half[2]:
                want.add((r, c))
    assert want and got == want


def test_provider_caches_on_disk_atomically(tmp_path):
    sim = FakeHabitatSim()
    provider = SceneMapProvider(str(tmp_path), CELL)
    first = provider.get(sim, "data/scene_datasets/mp3d/abc/abc.glb", 0.02)
    assert provider.get(sim, "data/scene_datasets/mp3d/abc/abc.glb", 0.01) is first  # same storey, memory
    assert sim.topdown_calls == 1
    files = list(tmp_path.iterdir())
    assert (
        len(files) == 1 and files[0].suffix == ".npz" and "abc" in files[0].name and "50mm" in files[0].name
    )
    # A new process (provider) reads the file instead of rebuilding.
    again = SceneMapProvider(str(tmp_path), CELL).get(sim, "data/scene_datasets/mp3d/abc/abc.glb", 0.0)
    assert sim.topdown_calls == 1
    assert np.array_equal(again.semantic, first.semantic) and np.allclose(again.origin_xz, first.origin_xz)
    # Another storey or cell size is another entry.
    SceneMapProvider(str(tmp_path), CELL).get(sim, "data/scene_datasets/mp3d/abc/abc.glb", 3.0)
    SceneMapProvider(str(tmp_path), 0.1).get(sim, "data/scene_datasets/mp3d/abc/abc.glb", 0.0)
    assert len(list(tmp_path.glob("*.npz"))) == 3 and not list(tmp_path.glob(".*tmp*"))


def test_a_staircase_walked_up_and_down_builds_each_floor_key_once():
    """Stairs give a floor key every 0.1 m of height: 31 keys over 3 m, all kept in memory (no cache_dir)."""
    sim = FakeHabitatSim()
    provider = SceneMapProvider(None, CELL)
    heights = [round(0.1 * i, 1) for i in range(31)]
    for height in heights + heights[::-1]:
        provider.get(sim, "data/scene_datasets/mp3d/abc/abc.glb", height)
    assert sim.topdown_calls == 31


@pytest.mark.parametrize("garbage", [b"not a zip file", b"PK\x03\x04truncated", None])
def test_corrupt_cache_file_is_rebuilt_with_a_warning(tmp_path, caplog, garbage):
    sim = FakeHabitatSim()
    scene_id = "data/scene_datasets/mp3d/abc/abc.glb"
    good = SceneMapProvider(str(tmp_path), CELL).get(sim, scene_id, 0.0)
    [path] = tmp_path.glob("*.npz")
    if garbage is None:  # a valid .npz of something else (an incompatible cache file)
        with open(path, "wb") as f:
            np.savez(f, other=np.zeros(3))
    else:
        path.write_bytes(garbage)
    with caplog.at_level(logging.WARNING, logger="habitat_extensions.task.gt_maps"):
        again = SceneMapProvider(str(tmp_path), CELL).get(sim, scene_id, 0.0)
    assert sim.topdown_calls == 2  # rebuilt
    assert str(path) in caplog.text and "rebuilding" in caplog.text
    assert np.array_equal(again.semantic, good.semantic)
    assert np.array_equal(SceneMap.from_file(path).semantic, good.semantic)  # overwritten with a valid map
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # atomically: no temp file left


def test_cache_key_follows_the_scene_content(tmp_path):
    scene_dir = tmp_path / "scenes" / "s1"
    scene_dir.mkdir(parents=True)
    glb, desc = scene_dir / "s1.glb", scene_dir / "s1.json"
    glb.write_bytes(b"glTF")
    desc.write_text('{"house": 1}')
    cache = tmp_path / "cache"
    sim = FakeHabitatSim()
    SceneMapProvider(str(cache), CELL).get(sim, str(glb), 0.0)
    desc.write_text('{"house": 2}')  # the same scene name, another house (a regenerated dataset)
    SceneMapProvider(str(cache), CELL).get(sim, str(glb), 0.0)
    assert sim.topdown_calls == 2 and len(list(cache.glob("*.npz"))) == 2
    desc.write_text('{"house": 1}')
    SceneMapProvider(str(cache), CELL).get(sim, str(glb), 0.0)
    assert sim.topdown_calls == 2  # the first house's map again, from disk
    # The embedded simulator: its loaded house is the content.
    house_a = SimpleNamespace(to_json=lambda: {"rooms": [1]})
    house_b = SimpleNamespace(to_json=lambda: {"rooms": [2]})
    assert scene_fingerprint(SimpleNamespace(house=house_a), "x") != scene_fingerprint(
        SimpleNamespace(house=house_b), "x"
    )


def test_pictures(tmp_path):
    ids = np.array([[0, CM2_CLASS_ID["chair"]], [CM2_CLASS_ID["free-space"], 26]])
    assert np.array_equal(colorize_semantic_map(ids), CM2_CLASS_COLORS[ids])
    occ = colorize_occupancy(np.array([[0, 1, 2]]))
    assert occ.shape == (1, 3, 3) and occ.dtype == np.uint8 and len({tuple(c) for c in occ[0]}) == 3
    scene = build_scene_map(FakeHabitatSim(), 0.0, CELL, HeightBands())
    path = np.array([[-1.5, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    ego = np.zeros((192, 192), dtype=np.uint8)
    image = draw_episode(
        scene, agent_path=path[:2], reference_path=path, agent_pose=np.array([0.0, 1.0, 0.0]),
        egocentric_semantic=ego, predicted_waypoints=path, gt_waypoints=path,
    )  # fmt: skip
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[0] == scene.semantic.shape[0]
    assert image.shape[1] == 84 + 4 + 64  # the top-down view, a gap, the egocentric panel scaled to 64 px
    # The reference path is drawn in its colour through the free floor.
    r, c = cell_of(0.0, 0.0)
    from habitat_extensions.task.visualization import REFERENCE_PATH_COLOR

    assert tuple(image[r, c]) == REFERENCE_PATH_COLOR
    import imageio.v2 as imageio

    imageio.imwrite(tmp_path / "episode.png", image)
    assert np.array_equal(imageio.imread(tmp_path / "episode.png"), image)
