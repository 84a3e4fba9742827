"""The same house and poses on habitat-sim (``Sim-v0``, the exported MP3D-style files) and on CM2Embedded-v0.

One habitat-lab config drives both simulators (only ``habitat.simulator.type`` and the scene differ), so the
sensors, their tilted orientation, the actions and the agent come from the same yaml. Both live in this one
process, beside each other (habitat-sim's renderer is created first, the embedded one after).
"""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest

habitat_sim = pytest.importorskip("habitat_sim", reason="habitat_sim is not installed: no parity to check")

from conftest import make_habitat_config  # noqa: E402

from habitat_extensions.conventions import Action, quaternion_coeffs_from_yaw  # noqa: E402
from habitat_extensions.embedded.habitat_sim_export import export_house  # noqa: E402
from habitat_extensions.embedded.worlds.house import generate_house  # noqa: E402
from habitat_extensions.embedded.worlds.mesh import instance_color  # noqa: E402
from habitat_extensions.embedded.worlds.scene_files import write_scene  # noqa: E402
from habitat_extensions.semantics import mpcat40_to_cm2  # noqa: E402
from habitat_extensions.task.gt_maps import build_from_habitat_sim  # noqa: E402
from habitat_extensions.task.mapping import HeightBands  # noqa: E402

SIZE = 96
# The depth camera is tilted down, turned a little and rolled (RGB and semantics stay level): catches any
# Euler order other than habitat-sim's Rz * Ry * Rx. habitat-lab names a depth sensor "depth" whatever its key,
# so one depth camera serves both checks.
TILT = (-0.5, 0.3, 0.2)
N_POSES = 6
SEED = 5


def _config(scene: str, sim_type: str) -> object:
    s = "habitat.simulator.agents.main_agent.sim_sensors"
    extra = (
        f"habitat.simulator.type={sim_type}",
        "habitat.simulator.habitat_sim_v0.gpu_device_id=-1",
        "habitat.simulator.default_agent_navmesh=False",  # the exported .navmesh, as config/mp3d/ does
        f"{s}.depth_sensor.orientation=[{TILT[0]},{TILT[1]},{TILT[2]}]",
    )
    return make_habitat_config(scene, size=SIZE, semantic=True, extra=extra)


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """(house, habitat-sim Sim-v0, CM2Embedded-v0, CM2Embedded-v0 on habitat-sim's navmesh) on the same house;
    closed at the end."""
    from habitat.sims import make_sim

    import habitat_extensions.embedded.simulator  # noqa: F401  (registers CM2Embedded-v0)

    root = tmp_path_factory.mktemp("parity")
    house = generate_house(SEED, min_rooms=5, max_rooms=7)
    embedded_glb = write_scene(house, root / "embedded")
    exported = export_house(house, root / "habitat_sim")
    assert exported.navmesh is not None
    hsim = make_sim("Sim-v0", config=_config(str(exported.glb), "Sim-v0").habitat.simulator)
    emb = make_sim("CM2Embedded-v0", config=_config(str(embedded_glb), "CM2Embedded-v0").habitat.simulator)
    # The same embedded scene with habitat-sim's navmesh beside it: the embedded agent then moves on it.
    on_navmesh = root / "embedded_on_navmesh" / embedded_glb.parent.name
    shutil.copytree(embedded_glb.parent, on_navmesh)
    shutil.copy(exported.navmesh, (on_navmesh / embedded_glb.name).with_suffix(".navmesh"))
    emb_nav = make_sim(
        "CM2Embedded-v0",
        config=_config(str(on_navmesh / embedded_glb.name), "CM2Embedded-v0").habitat.simulator,
    )
    yield house, hsim, emb, emb_nav
    emb_nav.close()
    emb.close()
    hsim.close()


def _poses(emb, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    emb.pathfinder.seed(seed)
    out = []
    for _ in range(n):
        p = np.asarray(emb.pathfinder.get_random_navigable_point(), dtype=np.float64)
        out.append((p, quaternion_coeffs_from_yaw(float(rng.uniform(-math.pi, math.pi)))))
    return out


def _mpcat40(sim, ids: np.ndarray) -> np.ndarray:
    objects = sim.semantic_annotations().objects
    table = np.zeros(max(int(ids.max()) + 1, len(objects)), dtype=np.int64)
    for i, obj in enumerate(objects):
        if obj is not None and obj.category is not None:
            table[i] = max(int(obj.category.index()), 0)
    return table[ids]


def _explained_by(rgb: np.ndarray, labels: np.ndarray) -> float:
    """R^2 of the RGB pixels given a label image (1: every label region is one flat colour)."""
    x = rgb[..., :3].reshape(-1, 3).astype(np.float64)
    lab = labels.reshape(-1)
    total = float(((x - x.mean(axis=0)) ** 2).sum())
    within = sum(float(((x[lab == k] - x[lab == k].mean(axis=0)) ** 2).sum()) for k in np.unique(lab))
    return 1.0 - within / total if total > 0 else 1.0


def _observations(sim, position: np.ndarray, rotation: np.ndarray) -> dict:
    import quaternion as npq

    x, y, z, w = rotation
    return sim.get_observations_at(position, npq.quaternion(w, x, y, z), keep_agent_at_new_pose=True)


def test_cameras_agree_pixel_by_pixel(pair) -> None:
    """Depth (the tilted camera) within 2 cm on >= 99 % of pixels, 27-class semantics (level) equal on >= 98 %,
    RGB the same scene (each visible instance's mean colour correlates across the two renderers)."""
    house, hsim, emb, _ = pair
    depth_ok, sem_eq, explained, means_h, means_e = [], [], [], [], []
    for position, rotation in _poses(emb, N_POSES, seed=1):
        h, e = _observations(hsim, position, rotation), _observations(emb, position, rotation)
        dh, de = h["depth"][..., 0] * 10.0, e["depth"][..., 0] * 10.0  # the stock [0, 10] m normalisation
        depth_ok.append(float((np.abs(dh - de) < 0.02).mean()))
        sh, se = h["semantic"][..., 0].astype(np.int64), e["semantic"][..., 0].astype(np.int64)
        sem_eq.append(float((mpcat40_to_cm2(_mpcat40(hsim, sh)) == mpcat40_to_cm2(_mpcat40(emb, se))).mean()))
        if len(np.unique(se)) >= 2:
            explained.append(_explained_by(h["rgb"], se))
        for obj_id in np.unique(se):
            mask = se == obj_id
            if mask.sum() >= 20:
                obj = house.object_by_id(int(obj_id))
                means_h.append(h["rgb"][..., :3][mask].mean(axis=0))
                means_e.append(instance_color(obj.mpcat40_id, obj.object_id))
    means_h, means_e = np.array(means_h), np.array(means_e)
    channel_corr = [float(np.corrcoef(means_h[:, c], means_e[:, c])[0, 1]) for c in range(3)]
    print(f"parity: tilted depth {min(depth_ok):.4f} sem27 {min(sem_eq):.4f} (worst of {N_POSES} poses); rgb "
          f"variance explained by the instances {min(explained):.3f}, instance colour corr {channel_corr}")  # fmt: skip
    assert min(depth_ok) >= 0.99  # the tilted camera: the same Euler order (Rz * Ry * Rx) on both sides
    assert min(sem_eq) >= 0.98
    # RGB: habitat-sim draws each instance's vertex colour flat (with a warm tint), the embedded renderer lit and
    # textured. The same scene: habitat-sim's image is piecewise constant on the embedded renderer's instances,
    # and those regions show the house's material colours (per-channel correlation across instances).
    assert explained and min(explained) >= 0.9
    assert min(channel_corr) >= 0.7


def _walk(hsim, emb, position, rotation, actions, same_collisions: bool = False) -> tuple[np.ndarray, int]:
    """Position difference (m) after each of the actions from the same pose, and the embedded collisions
    (with ``same_collisions``, asserted equal to habitat-sim's step by step)."""
    for sim in (hsim, emb):
        _observations(sim, position, rotation)
    errors, collisions = [], 0
    for action in actions:
        hsim.step(int(action))
        emb.step(int(action))
        ph = np.asarray(hsim.get_agent_state().position, dtype=np.float64)
        pe = np.asarray(emb.get_agent_state().position, dtype=np.float64)
        errors.append(float(np.linalg.norm(ph - pe)))
        collisions += int(emb.previous_step_collided)
        if same_collisions:
            assert emb.previous_step_collided == hsim.previous_step_collided, len(errors)
    return np.asarray(errors), collisions


def test_random_walks_move_the_agent_the_same(pair) -> None:
    """12 walks of 200 random actions (forward, left, right) from random poses, sliding along walls and around
    furniture often. Steps agree within 1 cm except where recast's navmesh is not the exact geometry: a
    corner's polygon cuts up to ~2 cm inside the round footprint, or Detour refuses a slide and leaves the
    agent on a polygon vertex while the embedded agent slides on (the walks then part for good).
    Measured: 91.8 % of the steps within 1 cm, the median walk's worst difference 2.3 cm, 4 walks within
    1 cm throughout (square footprints with a face slide before, same navmesh: 65.5 %, 48 cm, 3 walks).
    With the navmesh beside the embedded scene every step agrees (the next test)."""
    _, hsim, emb, _ = pair
    rng = np.random.default_rng(7)
    worst, steps_within, collisions = [], [], 0
    for position, rotation in _poses(emb, 12, seed=3):
        actions = rng.choice([Action.MOVE_FORWARD] * 3 + [Action.TURN_LEFT, Action.TURN_RIGHT], size=200)
        errors, hits = _walk(hsim, emb, position, rotation, actions)
        worst.append(float(errors.max()))
        steps_within.append(float((errors <= 0.01).mean()))
        collisions += hits
    print(f"parity: random walks, steps within 1 cm {np.mean(steps_within):.3f}, median worst "
          f"{np.median(worst) * 100:.1f} cm, within 1 cm throughout {sum(w <= 0.01 for w in worst)}/12 "
          f"({collisions} collisions)")  # fmt: skip
    assert collisions >= 12 * 40  # they slid along walls many times
    assert np.mean(steps_within) >= 0.88
    assert np.median(worst) <= 0.03


def test_on_habitat_sims_navmesh_every_step_of_every_walk_is_the_same(pair) -> None:
    """The same 12 walks of 200 random actions with habitat-sim's navmesh beside the embedded scene: the
    embedded agent moves on it by habitat-sim's own tryStep (ported, :mod:`...worlds.navmesh`), so every step
    of every walk agrees within 1 cm (measured: within float32 rounding, 1e-6 m) and so does every collision."""
    _, hsim, emb, emb_nav = pair
    rng = np.random.default_rng(7)
    worst, collisions = [], 0
    for position, rotation in _poses(emb, 12, seed=3):
        actions = rng.choice([Action.MOVE_FORWARD] * 3 + [Action.TURN_LEFT, Action.TURN_RIGHT], size=200)
        errors, hits = _walk(hsim, emb_nav, position, rotation, actions, same_collisions=True)
        worst.append(float(errors.max()))
        collisions += hits
    print(f"parity: walks on habitat-sim's navmesh, worst step difference {max(worst) * 1000:.4f} mm "
          f"({collisions} collisions)")  # fmt: skip
    assert collisions >= 12 * 40
    assert max(worst) <= 0.01


def test_on_habitat_sims_navmesh_blocked_moves_end_where_habitat_sim_ends_them(pair) -> None:
    """try_step and try_step_no_sliding of one forward step (any heading) from points near obstacles, on
    habitat-sim's navmesh: the port answers as habitat-sim does (measured: bit for bit)."""
    _, hsim, emb, emb_nav = pair
    rng = np.random.default_rng(0)
    emb.pathfinder.seed(1)
    errors = {"slide": [], "no slide": []}
    while len(errors["slide"]) < 300:
        p = np.asarray(emb.pathfinder.get_random_navigable_point(), dtype=np.float64)
        if emb.pathfinder.distance_to_closest_obstacle(p, 0.5) > 0.3:
            continue
        p = np.asarray(hsim.pathfinder.snap_point(p.astype(np.float32)), dtype=np.float64)
        heading = rng.uniform(-math.pi, math.pi)
        target = (p + 0.25 * np.array([math.cos(heading), 0.0, math.sin(heading)])).astype(np.float32)
        p32 = p.astype(np.float32)
        for key, ours, theirs in (
            ("slide", emb_nav.pathfinder.try_step, hsim.pathfinder.try_step),
            ("no slide", emb_nav.pathfinder.try_step_no_sliding, hsim.pathfinder.try_step_no_sliding),
        ):
            q = np.asarray(ours(p32, target), dtype=np.float64)
            errors[key].append(float(np.linalg.norm(q - np.asarray(theirs(p32, target), dtype=np.float64))))
    worst = {k: max(v) for k, v in errors.items()}
    print(f"parity: blocked moves on habitat-sim's navmesh, worst difference {worst}")
    assert max(worst.values()) <= 1e-4


def test_blocked_moves_end_where_detour_ends_them(pair) -> None:
    """try_step of one forward step (0.25 m, any heading) from points near obstacles, where either simulator
    is blocked: the embedded slide ends at the reachable free point nearest the target, as Detour's
    moveAlongSurface does. Measured: 94.0 % within 1 cm, 99.3 % within 5 cm (the square footprints and face
    slide before, same navmesh: 83.0 % and 90.2 %)."""
    _, hsim, emb, _ = pair
    rng = np.random.default_rng(0)
    emb.pathfinder.seed(1)
    errors = []
    while len(errors) < 400:
        p = np.asarray(emb.pathfinder.get_random_navigable_point(), dtype=np.float64)
        if emb.pathfinder.distance_to_closest_obstacle(p, 0.5) > 0.3:
            continue
        heading = rng.uniform(-math.pi, math.pi)
        target = p + 0.25 * np.array([math.cos(heading), 0.0, math.sin(heading)])
        qe = np.asarray(emb.pathfinder.try_step(p, target), dtype=np.float64)
        qh = np.asarray(
            hsim.pathfinder.try_step(p.astype(np.float32), target.astype(np.float32)), dtype=np.float64
        )
        if max(np.linalg.norm(qe - target), np.linalg.norm(qh - target)) < 1e-3:
            continue  # a free move
        errors.append(float(np.linalg.norm((qe - qh)[[0, 2]])))
    errors = np.asarray(errors)
    print(
        f"parity: blocked moves within 1 cm {np.mean(errors <= 0.01):.3f}, within 5 cm {np.mean(errors <= 0.05):.3f}"
    )
    assert np.mean(errors <= 0.01) >= 0.92
    assert np.mean(errors <= 0.05) >= 0.98


def test_forward_into_a_furnished_corner_is_the_same(pair) -> None:
    """30 steps from the largest room's centre into a furnished corner: the agent meets a box's corner nearly
    head-on, goes round it (recast's eroded footprint is round there, not square) and slides on."""
    house, hsim, emb, _ = pair
    room = max(house.rooms, key=lambda r: r.area)
    cx, cz = (room.min_xz[0] + room.max_xz[0]) / 2, (room.min_xz[1] + room.max_xz[1]) / 2
    start = np.asarray(emb.pathfinder.snap_point([cx, house.floor_y, cz]), dtype=np.float64)
    yaw = quaternion_coeffs_from_yaw(math.radians(35))
    errors, collisions = _walk(hsim, emb, start, yaw, [Action.MOVE_FORWARD] * 30)
    print(
        f"parity: into a corner, worst position difference {errors.max() * 100:.2f} cm ({collisions} collisions)"
    )
    assert collisions >= 10
    assert errors.max() <= 0.01


def test_navmesh_has_no_floor_inside_obstacles(pair) -> None:
    """No navmesh inside a box taller than the agent (capped in the navmesh source), and no island beyond the
    main one worth a step (the embedded grid keeps one component). Uncapped, every wardrobe and thick wall held
    an island, and habitat-sim's try_step refuses any target whose nearest polygon is on another island."""
    house, hsim, emb, _ = pair
    pf = hsim.pathfinder
    # Footprints wide enough to hold a floor island.
    inside = [b for b in emb.pathfinder.grid.boxes if b[2] - b[0] > 0.3 and b[3] - b[1] > 0.3]
    assert inside
    for x0, z0, x1, z1 in inside:
        centre = np.array([(x0 + x1) / 2, house.floor_y, (z0 + z1) / 2], dtype=np.float32)
        assert not pf.is_navigable(centre), (x0, z0, x1, z1)
    areas = sorted(pf.island_area(i) for i in range(pf.num_islands))
    print(f"parity: navmesh islands {pf.num_islands}, areas {[round(a, 3) for a in areas]} m^2")
    assert sum(areas[:-1]) < 0.1 and abs(areas[-1] - emb.pathfinder.navigable_area) / areas[-1] < 0.03


def test_navmesh_geodesics_match_the_embedded_fmm(pair) -> None:
    """Geodesic distances between random navigable pairs: within 5 % or 0.25 m."""
    _, hsim, emb, _ = pair
    points = [p for p, _ in _poses(emb, 40, seed=11)]
    worst_rel, bad = 0.0, []
    for a, b in zip(points[::2], points[1::2]):
        de = float(emb.geodesic_distance(a, [b]))
        dh = float(hsim.geodesic_distance(a, [b]))
        err = abs(dh - de)
        worst_rel = max(worst_rel, err / max(de, 1e-6))
        if err > max(0.05 * de, 0.25):
            bad.append((de, dh))
    print(f"parity: geodesics worst relative error {worst_rel * 100:.1f} %, failing pairs {bad}")
    assert not bad


def test_gt_maps_from_habitat_sim_annotations_match_the_house(pair) -> None:
    """The scene map built from habitat-sim's navmesh + semantic scene against the house's exact one:
    IoU >= 0.9 for every class present (free space, structure, each object class). Measured: 1.0 for every
    object class, structure 0.92, free space 0.98 (walls differ by a cell at the floor's edge)."""
    house, hsim, emb, _ = pair
    cell = 0.05
    bands = HeightBands()
    from_hsim = build_from_habitat_sim(hsim, house.floor_y, cell, bands)
    top = emb.get_topdown_semantics(cell_size=cell, max_height=bands.obstacle_max)
    # Resample the habitat-sim map onto the exact map's cells (both are world-aligned grids of 5 cm).
    rows, cols = np.indices(top.ids.shape)
    xz = np.stack([top.origin_xz[0] + (cols + 0.5) * cell, top.origin_xz[1] + (rows + 0.5) * cell], axis=-1)
    r, c = from_hsim.world_to_cell(xz)
    inside = (r >= 0) & (r < from_hsim.semantic.shape[0]) & (c >= 0) & (c < from_hsim.semantic.shape[1])
    hs = np.zeros(top.ids.shape, dtype=np.uint8)
    hs[inside] = from_hsim.semantic[r[inside], c[inside]]
    ex = mpcat40_to_cm2(top.ids)
    ious = {}
    for k in np.unique(ex):
        if k == 0:
            continue
        a, b = ex == k, hs == k
        ious[int(k)] = float((a & b).sum() / max((a | b).sum(), 1))
    print(f"parity: gt-map IoU per class {ious}")
    assert ious and min(ious.values()) >= 0.9
