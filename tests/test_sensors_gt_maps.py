"""Ground-truth scene maps from habitat-sim's APIs (a stand-in sim: pathfinder + semantic annotations), their
egocentric crops, the on-disk cache, and the pictures of visualization.py."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from habitat_extensions.conventions import DEFAULT_MAP, Occupancy, local_to_world
from habitat_extensions.gt_maps import SceneMap, SceneMapProvider, build_scene_map
from habitat_extensions.mapping import HeightBands
from habitat_extensions.semantics import CM2_CLASS_COLORS, CM2_CLASS_ID, MPCAT40_ID
from habitat_extensions.visualization import colorize_occupancy, colorize_semantic_map, draw_episode

CELL = 0.05
LOWER = np.array([-2.0, 0.0, -1.5])
UPPER = np.array([2.0, 3.0, 1.5])


def box(category: str, centre, sizes):
    return SimpleNamespace(
        category=SimpleNamespace(index=lambda c=MPCAT40_ID[category]: c),
        aabb=SimpleNamespace(center=np.asarray(centre, float), sizes=np.asarray(sizes, float)),
    )


class FakeHabitatSim:
    """habitat-sim's surface that gt_maps uses: a 4 m x 3 m navigable floor at y = 0 and a few objects."""

    def __init__(self) -> None:
        self.topdown_calls = 0
        objects = [
            box("floor", [0, -0.05, 0], [4, 0.1, 3]),  # skipped: floor comes from the navmesh
            box("table", [1.0, 0.4, 0.5], [0.6, 0.8, 0.4]),
            box("chair", [1.0, 0.5, 0.5], [0.2, 1.0, 0.2]),  # smaller: painted over the table
            box("picture", [-1.0, 1.9, -1.4], [0.5, 0.4, 0.05]),  # above the obstacle band
            box("sofa", [0.0, 3.4, 0.0], [1.0, 0.8, 1.0]),  # the storey above
            None,
        ]
        self.pathfinder = SimpleNamespace(get_bounds=lambda: (LOWER, UPPER), get_topdown_view=self._topdown)
        self._objects = objects

    def _topdown(self, meters_per_pixel, height):
        self.topdown_calls += 1
        rows = round((UPPER[2] - LOWER[2]) / meters_per_pixel)
        cols = round((UPPER[0] - LOWER[0]) / meters_per_pixel)
        nav = np.zeros((rows, cols), dtype=bool)
        nav[4:-4, 4:-4] = True  # the walls' 0.2 m
        return nav

    def semantic_annotations(self):
        return SimpleNamespace(objects=self._objects)


def cell_of(x, z):
    return math.floor((z - LOWER[2]) / CELL), math.floor((x - LOWER[0]) / CELL)


def test_habitat_sim_scene_map_layers():
    scene = build_scene_map(FakeHabitatSim(), 0.0, CELL, HeightBands())
    assert scene.semantic.shape == (60, 80)
    assert scene.semantic[cell_of(0.0, 0.0)] == CM2_CLASS_ID["free-space"]
    assert scene.semantic[cell_of(0.85, 0.4)] == CM2_CLASS_ID["table"]
    assert scene.semantic[cell_of(1.0, 0.5)] == CM2_CLASS_ID["chair"]
    assert scene.semantic[cell_of(-1.0, -1.4)] == CM2_CLASS_ID["structure"]  # the wall ring, not the picture
    assert scene.semantic[cell_of(0.0, 0.0)] != CM2_CLASS_ID["sofa"] and not np.any(scene.semantic == 5)
    assert scene.semantic[0, 0] == CM2_CLASS_ID["structure"]  # inside the ring's 0.25 m
    assert scene.occupancy[cell_of(0.85, 0.4)] == Occupancy.OCCUPIED
    assert scene.occupancy[cell_of(0.0, 0.0)] == Occupancy.FREE
    # Outside the house (beyond the ring) is void.
    big = SceneMap(np.pad(scene.mpcat40, 10), scene.origin_xz - 10 * CELL, CELL)
    assert big.occupancy[0, 0] == Occupancy.VOID and big.semantic[0, 0] == 0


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
    assert image.shape[1] == 80 + 4 + 60  # the top-down view, a gap, the egocentric panel scaled to 60 px
    # The reference path is drawn in its colour through the free floor.
    r, c = cell_of(0.0, 0.0)
    from habitat_extensions.visualization import REFERENCE_PATH_COLOR

    assert tuple(image[r, c]) == REFERENCE_PATH_COLOR
    import imageio.v2 as imageio

    imageio.imwrite(tmp_path / "episode.png", image)
    assert np.array_equal(imageio.imread(tmp_path / "episode.png"), image)
