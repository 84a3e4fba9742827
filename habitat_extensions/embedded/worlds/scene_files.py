"""Scene files: a house written as ``{scene_id}.glb`` + ``{scene_id}.json`` (atomically), and loaded back."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from habitat_extensions.embedded.worlds.mesh import house_mesh
from habitat_extensions.embedded.worlds.model import House
from habitat_extensions.utils import atomic_write_bytes


def write_scene(house: House, scenes_dir: str | Path) -> Path:
    """Write ``{scenes_dir}/{scene_id}/{scene_id}.glb`` and ``.json`` atomically; returns the .glb path.

    The glb is one triangle mesh with vertex colours per category; per-face instance and mpcat40 ids are kept
    as custom vertex attributes ``_INSTANCE_ID`` / ``_MPCAT40_ID`` (three identical corners per face) and the
    instance table in the scene's ``extras``.
    """
    import trimesh

    out_dir = Path(scenes_dir) / house.scene_id
    m = house_mesh(house)
    n_faces = len(m["positions"]) // 3
    mesh = trimesh.Trimesh(
        vertices=m["positions"],
        faces=np.arange(n_faces * 3, dtype=np.int64).reshape(-1, 3),
        vertex_colors=(
            np.concatenate([m["colors"], np.ones((len(m["colors"]), 1), np.float32)], 1) * 255
        ).astype(np.uint8),
        process=False,
    )
    mesh.vertex_attributes["_INSTANCE_ID"] = m["instance_ids"].astype(np.float32)
    mesh.vertex_attributes["_MPCAT40_ID"] = m["category_ids"].astype(np.float32)
    scene = trimesh.Scene()
    scene.add_geometry(mesh, geom_name="house", node_name="house")
    scene.metadata["cm2_instances"] = {
        str(o.object_id): {"name": o.name, "category": o.category, "mpcat40_id": o.mpcat40_id}
        for o in house.objects
    }
    glb = scene.export(file_type="glb")
    glb_path = out_dir / f"{house.scene_id}.glb"
    atomic_write_bytes(out_dir / f"{house.scene_id}.json", json.dumps(house.to_json(), indent=1).encode())
    atomic_write_bytes(glb_path, glb)
    return glb_path


def load_house(path: str | Path) -> House:
    """Load the House described by the .json beside a scene .glb (either path may be given)."""
    p = Path(path)
    json_path = p.with_suffix(".json") if p.suffix.lower() in (".glb", ".gltf", ".ply", ".obj") else p
    if not json_path.is_file():
        raise FileNotFoundError(
            f"scene description {json_path} not found (expected beside the scene file {p})"
        )
    try:
        with open(json_path, encoding="utf-8") as f:
            data = json.load(f)
        return House.from_json(data)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"malformed scene description {json_path}: {type(e).__name__}: {e}") from e
