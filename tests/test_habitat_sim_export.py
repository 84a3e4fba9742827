"""The MP3D-style export of an embedded house (files and frames; no habitat_sim needed, see the parity tests)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from habitat_extensions.embedded.datasets import _world
from habitat_extensions.embedded.habitat_sim_export import (
    HABITAT_SIM_SCENES_ROOT,
    export_house,
    file_to_world,
    habitat_sim_scenes_dir,
    navmesh_source_triangles,
    world_to_file,
    world_to_semantic_ply,
)
from habitat_extensions.embedded.worlds.house import generate_house
from habitat_extensions.embedded.worlds.mesh import house_mesh
from habitat_extensions.embedded.worlds.scene_files import write_scene

HAS_HABITAT_SIM = importlib.util.find_spec("habitat_sim") is not None


@pytest.fixture(scope="module")
def house():
    return generate_house(4, min_rooms=4, max_rooms=5)


def _read_ply(path: Path) -> tuple[dict[str, int], np.ndarray, np.ndarray]:
    data = path.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    counts = {
        ln.split()[1]: int(ln.split()[2]) for ln in head.decode().splitlines() if ln.startswith("element")
    }
    vdt = np.dtype([("p", "<f4", 3), ("c", "u1", 3), ("id", "<u2")])
    fdt = np.dtype([("n", "u1"), ("v", "<i4", 3), ("id", "<u2")])
    verts = np.frombuffer(body, vdt, counts["vertex"])
    faces = np.frombuffer(body[verts.nbytes :], fdt, counts["face"])
    return counts, verts, faces


def test_frames_round_trip() -> None:
    p = np.array([[1.0, 2.0, 3.0]])
    assert np.allclose(world_to_file(p), [[1.0, -3.0, 2.0]])  # z-up file: world up (y) is file z
    assert np.allclose(file_to_world(world_to_file(p)), p)
    # The semantic PLY is rotated twice by habitat-sim: file_to_world(file_to_world(ply)) is the world point.
    assert np.allclose(file_to_world(file_to_world(world_to_semantic_ply(p))), p)


def test_export_writes_the_mp3d_files(house, tmp_path: Path) -> None:
    import trimesh

    result = export_house(house, tmp_path, navmesh=False)
    scan = house.scene_id
    assert result.glb == tmp_path / scan / f"{scan}.glb" and result.navmesh is None
    mesh = house_mesh(house)
    # .glb: the render mesh in the z-up file frame.
    glb = trimesh.load(result.glb, force="mesh", process=False)
    assert np.allclose(file_to_world(np.asarray(glb.vertices)), mesh["positions"], atol=1e-5)
    # _semantic.ply: every face carries its instance id, vertices in the doubly rotated frame.
    counts, verts, faces = _read_ply(result.semantic_ply)
    assert counts == {"vertex": len(mesh["positions"]), "face": len(mesh["positions"]) // 3}
    assert np.array_equal(faces["id"], mesh["instance_ids"][::3])
    assert np.array_equal(verts["id"], mesh["instance_ids"])
    assert np.allclose(file_to_world(file_to_world(verts["p"])), mesh["positions"], atol=1e-5)
    # .house: one object per instance id, its category and box.
    lines = result.house.read_text().splitlines()
    assert lines[0] == "ASCII 1.1"
    cats = [ln.split() for ln in lines if ln.startswith("C ")]
    objs = {int(t[1]): t for t in (ln.split() for ln in lines if ln.startswith("O "))}
    assert sorted(objs) == list(range(max(o.object_id for o in house.objects) + 1))
    for obj in house.objects:
        t = objs[obj.object_id]
        assert int(cats[int(t[3])][4]) == obj.mpcat40_id
        centre = file_to_world(np.array([float(v) for v in t[4:7]]))
        assert np.allclose(centre, (np.array(obj.bbox_min) + np.array(obj.bbox_max)) / 2, atol=1e-5)
        radii = np.array([float(v) for v in t[13:16]])  # file-frame half sizes: x, z, y
        size = np.array(obj.bbox_max) - np.array(obj.bbox_min)
        assert np.allclose(radii * 2, size[[0, 2, 1]], atol=1e-5)


def test_navmesh_source_is_floor_and_obstacles_only(house) -> None:
    tris = navmesh_source_triangles(house).reshape(-1, 3, 3)
    normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    up = normals[:, 1] > 1e-9
    # The only upward faces are floors, one voxel (5 cm) below the floor; furniture tops face down.
    assert up.any() and np.allclose(tris[up][..., 1], house.floor_y - 0.05)
    assert tris[..., 1].max() <= max(o.bbox_max[1] for o in house.objects if o.category != "ceiling") + 1e-6
    # Obstacles taller than the agent are capped below its height (1.5 m - 2 voxels): recast then finds no
    # floor inside a wardrobe or a wall with the clearance to stand on (no navmesh island inside them).
    cap = house.floor_y + 1.5 - 2 * 0.05
    boxes, _, _ = house.box_array()
    above = boxes[boxes[:, 1] >= cap]
    assert (boxes[:, 4] > cap + 0.5).sum() > 10  # walls and tall furniture are there to be capped
    assert tris[..., 1].max() <= max([cap, *above[:, 4]]) + 1e-6


@pytest.mark.skipif(HAS_HABITAT_SIM, reason="habitat_sim is installed: the navmesh can be built")
def test_navmesh_needs_habitat_sim(house, tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="habitat_sim"):
        export_house(house, tmp_path, navmesh=True)


def test_generator_writes_the_habitat_sim_copy(house, tmp_path: Path) -> None:
    """The dataset generator's scene hook: embedded files plus the habitat-sim copy beside scene_datasets/."""
    scenes_dir = tmp_path / "scene_datasets" / "cm2_embedded"
    _world.write_scene_files(house, scenes_dir)
    copy = habitat_sim_scenes_dir(scenes_dir) / house.scene_id
    assert copy == tmp_path / HABITAT_SIM_SCENES_ROOT / "cm2_embedded" / house.scene_id
    names = sorted(p.name for p in copy.iterdir())
    expected = [f"{house.scene_id}{s}" for s in (".glb", ".house", "_semantic.ply")]
    if HAS_HABITAT_SIM:
        expected.append(f"{house.scene_id}.navmesh")
    assert names == sorted(expected)
    assert not _world.habitat_sim_files_missing(house.scene_id, scenes_dir)
    (copy / f"{house.scene_id}_semantic.ply").unlink()
    assert _world.habitat_sim_files_missing(house.scene_id, scenes_dir)


def test_the_cli_puts_navmeshes_beside_the_scenes_on_request(tmp_path: Path, monkeypatch, capsys) -> None:
    """``--navmesh-beside-scenes``: each house's navmesh is also copied beside its embedded scene, where the
    embedded simulator loads it (habitat-sim's navmesh stands in for recast here: the recorded test file)."""
    from habitat_extensions.embedded import habitat_sim_export as export
    from habitat_extensions.embedded.scenes import LoadedScene

    recorded = (Path(__file__).parent / "data" / "navmesh" / "house.navmesh").read_bytes()

    def fake_recast(house, out_path: Path, settings=None) -> Path:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        out_path.write_bytes(recorded)
        return out_path

    monkeypatch.setattr(export, "compute_navmesh", fake_recast)
    monkeypatch.setattr(export, "habitat_sim_available", lambda: True)
    house = generate_house(4, min_rooms=3, max_rooms=4)
    scenes_dir = tmp_path / "cm2_embedded"
    glb = write_scene(house, scenes_dir)
    assert export.main(["--scenes-dir", str(scenes_dir), "--out", str(tmp_path / "hs")]) == 0
    assert not glb.with_suffix(".navmesh").exists()  # not without the flag
    assert (
        export.main(
            ["--scenes-dir", str(scenes_dir), "--out", str(tmp_path / "hs"), "--navmesh-beside-scenes"]
        )
        == 0
    )
    assert glb.with_suffix(".navmesh").read_bytes() == recorded
    assert "1 navmeshes copied beside their scenes" in capsys.readouterr().out
    assert LoadedScene(glb, house, 0.1, 1.5).pathfinder.navmesh is not None


@pytest.mark.skipif(not HAS_HABITAT_SIM, reason="habitat_sim is not installed: no navmesh to build")
def test_a_floor_pocket_walled_in_by_furniture_is_no_navmesh_island(tmp_path: Path) -> None:
    """House 1 of a seed-7171 world walls in two pockets of floor (0.22 and 0.18 m^2) with furniture; recast
    made each an island. The navmesh keeps the one island of the embedded grid, and its area."""
    import habitat_sim

    from habitat_extensions.embedded.datasets.generate import GenerationParams
    from habitat_extensions.embedded.habitat_sim_export import compute_navmesh

    house = _world.make_house(GenerationParams(seed=7171), 1, "cm2e_s7171_0001")
    pathfinder = habitat_sim.PathFinder()
    pathfinder.load_nav_mesh(str(compute_navmesh(house, tmp_path / "house.navmesh")))
    assert pathfinder.num_islands == 1
    assert pathfinder.island_area(0) == pytest.approx(32.883, abs=0.01)
