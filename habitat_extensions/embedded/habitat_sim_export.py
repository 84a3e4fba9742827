"""Write an embedded house in the files habitat-sim loads for a Matterport3D scan, semantics included.

For a house ``<scan>`` the exporter writes, under ``<out>/<scan>/`` (VLN-CE's ``mp3d/<scan>/`` layout)::

    <scan>.glb            the render mesh (vertex colours per category, flat normals)
    <scan>.house          MP3D's ASCII 1.1 house file: one level, a region per room, one category line per
                          mpcat40 class used, one object per instance (its box as the OBB)
    <scan>_semantic.ply   binary PLY, per-face ``object_id`` = the instance id (the ``.house`` object index)
    <scan>.navmesh        habitat-sim's recast navmesh of the floor (only where habitat_sim is importable);
                          beside an embedded scene (``--navmesh-beside-scenes``) the embedded agent moves on it

habitat-sim treats an MP3D scan as z-up: it rotates the .glb, the semantic .ply and the .house coordinates by
the rotation that takes file -z to gravity, i.e. file (x, y, z) -> world (x, z, -y). The .glb and the .house
are therefore written in that frame, file = (X, -Z, Y) for the house's world point (X, Y, Z), and a loaded
scene has exactly the embedded world's coordinates (y up, the same x and z). habitat-sim 0.3.3 rotates the
semantic .ply twice (see :func:`world_to_semantic_ply`); it is written so that it lands on the render mesh.

The navmesh is recast's on a mesh built from the house's boxes by the embedded navigation grid's rule
(``navigation.NavGrid.from_house``): the floors' tops, and every obstacle box (reaching into the band between
floor + max_climb and floor + agent height) as a closed box whose top faces down, so recast never walks on
furniture, and nothing else (ceilings, rugs and door sills are left out). Boxes are capped two voxels below the
agent's height, so no floor inside one has the clearance to stand on, and recast drops walkable areas under
1 m^2 (pockets of floor walled in by furniture): the navmesh has one island, as the embedded grid keeps one
component. Without habitat_sim the navmesh is
not written (:func:`export_house` says so in its result); ``python -m habitat_extensions.embedded.habitat_sim_export``
adds it later.

Usage::

    python -m habitat_extensions.embedded.habitat_sim_export \\
        --scenes-dir data/scene_datasets/cm2_embedded --out data/scene_datasets_habitat_sim/cm2_embedded
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from habitat_extensions.conventions import MAX_CLIMB_M
from habitat_extensions.embedded.worlds.mesh import house_mesh
from habitat_extensions.embedded.worlds.model import House
from habitat_extensions.embedded.worlds.navigation import DEFAULT_AGENT_HEIGHT, DEFAULT_AGENT_RADIUS
from habitat_extensions.embedded.worlds.scene_files import load_house
from habitat_extensions.semantics import MPCAT40_ID, MPCAT40_NAMES
from habitat_extensions.utils import atomic_write_bytes, atomic_write_text

# The folder beside ``scene_datasets/`` that holds the habitat-sim copies: the episodes' scene ids
# (``cm2_embedded/<scan>/<scan>.glb``) stay valid with ``habitat.dataset.scenes_dir`` pointing at it.
HABITAT_SIM_SCENES_ROOT = "scene_datasets_habitat_sim"
HOUSE_HEADER = "ASCII 1.1"

# Recast voxels of 0.5 cm with contours simplified to half a voxel: the navmesh border then lies within a few mm
# of the embedded geometry's, round corners included (the agent radius is 20 voxels). 1 cm voxels put corners
# up to 1.5 cm off (blocked moves within 1 cm of the embedded ones: 0.5 cm 94.7 %, 1 cm 92.6 %); 5 cm voxels
# gave 5 % less navigable area and 3 cm differences when sliding along walls. 5 cm voxel height: the floor is
# flat. A house's navmesh builds in ~1.4 s (0.5 s at 1 cm) and takes ~240 KB.
NAVMESH_CELL_SIZE = 0.005
NAVMESH_CELL_HEIGHT = 0.05
NAVMESH_EDGE_MAX_ERROR = 0.5
# Recast drops every connected walkable area smaller than region_min_size^2 voxels: pockets of floor walled in
# by furniture (0.04-0.22 m^2 seen) would otherwise be islands that the embedded grid, which keeps one
# component, does not have. Every house's reachable floor is tens of m^2.
NAVMESH_MIN_ISLAND_M2 = 1.0

# MP3D region label codes (habitat-sim's Mp3dSemanticScene kRegionCategoryMap) for the embedded room types.
REGION_CODES = {
    "bathroom": "a", "bedroom": "b", "closet": "c", "dining room": "d", "family room": "f", "hallway": "h",
    "kitchen": "k", "laundry room": "j", "living room": "l", "office": "o", "toilet": "t",
}  # fmt: skip
_NON_OBSTACLE = frozenset({MPCAT40_ID["floor"], MPCAT40_ID["ceiling"]})


def world_to_file(points: np.ndarray) -> np.ndarray:
    """World (X, Y, Z) (..., 3) -> the z-up file frame (X, -Z, Y) that habitat-sim rotates back."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


def world_to_semantic_ply(points: np.ndarray) -> np.ndarray:
    """World (X, Y, Z) -> the semantic PLY's frame (X, -Y, -Z): habitat-sim 0.3.3 rotates a semantic .ply
    twice, once as any semantic PLY (-z gravity, ``GenericSemanticMeshData``) and once more by the stage's
    semantic frame (z-up for a .glb stage), so the file holds the world point rotated back twice."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[..., 0], -p[..., 1], -p[..., 2]], axis=-1)


def file_to_world(points: np.ndarray) -> np.ndarray:
    """Inverse of :func:`world_to_file`: file (x, y, z) -> world (x, z, -y), habitat-sim's MP3D rotation."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1)


# ------------------------------------------------------------------------------------------------ meshes


def _glb_bytes(positions: np.ndarray, colors: Optional[np.ndarray] = None) -> bytes:
    """A one-mesh .glb of non-indexed triangles (world coordinates; written in the file frame)."""
    import trimesh

    verts = world_to_file(positions).astype(np.float32)
    kwargs: dict[str, Any] = {}
    if colors is not None:
        rgba = np.concatenate([colors, np.ones((len(colors), 1), np.float32)], axis=1)
        kwargs["vertex_colors"] = (np.clip(rgba, 0.0, 1.0) * 255).round().astype(np.uint8)
    mesh = trimesh.Trimesh(
        vertices=verts, faces=np.arange(len(verts), dtype=np.int64).reshape(-1, 3), process=False, **kwargs
    )
    scene = trimesh.Scene()
    scene.add_geometry(mesh, geom_name="house", node_name="house")
    return scene.export(file_type="glb")


def semantic_ply_bytes(mesh: dict[str, np.ndarray]) -> bytes:
    """Binary little-endian PLY of the house mesh (:func:`world_to_semantic_ply`): vertices with colours and the instance id
    (``object_id``), faces with the same ``object_id``.

    The ids are unsigned: Magnum's PLY importer (habitat-sim's) takes only an unsigned ``object_id`` as the
    mesh's object ids; a signed one is ignored and habitat-sim then numbers the vertex colours instead. Every
    face has its own three vertices, so the per-vertex ids are exactly the per-face ones.
    """
    verts = world_to_semantic_ply(mesh["positions"]).astype("<f4")
    colors = (np.clip(mesh["colors"], 0.0, 1.0) * 255).round().astype(np.uint8)
    ids = np.asarray(mesh["instance_ids"]).astype("<u2")
    n_v = len(verts)
    n_f = n_v // 3
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {n_v}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty ushort object_id\n"
        f"element face {n_f}\nproperty list uchar int vertex_indices\nproperty ushort object_id\nend_header\n"
    ).encode("ascii")
    vrec = np.empty(n_v, dtype=np.dtype([("p", "<f4", 3), ("c", "u1", 3), ("id", "<u2")]))
    vrec["p"], vrec["c"], vrec["id"] = verts, colors, ids
    frec = np.empty(n_f, dtype=np.dtype([("n", "u1"), ("v", "<i4", 3), ("id", "<u2")]))
    frec["n"] = 3
    frec["v"] = np.arange(n_v, dtype=np.int32).reshape(-1, 3)
    frec["id"] = ids.reshape(-1, 3)[:, 0]
    return header + vrec.tobytes() + frec.tobytes()


# Unit box corners and its 12 triangles, counter-clockwise seen from outside.
_BOX_CORNERS = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], dtype=np.float64
)
_BOX_SIDES_AND_BOTTOM = np.array(
    [
        [0, 3, 2],
        [0, 2, 1],
        [4, 5, 6],
        [4, 6, 7],
        [0, 4, 7],
        [0, 7, 3],
        [1, 2, 6],
        [1, 6, 5],
        [0, 1, 5],
        [0, 5, 4],
    ]
)


def _box_triangles(lo: Sequence[float], hi: Sequence[float], top: str) -> np.ndarray:
    """(T*3, 3) triangle corners of a box; ``top`` is 'up', 'down' (facing into the box) or 'none'."""
    lo_a, size = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64) - np.asarray(lo)
    corners = lo_a + _BOX_CORNERS * size
    tris = [_BOX_SIDES_AND_BOTTOM]
    if top == "up":
        tris.append(np.array([[3, 7, 6], [3, 6, 2]]))
    elif top == "down":
        tris.append(np.array([[3, 2, 6], [3, 6, 7]]))
    return corners[np.concatenate(tris).reshape(-1)]


def navmesh_source_triangles(
    house: House,
    agent_height: float = DEFAULT_AGENT_HEIGHT,
    max_climb: float = MAX_CLIMB_M,
    cell_height: float = NAVMESH_CELL_HEIGHT,
) -> np.ndarray:
    """(T*3, 3) world triangles recast builds the navmesh from (see the module docstring)."""
    boxes, _, cats = house.box_array()
    fy = house.floor_y
    island_free_top = fy + agent_height - 2 * cell_height
    out = []
    for (x0, y0, z0, x1, y1, z1), cat in zip(boxes, cats):
        if cat == MPCAT40_ID["floor"]:
            # Recast puts a walkable surface on top of the voxel its triangle falls in: one cell height
            # lower, the navmesh lies on the floor itself (habitat-sim agents then stand at floor_y).
            y = y1 - cell_height
            q = np.array([[x0, y, z0], [x0, y, z1], [x1, y, z1], [x1, y, z0]])
            out.append(q[[0, 1, 2, 0, 2, 3]])
        elif cat not in _NON_OBSTACLE and y1 > fy + max_climb and y0 < fy + agent_height:
            # A box taller than the agent would leave the floor inside it with the agent's clearance: recast
            # would make an island there, and habitat-sim's try_step refuses any target nearest to an island
            # (the agent freezes beside wardrobes and thick walls). Capped, its inside is too low to stand in.
            top_y = y1 if y0 >= island_free_top else min(y1, island_free_top)
            out.append(_box_triangles((x0, y0, z0), (x1, top_y, z1), top="down"))
    return np.concatenate(out).astype(np.float32)


# ------------------------------------------------------------------------------------------- house file


def _fmt(values: Sequence[float]) -> str:
    return " ".join(f"{float(v):.6f}" for v in values)


def _box_file_frame(lo: Sequence[float], hi: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    corners = world_to_file(np.array([lo, hi], dtype=np.float64))
    return corners.min(axis=0), corners.max(axis=0)


def house_file_text(house: House) -> str:
    """MP3D's ``.house`` (ASCII 1.1) for the house: what habitat-sim's ``semantic_scene`` is read from.

    Object ``i`` is the instance with id ``i`` (the semantic mesh's ``object_id``); ids without an instance
    (0, gaps) get a placeholder object with no category. Each object's OBB is its bounding box, axes the
    file frame's x and y (world x and -z), radii its half sizes.
    """
    lo, hi = house.bounds()
    flo, fhi = _box_file_frame(lo, hi)
    used = sorted({o.mpcat40_id for o in house.objects})
    cat_index = {m: i for i, m in enumerate(used)}
    room_index = {r.name: i for i, r in enumerate(house.rooms)}
    by_id = {o.object_id: o for o in house.objects}
    n_objects = max(by_id) + 1
    lines = [
        HOUSE_HEADER,
        f"H {house.scene_id} cm2_embedded 0 0 0 0 0 {n_objects} {len(used)} {len(house.rooms)} 0 1  0 0 0 0 0  "
        f"{_fmt(flo)} {_fmt(fhi)}  0 0 0 0 0",
        f"L 0 {len(house.rooms)} -  {_fmt((flo + fhi) / 2)}  {_fmt(flo)} {_fmt(fhi)}  0 0 0 0 0",
    ]
    for i, room in enumerate(house.rooms):
        rlo, rhi = _box_file_frame(
            (room.min_xz[0], house.floor_y, room.min_xz[1]),
            (room.max_xz[0], house.floor_y + house.wall_height, room.max_xz[1]),
        )
        code = REGION_CODES.get(room.room_type, "z")
        lines.append(
            f"R {i} 0 0 0 {code}  {_fmt((rlo + rhi) / 2)}  {_fmt(rlo)} {_fmt(rhi)}  {house.wall_height:.6f}  0 0 0 0"
        )
    for m in used:
        name = MPCAT40_NAMES[m]
        lines.append(f"C {cat_index[m]} {m} {name.replace(' ', '#')} {m} {name} 0 0 0 0 0")
    for i in range(n_objects):
        obj = by_id.get(i)
        if obj is None:
            lines.append(f"O {i} -1 -1  0 0 0  1 0 0  0 1 0  0 0 0  0 0 0 0 0 0 0 0")
            continue
        olo, ohi = _box_file_frame(obj.bbox_min, obj.bbox_max)
        centre, radii = (olo + ohi) / 2, (ohi - olo) / 2
        region = room_index.get(obj.room, -1)
        lines.append(
            f"O {i} {region} {cat_index[obj.mpcat40_id]}  {_fmt(centre)}  1 0 0  0 1 0  {_fmt(radii)}  "
            "0 0 0 0 0 0 0 0"
        )
    return "\n".join(lines) + "\n"


# -------------------------------------------------------------------------------------------- navmesh


def habitat_sim_available() -> bool:
    return importlib.util.find_spec("habitat_sim") is not None


def navmesh_settings(
    agent_radius: float = DEFAULT_AGENT_RADIUS,
    agent_height: float = DEFAULT_AGENT_HEIGHT,
    max_climb: float = MAX_CLIMB_M,
) -> Any:
    """habitat-sim ``NavMeshSettings``: habitat-lab's agent (radius, height, max climb) on 0.5 cm voxels, walkable
    areas under :data:`NAVMESH_MIN_ISLAND_M2` dropped (one island)."""
    import habitat_sim

    settings = habitat_sim.NavMeshSettings()
    settings.set_defaults()
    settings.agent_radius = float(agent_radius)
    settings.agent_height = float(agent_height)
    settings.agent_max_climb = float(max_climb)
    settings.cell_size = NAVMESH_CELL_SIZE
    settings.cell_height = NAVMESH_CELL_HEIGHT
    settings.edge_max_error = NAVMESH_EDGE_MAX_ERROR
    settings.region_min_size = math.ceil(math.sqrt(NAVMESH_MIN_ISLAND_M2) / NAVMESH_CELL_SIZE)
    settings.include_static_objects = False
    return settings


def compute_navmesh(house: House, out_path: Path, settings: Any = None) -> Path:
    """Build the floor navmesh with habitat-sim's recast and save it to ``out_path`` (needs habitat_sim)."""
    import habitat_sim

    settings = settings if settings is not None else navmesh_settings()
    with tempfile.TemporaryDirectory(prefix="cm2_navsrc_") as tmp:
        src = Path(tmp) / "navmesh_source.glb"
        tris = navmesh_source_triangles(
            house, settings.agent_height, settings.agent_max_climb, settings.cell_height
        )
        src.write_bytes(_glb_bytes(tris))
        backend = habitat_sim.SimulatorConfiguration()
        backend.scene_id = str(src)
        backend.gpu_device_id = -1
        backend.enable_physics = False
        backend.create_renderer = False
        agent = habitat_sim.agent.AgentConfiguration()
        agent.sensor_specifications = []
        sim = habitat_sim.Simulator(habitat_sim.Configuration(backend, [agent]))
        try:
            if not sim.recompute_navmesh(sim.pathfinder, settings):
                raise RuntimeError(f"habitat-sim could not build a navmesh for {house.scene_id}")
            out_path.parent.mkdir(parents=True, exist_ok=True)
            tmp_nav = Path(tmp) / "house.navmesh"
            sim.pathfinder.save_nav_mesh(str(tmp_nav))
            atomic_write_bytes(out_path, tmp_nav.read_bytes())
        finally:
            sim.close()
    return out_path


# --------------------------------------------------------------------------------------------- export


@dataclass
class ExportResult:
    """The files written for one house; ``navmesh`` is None when habitat_sim was not importable."""

    glb: Path
    house: Path
    semantic_ply: Path
    navmesh: Optional[Path]


def export_house(house: House, out_dir: str | Path, navmesh: Optional[bool] = None) -> ExportResult:
    """Write ``<out_dir>/<scan>/<scan>{.glb,.house,_semantic.ply,.navmesh}`` (atomic writes).

    ``navmesh``: True requires habitat_sim, False skips it, None (default) writes it when habitat_sim is
    importable.
    """
    if navmesh is None:
        navmesh = habitat_sim_available()
    elif navmesh and not habitat_sim_available():
        raise RuntimeError(
            "export_house(navmesh=True): the navmesh is recast's from habitat_sim, not installed"
        )
    scan = house.scene_id
    folder = Path(out_dir) / scan
    mesh = house_mesh(house)
    glb = atomic_write_bytes(folder / f"{scan}.glb", _glb_bytes(mesh["positions"], mesh["colors"]))
    house_path = atomic_write_text(folder / f"{scan}.house", house_file_text(house))
    ply = atomic_write_bytes(folder / f"{scan}_semantic.ply", semantic_ply_bytes(mesh))
    nav = compute_navmesh(house, folder / f"{scan}.navmesh") if navmesh else None
    return ExportResult(glb, house_path, ply, nav)


def habitat_sim_scenes_dir(scenes_dir: str | Path) -> Path:
    """``<root>/scene_datasets/cm2_embedded`` -> ``<root>/scene_datasets_habitat_sim/cm2_embedded``."""
    p = Path(scenes_dir)
    return p.parent.parent / HABITAT_SIM_SCENES_ROOT / p.name


def export_scenes(
    scenes_dir: str | Path, out_dir: str | Path, navmesh: Optional[bool] = None
) -> list[ExportResult]:
    """Export every house (``<scenes_dir>/<scan>/<scan>.json``) of an embedded scenes folder."""
    jsons = sorted(Path(scenes_dir).glob("*/*.json"))
    if not jsons:
        raise FileNotFoundError(f"no embedded houses (<scan>/<scan>.json) under {scenes_dir}")
    return [export_house(load_house(j), out_dir, navmesh=navmesh) for j in jsons if j.stem == j.parent.name]


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes-dir", required=True, help="the embedded scenes (scene_datasets/cm2_embedded)")
    ap.add_argument("--out", default=None, help="default: scene_datasets_habitat_sim/<name> beside it")
    ap.add_argument(
        "--no-navmesh", action="store_true", help="skip the navmesh (written when habitat_sim is importable)"
    )
    ap.add_argument(
        "--navmesh-beside-scenes",
        action="store_true",
        help="also copy each navmesh beside its embedded scene, where the embedded simulator then moves the "
        "agent on it as habitat-sim does (reference paths recorded on the grid may then replay a little off)",
    )
    args = ap.parse_args(argv)
    out = Path(args.out) if args.out else habitat_sim_scenes_dir(args.scenes_dir)
    results = export_scenes(args.scenes_dir, out, navmesh=False if args.no_navmesh else None)
    with_nav = sum(r.navmesh is not None for r in results)
    print(f"habitat-sim export: {len(results)} houses under {out} ({with_nav} with a navmesh)")
    if args.navmesh_beside_scenes:
        for r in results:
            if r.navmesh is not None:
                atomic_write_bytes(
                    Path(args.scenes_dir) / r.navmesh.parent.name / r.navmesh.name, r.navmesh.read_bytes()
                )
        print(f"  {with_nav} navmeshes copied beside their scenes under {args.scenes_dir}")
    if with_nav < len(results):
        print(
            "  no navmesh: habitat_sim is not importable (install it and rerun to add them)", file=sys.stderr
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

__all__ = [
    "HABITAT_SIM_SCENES_ROOT",
    "ExportResult",
    "compute_navmesh",
    "export_house",
    "export_scenes",
    "file_to_world",
    "habitat_sim_scenes_dir",
    "house_file_text",
    "navmesh_source_triangles",
    "semantic_ply_bytes",
    "world_to_file",
    "world_to_semantic_ply",
]
