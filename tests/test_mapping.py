"""Ground projection, semantic projection and the global map against hand-computed geometry (no simulator)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from habitat_extensions.conventions import DEFAULT_MAP, LARGE_MAP, Occupancy, local_to_world, world_to_local
from habitat_extensions.semantics import CM2_CLASS_ID, NUM_CM2_CLASSES
from habitat_extensions.task.mapping import (
    CameraIntrinsics,
    GlobalMap,
    GroundProjector,
)
from habitat_extensions.task.poses import compose_pose, pose_from_position_rotation, relative_pose

CAMERA_HEIGHT = 1.25
CELL = DEFAULT_MAP.cell_size
C = DEFAULT_MAP.center


def synthetic_depth(width, height, hfov_deg, wall_distance=None, floor=True, ceiling=None, pitch=0.0):
    """z-depth (H, W) of a pinhole camera at 1.25 m seeing a floor (y=0), a wall (z=-D), a ceiling.

    Written independently of mapping.CameraIntrinsics: rays per unit z-depth in the camera frame, rotated by
    the pitch about x; the hit parameter along the camera's optical axis is the z-depth.
    """
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    u = (np.arange(width) + 0.5 - width / 2) / f
    v = -(np.arange(height) + 0.5 - height / 2) / f
    uu, vv = np.meshgrid(u, v)
    cam = np.stack([uu, vv, -np.ones_like(uu)], -1)
    cp, sp = math.cos(pitch), math.sin(pitch)
    rot = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    ray = cam @ rot.T  # agent-frame direction per unit z-depth
    t = np.full(uu.shape, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        if floor:
            tf = np.where(ray[..., 1] < 0, -CAMERA_HEIGHT / ray[..., 1], np.inf)
            t = np.minimum(t, tf)
        if wall_distance is not None:
            tw = np.where(ray[..., 2] < 0, wall_distance / -ray[..., 2], np.inf)
            t = np.minimum(t, tw)
        if ceiling is not None:
            tc = np.where(ray[..., 1] > 0, (ceiling - CAMERA_HEIGHT) / ray[..., 1], np.inf)
            t = np.minimum(t, tc)
    return np.where(np.isfinite(t), t, 0.0).astype(np.float32)  # 0 = no hit, as habitat-sim


def projector(width, height, hfov, pitch=0.0, **kw):
    cam = CameraIntrinsics(
        width, height, hfov, orientation=(pitch, 0.0, 0.0), normalize_depth=False, max_depth=10.0
    )
    return GroundProjector(cam, **kw)


def as_batch(depth):
    return torch.from_numpy(depth)[None, None]


@pytest.mark.parametrize("hfov", [60, 90, 120])
@pytest.mark.parametrize("size", [(64, 64), (128, 96), (256, 256)])
def test_wall_lands_in_the_right_cells(hfov, size):
    width, height = size
    distance = 2.0
    ids = projector(width, height, hfov).project_occupancy(
        as_batch(synthetic_depth(width, height, hfov, distance))
    )
    ids = ids.ids[0].numpy()
    occupied = np.argwhere(ids == Occupancy.OCCUPIED)
    expected_row = C - distance / CELL  # z = -2 -> row 56
    assert len(occupied) > 0
    assert np.all(np.abs(occupied[:, 0] + 0.5 - expected_row) <= 1.0), np.unique(occupied[:, 0])
    half_width = distance * math.tan(math.radians(hfov) / 2) / CELL
    cols = occupied[:, 1] + 0.5 - C
    assert cols.min() <= -half_width + 2 and cols.max() >= half_width - 2  # spans the field of view
    assert np.all(np.abs(cols) <= half_width + 1)
    # The floor between the wall and the camera is free where the camera sees it, nothing lies behind the
    # wall or behind the agent.
    free = np.argwhere(ids == Occupancy.FREE)
    half_vfov = math.atan(height / 2 / (width / 2 / math.tan(math.radians(hfov) / 2)))
    if CAMERA_HEIGHT / math.tan(half_vfov) < distance - 0.1:
        assert len(free) > 0 and free[:, 0].min() >= expected_row - 1 and free[:, 0].max() < C
    else:
        assert len(free) == 0
    assert np.all(ids[C:] == Occupancy.VOID) and np.all(ids[: int(expected_row) - 1] == Occupancy.VOID)


def test_floor_projects_to_free_cells_from_the_visible_distance():
    width = height = 128
    hfov = 90
    ids = (
        projector(width, height, hfov)
        .project_occupancy(as_batch(synthetic_depth(width, height, hfov)))
        .ids[0]
    )
    ids = ids.numpy()
    assert not np.any(ids == Occupancy.OCCUPIED)
    free_rows = np.argwhere(ids == Occupancy.FREE)[:, 0]
    # Lowest ray at 45 deg down (vfov 90): the floor is seen from 1.25 m ahead (row 96 - 25 = 71) outwards.
    nearest = C - CAMERA_HEIGHT / math.tan(math.radians(45 * (1 - 1 / height))) / CELL
    assert abs(free_rows.max() + 1 - nearest) <= 1.0
    # The floor reaches the top of the map (4.8 m ahead) up to the gaps between far pixel rows (no ray filling).
    assert free_rows.min() <= 8
    assert np.all(ids[C:] == Occupancy.VOID)


def test_ceiling_and_invalid_depth_are_ignored():
    depth = synthetic_depth(64, 64, 90, floor=False, ceiling=2.6)
    proj = projector(64, 64, 90)
    assert np.all(proj.project_occupancy(as_batch(depth)).ids.numpy() == Occupancy.VOID)
    bad = synthetic_depth(64, 64, 90, wall_distance=2.0)
    bad[:5] = np.nan
    bad[5:10] = np.inf
    bad[10:12] = 10.0  # clipped at max_depth: no reading
    ids = proj.project_occupancy(as_batch(bad)).ids[0].numpy()
    clean = proj.project_occupancy(as_batch(synthetic_depth(64, 64, 90, wall_distance=2.0))).ids[0].numpy()
    assert np.array_equal(ids == Occupancy.FREE, clean == Occupancy.FREE)
    assert (ids == Occupancy.OCCUPIED).sum() > 0.7 * (clean == Occupancy.OCCUPIED).sum()


def test_normalised_depth_and_pitch_from_the_sensor_config():
    pitch = -math.radians(30)  # looking down
    depth = synthetic_depth(96, 96, 90, wall_distance=3.0, pitch=pitch)
    config = {
        "width": 96, "height": 96, "hfov": 90, "position": [0.0, CAMERA_HEIGHT, 0.0],
        "orientation": [pitch, 0.0, 0.0], "min_depth": 0.5, "max_depth": 5.0, "normalize_depth": True,
    }  # fmt: skip
    cam = CameraIntrinsics.from_sensor_config(config)
    normalised = np.clip((depth - 0.5) / 4.5, 0.0, 1.0)
    normalised[depth == 0] = 0.0
    ids = GroundProjector(cam).project_occupancy(as_batch(normalised)).ids[0].numpy()
    occupied = np.argwhere(ids == Occupancy.OCCUPIED)
    assert len(occupied) > 0 and np.all(np.abs(occupied[:, 0] + 0.5 - (C - 3.0 / CELL)) <= 1.0)
    assert (ids == Occupancy.FREE).sum() > 500


def test_min_points_counts_per_cell():
    depth = as_batch(synthetic_depth(64, 64, 90, wall_distance=4.0))
    loose = projector(64, 64, 90).project_occupancy(depth).ids
    strict = projector(64, 64, 90, min_floor_points=3, min_obstacle_points=3).project_occupancy(depth).ids
    # Far away a 64-px camera puts fewer than 3 points in a 5 cm cell: the strict map keeps fewer cells.
    assert (strict != Occupancy.VOID).sum() < (loose != Occupancy.VOID).sum()
    assert torch.all((strict == Occupancy.VOID) | (strict == loose) | (loose == Occupancy.OCCUPIED))


def test_one_hot_probs_match_ids():
    proj = projector(64, 64, 90).project_occupancy(as_batch(synthetic_depth(64, 64, 90, wall_distance=2.0)))
    assert proj.probs.shape == (1, 3, 192, 192) and proj.probs.dtype == torch.float32
    assert torch.equal(proj.probs.argmax(1).to(torch.uint8), proj.ids)
    assert torch.all(proj.probs.sum(1) == 1)


def test_labels_follow_the_depth_projection():
    width = height = 64
    depth = synthetic_depth(width, height, 90, wall_distance=2.0)
    f = width / 2
    v = -(np.arange(height) + 0.5 - height / 2) / f
    # Wall pixels (above the floor hit) are "structure", floor pixels "free-space".
    floor_t = np.where(v[:, None] < 0, -CAMERA_HEIGHT / np.minimum(v[:, None], -1e-9), np.inf) * np.ones(
        (1, width)
    )
    labels = np.where(floor_t < 2.0, CM2_CLASS_ID["free-space"], CM2_CLASS_ID["structure"])
    proj = projector(width, height, 90)
    points = proj.points(as_batch(depth))
    sem = proj.project_labels(
        torch.from_numpy(labels)[None], NUM_CM2_CLASSES, points, free_class=CM2_CLASS_ID["free-space"]
    )
    occ = proj.occupancy_from_points(points).ids[0].numpy()
    ids = sem.ids[0].numpy()
    assert np.all((ids == 0) == (occ == Occupancy.VOID))
    assert np.all(ids[occ == Occupancy.OCCUPIED] == CM2_CLASS_ID["structure"])
    assert np.all(ids[occ == Occupancy.FREE] == CM2_CLASS_ID["free-space"])
    # The same labels as one-hot probabilities give the same histogram.
    one_hot = (
        torch.nn.functional.one_hot(torch.from_numpy(labels), NUM_CM2_CLASSES).permute(2, 0, 1)[None].float()
    )
    sem_p = proj.project_labels(one_hot, NUM_CM2_CLASSES, points, free_class=CM2_CLASS_ID["free-space"])
    assert torch.equal(sem_p.ids, sem.ids)
    assert torch.allclose(sem_p.probs, sem.probs, atol=1e-6)
    assert torch.allclose(sem.probs.sum(1), torch.ones(1, 192, 192))


def _reference_semantics(hist: torch.Tensor, free_class):
    """The per-cell rule written out plainly (the projection computes it with fewer passes)."""
    counts = hist.sum(1)
    seen = counts > 1e-6
    probs = hist / counts.clamp(min=1e-12).unsqueeze(1)
    probs[:, 0] = torch.where(seen, probs[:, 0], torch.ones_like(counts))
    ranked = hist.clone()
    ranked[:, 0] = -1.0
    if free_class is not None:
        others = ranked.clone()
        others[:, free_class] = -1.0
        has_other = others.amax(1) > 1e-6
        ranked[:, free_class] = torch.where(has_other, torch.full_like(counts, -0.5), ranked[:, free_class])
    ids = torch.where(seen, ranked.argmax(1), torch.zeros_like(counts, dtype=torch.long)).to(torch.uint8)
    return probs, ids


@pytest.mark.parametrize("free_class", [None, CM2_CLASS_ID["free-space"]])
def test_semantic_ids_follow_the_per_cell_rule_on_ties_and_empty_cells(free_class):
    from habitat_extensions.task.mapping import SemanticProjection

    gen = torch.Generator().manual_seed(0)
    # Small integer masses: many ties, cells with only void, only free-space, nothing at all, or tiny masses.
    hist = torch.randint(0, 3, (3, NUM_CM2_CLASSES, 40, 40), generator=gen).float()
    hist *= torch.rand(3, NUM_CM2_CLASSES, 40, 40, generator=gen) < 0.15
    hist[0, :, :10] = 0.0
    hist[0, 0, :5] = 1.0  # only void
    hist[1, :, :10] = 0.0
    hist[1, CM2_CLASS_ID["free-space"], :10] = 2.0  # only free-space
    hist[1, 5, :5] = 1e-7  # free-space against a negligible other class
    probs, ids = _reference_semantics(hist, free_class)
    sem = SemanticProjection(hist, free_class)
    assert torch.equal(sem.ids, ids)
    assert torch.equal(sem.probs, probs)
    assert torch.equal(sem.counts, hist.sum(1))
    assert (ids == 0).sum() > 0 and len(torch.unique(ids)) > 10  # the cases above all occur
    with pytest.raises(ValueError, match="other than void"):
        SemanticProjection(hist, 0)


# ---------------------------------------------------------------------------------------------- poses
def test_relative_pose_matches_conventions_local_to_world():
    start = np.array([2.0, -1.0, 0.3])
    # Turn 90 degrees left, then walk 1 m forward (along the new heading, i.e. -z local).
    yaw = start[2] + math.pi / 2
    forward = local_to_world(np.array([0.0, -1.0]), start[:2], yaw)
    rel = relative_pose(np.array([forward[0], forward[1], yaw]), start)
    # In the start frame the agent turned left and walked 1 m to the left (x = -1).
    np.testing.assert_allclose(rel, [-1.0, 0.0, math.pi / 2], atol=1e-9)
    np.testing.assert_allclose(compose_pose(start, rel), [forward[0], forward[1], yaw], atol=1e-9)
    # Quaternion [x, y, z, w] of a left turn by 0.3 rad -> yaw 0.3.
    pose = pose_from_position_rotation([1, 0, 2], [0, math.sin(0.15), 0, math.cos(0.15)])
    np.testing.assert_allclose(pose, [1, 2, 0.3], atol=1e-12)


def test_quaternion_coefficients_from_every_rotation_type():
    from types import SimpleNamespace

    import quaternion

    from habitat_extensions.conventions import quaternion_from_coeffs, quaternion_to_coeffs

    xyzw = np.array([0.0, math.sin(0.15), 0.0, math.cos(0.15)])
    q = quaternion.quaternion(xyzw[3], *xyzw[:3])  # habitat's (w, x, y, z)
    magnum_like = SimpleNamespace(vector=xyzw[:3], scalar=xyzw[3])
    for rotation in (xyzw, xyzw.astype(np.float32), list(xyzw), tuple(xyzw), q, magnum_like):
        np.testing.assert_allclose(quaternion_to_coeffs(rotation), xyzw, atol=1e-7)
        pose = pose_from_position_rotation([1.0, 0.0, 2.0], rotation)
        np.testing.assert_allclose(pose, [1.0, 2.0, 0.3], atol=1e-6)
    unit = quaternion_from_coeffs(xyzw * 2.0)  # normalised, habitat's (w, x, y, z)
    np.testing.assert_allclose(quaternion.as_float_array(unit), quaternion.as_float_array(q), atol=1e-15)
    with pytest.raises(ValueError, match="4 coefficients"):
        quaternion_to_coeffs(np.zeros(3))
    with pytest.raises(ValueError, match="not a valid quaternion"):
        quaternion_from_coeffs(np.zeros(4))


def test_sensor_orientation_is_one_rotation_for_projection_and_rendering():
    import quaternion

    from habitat_extensions.conventions import sensor_rotation_matrix
    from habitat_extensions.embedded.agent import euler_quaternion

    orientation = (-0.4, 0.3, 0.2)
    rot = sensor_rotation_matrix(orientation)
    np.testing.assert_allclose(quaternion.as_rotation_matrix(euler_quaternion(orientation)), rot, atol=1e-12)
    # Rz @ Ry @ Rx: a pure pitch tilts the optical axis (-z) down for a negative angle.
    down = sensor_rotation_matrix((-0.4, 0.0, 0.0)) @ np.array([0.0, 0.0, -1.0])
    np.testing.assert_allclose(down, [0.0, -math.sin(0.4), -math.cos(0.4)], atol=1e-12)
    cam = CameraIntrinsics(4, 4, orientation=orientation)
    rays, _ = cam.agent_rays()
    f = cam.focal
    first = np.array([(0.5 - 2.0) / f, -(0.5 - 2.0) / f, -1.0])
    np.testing.assert_allclose(rays[0], rot @ first, atol=1e-12)


# ------------------------------------------------------------------------------------------ global map
def landmark_ids(local_xz, geometry=DEFAULT_MAP):
    """An egocentric o_t with one occupied cell at agent-local (x, z) and free cells elsewhere nowhere."""
    ids = torch.zeros(1, geometry.size, geometry.size, dtype=torch.uint8)
    row, col = geometry.local_to_cell(local_xz[0], local_xz[1])
    ids[0, math.floor(row), math.floor(col)] = Occupancy.OCCUPIED
    return ids


@pytest.mark.parametrize("yaw0", [0.0, 0.7])
def test_crop_after_pose_change_puts_the_landmark_in_the_expected_cell(yaw0):
    gmap = GlobalMap(1, size=512)
    start = torch.tensor([[0.0, 0.0, yaw0]])
    landmark_local = np.array([0.525, -2.025])  # a cell centre ahead-right of the agent
    gmap.update(landmark_ids(landmark_local), start)
    landmark_episode = local_to_world(landmark_local, [0.0, 0.0], yaw0)
    # Turn 90 degrees left, then move 1 m forward: the landmark must move accordingly in the crop.
    yaw = yaw0 + math.pi / 2
    position = local_to_world(np.array([0.0, -1.0]), [0.0, 0.0], yaw)
    for size in (DEFAULT_MAP.size, LARGE_MAP.size):
        crop = gmap.egocentric_crop(torch.tensor([[position[0], position[1], yaw]]), size=size).ids[0].numpy()
        expected = world_to_local(landmark_episode, position, yaw)
        geometry = DEFAULT_MAP if size == 192 else LARGE_MAP
        row, col = geometry.local_to_cell(expected[0], expected[1])
        hits = np.argwhere(crop == Occupancy.OCCUPIED)
        assert len(hits) >= 1, size
        assert np.all(np.abs(hits + 0.5 - [row, col]) <= 1.0 + 1e-6), (hits, row, col)
        assert (crop == Occupancy.VOID).sum() >= crop.size - 2


def test_pure_rotation_of_the_crop():
    gmap = GlobalMap(1, size=400)
    gmap.update(landmark_ids(np.array([0.025, -2.025])), torch.zeros(1, 3))  # 2 m ahead
    crop = gmap.egocentric_crop(torch.tensor([[0.0, 0.0, -math.pi / 2]])).ids[0]  # turned right 90 degrees
    hits = torch.nonzero(crop == Occupancy.OCCUPIED)
    # After turning right, what was ahead is on the left: local (x, z) = (-2.025, -0.025) -> (95, 55).
    assert hits.tolist() == [[C - 1, C - 41]]


def test_bayesian_updates_converge_and_keep_unseen_void():
    gmap = GlobalMap(2, size=300, p_hit=0.7, p_miss=0.4, clamp=5.0)
    ids = torch.zeros(2, 192, 192, dtype=torch.uint8)
    ids[:, 50, 60] = Occupancy.OCCUPIED
    ids[:, 70, 80] = Occupancy.FREE
    pose = torch.zeros(2, 3)
    log_hit = math.log(0.7 / 0.3)
    for n in range(1, 12):
        gmap.update(ids, pose)
        crop = gmap.egocentric_crop(pose)
        expected = min(n * log_hit, 5.0)
        p = crop.probs[0, 1, 50, 60].item()
        assert p == pytest.approx(1 / (1 + math.exp(-expected)), rel=1e-5)
    free_logodds = max(11 * math.log(0.4 / 0.6), -5.0)
    assert crop.probs[0, 2, 70, 80].item() == pytest.approx(1 / (1 + math.exp(free_logodds)), rel=1e-5)
    for _ in range(10):
        gmap.update(ids, pose)
    assert gmap.egocentric_crop(pose).probs[0, 2, 70, 80].item() == pytest.approx(1 / (1 + math.exp(-5.0)))
    unseen = torch.ones(192, 192, dtype=torch.bool)
    unseen[50, 60] = unseen[70, 80] = False
    assert torch.all(crop.ids[0][unseen] == Occupancy.VOID)
    assert torch.all(crop.probs[0, 0][unseen] == 1) and crop.probs[0, 0, 50, 60] == 0
    # Contradicting evidence: the occupied cell seen free many times turns free.
    flipped = ids.clone()
    flipped[:, 50, 60] = Occupancy.FREE
    for _ in range(40):
        gmap.update(flipped, pose)
    assert gmap.egocentric_crop(pose).ids[0, 50, 60] == Occupancy.FREE
    # Reset one environment only.
    gmap.reset([0])
    crop = gmap.egocentric_crop(pose)
    assert torch.all(crop.ids[0] == Occupancy.VOID) and crop.ids[1, 50, 60] == Occupancy.FREE


def test_projection_then_global_map_end_to_end_batched():
    proj = projector(64, 64, 90)
    depth = torch.stack([as_batch(synthetic_depth(64, 64, 90, wall_distance=d))[0] for d in (1.5, 3.0)])
    o_t = proj.project_occupancy(depth)
    gmap = GlobalMap(2, size=400)
    gmap.update(o_t.ids, torch.zeros(2, 3))
    crop = gmap.egocentric_crop(torch.zeros(2, 3))
    # At the start pose the crop is o_t itself (same frame, nearest-neighbour warps).
    assert torch.equal(crop.ids, o_t.ids)
    # Semantic accumulation through the same registration.
    gsem = GlobalMap(1, size=400, num_classes=NUM_CM2_CLASSES)
    probs = torch.zeros(1, NUM_CM2_CLASSES, 192, 192)
    probs[:, 0] = 1.0
    probs[0, 0, 10, 20], probs[0, CM2_CLASS_ID["chair"], 10, 20] = 0.0, 1.0
    gsem.update(o_t.ids[:1], torch.zeros(1, 3), semantic_probs=probs)
    sem = gsem.egocentric_semantic_crop(torch.zeros(1, 3))
    assert sem.ids[0, 10, 20] == CM2_CLASS_ID["chair"] and int((sem.ids != 0).sum()) == 1


# --------------------------------------------------------------------------------- reference implementation
# The straightforward implementation the fast paths replaced (whole frames, whole warp windows, plain torch ops
# with the same float32 formulas): the fast paths must give the same outputs bit for bit.
F32 = torch.float32


def reference_points(proj, depth):
    """(cell (B, N) int64 per-env padded-grid ids, code (B, N) uint8) of a projector's depth frames."""
    cam, s, bands = proj.camera, proj.geometry.size, proj.bands
    metres = depth.to(F32).flatten(1)
    if cam.normalize_depth:
        metres = cam.min_depth + metres * (cam.max_depth - cam.min_depth)
    metres = torch.nan_to_num(metres, nan=0.0, posinf=0.0, neginf=0.0)
    rays, origin = cam.agent_rays()
    inv = 1.0 / proj.geometry.cell_size
    ray = torch.as_tensor(rays.T.copy(), dtype=F32)  # (3, N) agent-frame ray per unit z-depth
    col = torch.addcmul(torch.tensor(origin[0] * inv + s / 2 + 1, dtype=F32), metres, ray[0] * inv)
    row = torch.addcmul(torch.tensor(origin[2] * inv + s / 2 + 1, dtype=F32), metres, ray[2] * inv)
    y = torch.addcmul(torch.tensor(origin[1], dtype=F32), metres, ray[1])
    cell = row.clamp(0, s + 1).long() * (s + 2) + col.clamp(0, s + 1).long()
    keep = (metres > max(cam.min_depth, 1e-3)) & (metres < cam.max_depth * (1 - 1e-4))
    keep &= (y >= bands.floor_min) & (y < bands.obstacle_max)
    code = torch.where(keep, torch.where(y >= bands.obstacle_min, 2, 1), 0).to(torch.uint8)
    return cell, code


def reference_occupancy(proj, depth):
    """o_t ids (B, S, S): a cell is occupied with enough obstacle points, else free with enough floor points."""
    s, (cell, code) = proj.geometry.size, reference_points(proj, depth)
    one = proj.min_floor_points <= 1 and proj.min_obstacle_points <= 1
    min_floor, min_obstacle = (1, 1) if one else (proj.min_floor_points, proj.min_obstacle_points)
    ids = []
    for c, k in zip(cell, code):
        floor = torch.bincount(c[k == 1], minlength=(s + 2) ** 2).view(s + 2, s + 2)[1:-1, 1:-1]
        obstacle = torch.bincount(c[k == 2], minlength=(s + 2) ** 2).view(s + 2, s + 2)[1:-1, 1:-1]
        free = torch.where(floor >= min_floor, int(Occupancy.FREE), int(Occupancy.VOID))
        ids.append(torch.where(obstacle >= min_obstacle, int(Occupancy.OCCUPIED), free))
    return torch.stack(ids).to(torch.uint8)


def reference_affine_grid(theta, size):
    """F.affine_grid(theta, [B, 1, size, size], align_corners=False) as the implementation rounds it."""
    base = (torch.arange(size, dtype=F32) * 2 + 1) / size - 1
    grid = torch.empty(theta.shape[0], size, size, 2)
    for k in range(2):
        along_cols, along_rows = theta[:, k, 0:1] * base + theta[:, k, 2:3], theta[:, k, 1:2] * base
        grid[..., k] = along_cols[:, None, :] + along_rows[:, :, None]
    return grid


class ReferenceGlobalMap:
    """Every frame inverse-warps its whole egocentric square onto the window of its diagonal."""

    def __init__(self, num_envs, size, p_hit=0.7, p_miss=0.4, clamp=10.0, num_classes=0, ego=DEFAULT_MAP):
        self.size, self.cell, self.ego, self.clamp = size, ego.cell_size, ego, clamp
        self.l_hit, self.l_miss = math.log(p_hit / (1 - p_hit)), math.log(p_miss / (1 - p_miss))
        self.occupancy = torch.zeros(num_envs, 2, size, size)
        self.semantics = torch.zeros(num_envs, num_classes, size, size) if num_classes else None
        self.window = math.ceil(ego.extent_m * math.sqrt(2.0) / self.cell) + 2

    def update(self, ids, pose, semantic_probs=None):
        g, w, cell, s = self.size, self.window, self.cell, self.ego.size
        agent_col = torch.floor(pose[:, 0] * (1.0 / cell) + g / 2.0).long()
        agent_row = torch.floor(pose[:, 1] * (1.0 / cell) + g / 2.0).long()
        origin = torch.stack([agent_row, agent_col], dim=1) - w // 2
        dx = (origin[:, 1].float() + w / 2.0 - g / 2.0) * cell - pose[:, 0]
        dz = (origin[:, 0].float() + w / 2.0 - g / 2.0) * cell - pose[:, 1]
        c, sn = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
        ratio, scale = w / s, 2.0 / (s * cell)
        theta = torch.stack(
            [
                torch.stack([ratio * c, -ratio * sn, scale * (dx * c - dz * sn)], dim=1),
                torch.stack([ratio * sn, ratio * c, scale * (dx * sn + dz * c)], dim=1),
            ],
            dim=1,
        )
        grid = reference_affine_grid(theta, w)
        # The implementation's [observed, log-odds] increments: a quadratic through (0, 0), (1, l_hit), (2, l_miss).
        quad_b = (self.l_miss / 2.0 - self.l_hit) / (2.0 - 1.0)
        quad_a = self.l_hit - quad_b
        x = ids.float()
        increments = torch.stack([(x > 0).float(), (x * quad_b + quad_a) * x], dim=1)
        delta = F.grid_sample(increments, grid, mode="nearest", padding_mode="zeros", align_corners=False)
        warped = None
        if semantic_probs is not None:
            seen = (semantic_probs[:, :1] < 1.0).float()
            warped = F.grid_sample(
                semantic_probs * seen, grid, mode="nearest", padding_mode="zeros", align_corners=False
            )
        for b, (r0, c0) in enumerate(origin.tolist()):
            r1, c1, r2, c2 = max(r0, 0), max(c0, 0), min(r0 + w, g), min(c0 + w, g)
            if r2 <= r1 or c2 <= c1:
                continue
            view = self.occupancy[b, :, r1:r2, c1:c2]
            view += delta[b, :, r1 - r0 : r2 - r0, c1 - c0 : c2 - c0]
            view[0].clamp_(max=1.0)
            view[1].clamp_(-self.clamp, self.clamp)
            if warped is not None:
                self.semantics[b, :, r1:r2, c1:c2] += warped[b, :, r1 - r0 : r2 - r0, c1 - c0 : c2 - c0]

    def crop_grid(self, pose, size):
        c, sn = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
        ratio, scale = size / self.size, 2.0 / (self.size * self.cell)
        theta = torch.stack(
            [
                torch.stack([ratio * c, ratio * sn, scale * pose[:, 0]], dim=1),
                torch.stack([-ratio * sn, ratio * c, scale * pose[:, 1]], dim=1),
            ],
            dim=1,
        )
        return reference_affine_grid(theta, size)

    def crop(self, pose, size, mode):
        """(ids, observed, log-odds) of the occupancy seen from the poses."""
        sampled = F.grid_sample(self.occupancy, self.crop_grid(pose, size), mode=mode, align_corners=False)
        observed, logodds = sampled[:, 0], sampled[:, 1]
        ids = torch.where(observed >= 0.5, torch.where(logodds < 0, 2, 1), 0).to(torch.uint8)
        return ids, observed, logodds


def reference_frames():
    """Real-looking depth frames: rooms of walls at several distances, a ceiling, a pitched camera, noise,
    invalid readings (NaN, inf, 0 = no hit), on cameras whose pixel counts do not divide into the CPU pieces."""
    torch.manual_seed(0)
    cases = []
    for (width, height, hfov, pitch), walls in (
        ((256, 256, 90, 0.0), (1.5, 3.0, 4.5)),
        ((200, 180, 79, -0.3), (1.0, 2.5, 6.0)),
        ((64, 48, 120, 0.2), (0.6, 2.0, None)),
    ):
        frames = [synthetic_depth(width, height, hfov, d, ceiling=2.6, pitch=pitch) for d in walls]
        depth = torch.from_numpy(np.stack(frames))[:, None]
        depth = torch.cat([depth, depth * (1 + 0.05 * torch.randn_like(depth))])
        depth[0, 0, :2] = float("nan")
        depth[1, 0, 3:5, : width // 2] = float("inf")
        depth[2, 0, -3:] = 0.0
        # Readings at and next to the kept-depth bounds (metres cameras: min 0 -> 1 mm, max 10 m), near level.
        bounds = [1e-3, 10.0 * (1 - 1e-4)]
        edges = [float(np.nextafter(np.float32(v), np.float32(t))) for v in bounds for t in (-np.inf, np.inf)]
        depth[3, 0, height // 2, :8] = torch.tensor(bounds + edges + [0.5, 10.0], dtype=F32)
        cases.append((width, height, hfov, pitch, depth))
    return cases


@pytest.mark.parametrize("min_points", [(1, 1), (3, 2)])
def test_projection_matches_the_reference_implementation(min_points, monkeypatch):
    import habitat_extensions.task.mapping as mapping

    cases = [(case, mapping._CPU_CHUNK_PIXELS) for case in reference_frames()]
    cases.append((cases[1][0], 1000))  # many CPU pieces, the last one partial
    for k, ((width, height, hfov, pitch, depth), chunk) in enumerate(cases):
        monkeypatch.setattr(mapping, "_CPU_CHUNK_PIXELS", chunk)
        normalize, min_depth = k % 2 == 1, 0.5 * (k == 2)
        cam = CameraIntrinsics(
            width, height, hfov, orientation=(pitch, 0.0, 0.0), min_depth=min_depth,
            max_depth=5.0 if normalize else 10.0, normalize_depth=normalize,
        )  # fmt: skip
        frames = (depth - min_depth) / (cam.max_depth - min_depth) if normalize else depth
        proj = GroundProjector(cam, min_floor_points=min_points[0], min_obstacle_points=min_points[1])
        cell, code = reference_points(proj, frames)
        points = proj.points(frames)
        assert torch.equal(points.cell, cell) and torch.equal(points.code, code)
        expected = reference_occupancy(proj, frames)
        assert expected.any() and torch.equal(proj.project_occupancy(frames).ids, expected)
        assert torch.equal(proj.occupancy_from_points(points).ids, expected)
        # Labels go through the same cells: per-cell counts of the labelled points.
        labels = torch.randint(0, NUM_CM2_CLASSES, (frames.shape[0], height, width))
        use = (code > 0) & (labels.flatten(1) > 0)
        counts = torch.stack([torch.bincount(c[u], minlength=194 * 194) for c, u in zip(cell, use)])
        sem = proj.project_labels(labels, NUM_CM2_CLASSES, points)
        assert torch.equal(sem.counts, counts.view(-1, 194, 194)[:, 1:-1, 1:-1].float())
        # Class probabilities: the per-cell sums of the whole frame's masked scatter, bit for bit, and the
        # same classes; their logits with softmax=True (taken for the used pixels only) give the same maps up
        # to float rounding.
        logits = 3.0 * torch.randn(frames.shape[0], NUM_CM2_CLASSES, height, width)
        probs = logits.softmax(1)
        masked = probs.flatten(2) * (code > 0).unsqueeze(1).to(F32)
        hist = torch.zeros(frames.shape[0], NUM_CM2_CLASSES, 194 * 194)
        hist.scatter_add_(2, cell.unsqueeze(1).expand_as(masked).contiguous(), masked)
        free = CM2_CLASS_ID["free-space"]
        ref_probs, ref_ids = _reference_semantics(
            hist.view(-1, NUM_CM2_CLASSES, 194, 194)[..., 1:-1, 1:-1], free
        )
        sem = proj.project_labels(probs, NUM_CM2_CLASSES, points, free_class=free)
        assert torch.equal(sem.histogram(), hist.view(-1, NUM_CM2_CLASSES, 194, 194)[..., 1:-1, 1:-1])
        assert torch.equal(sem.ids, ref_ids)
        assert torch.allclose(sem.probs, ref_probs, atol=1e-6)
        from_logits = proj.project_labels(logits, NUM_CM2_CLASSES, points, free_class=free, softmax=True)
        assert torch.equal(from_logits.ids, ref_ids)
        assert torch.allclose(from_logits.probs, ref_probs, atol=1e-6)
        assert len(torch.unique(ref_ids)) > 10
    with pytest.raises(ValueError, match="float class logits"):
        proj.project_labels(labels, NUM_CM2_CLASSES, points, softmax=True)


def test_global_map_matches_the_reference_implementation():
    """Random walks of 3 envs with jumps, turns at right angles and beyond the map border, an env without
    evidence and one seeing its whole square: same maps, crops and semantics as the whole-window warp."""
    rng = np.random.default_rng(0)
    cam = CameraIntrinsics(96, 96, 90, max_depth=10.0, normalize_depth=False)
    proj = GroundProjector(cam)
    depth = torch.from_numpy(np.stack([synthetic_depth(96, 96, 90, d) for d in (1.5, 4.0, 2.5)]))[:, None]
    size, classes = 300, 5
    gmap = GlobalMap(3, size=size, p_hit=0.8, p_miss=0.3, clamp=4.0, num_classes=classes)
    ref = ReferenceGlobalMap(3, size, p_hit=0.8, p_miss=0.3, clamp=4.0, num_classes=classes)
    pose = torch.zeros(3, 3)
    for step in range(16):
        if step % 4 == 3:  # anywhere, also past the border, facing along an axis
            pose = torch.tensor(rng.uniform(-9.0, 9.0, (3, 3)), dtype=F32)
            pose[:, 2] = torch.tensor(rng.choice([0.0, math.pi / 2, -math.pi / 2, math.pi], 3), dtype=F32)
        else:
            pose = pose + torch.tensor(rng.normal(0.0, [0.2, 0.3, 0.4], (3, 3)), dtype=F32)
        ids = proj.project_occupancy(depth * (1 + 0.05 * torch.rand_like(depth))).ids
        ids[1] = 0
        if step % 2:
            ids[2] = torch.randint(0, 3, ids[2].shape, dtype=torch.uint8)
        probs = torch.softmax(3 * torch.randn(3, classes, 192, 192), 1)
        probs[:, :, :120] = 0.0
        probs[:, 0, :120] = 1.0  # unobserved
        gmap.update(ids, pose, semantic_probs=probs)
        ref.update(ids, pose, semantic_probs=probs)
        assert torch.equal(gmap.occupancy, ref.occupancy) and torch.equal(gmap.semantics, ref.semantics)
        for crop_size, mode in ((192, "nearest"), (384, "bilinear")):
            crop = gmap.egocentric_crop(pose, crop_size, mode)
            ids_ref, observed, logodds = ref.crop(pose, crop_size, mode)
            assert torch.equal(crop.ids, ids_ref)
            assert torch.equal(crop.observed, observed) and torch.equal(crop.logodds, logodds)
        sampled = F.grid_sample(ref.semantics, ref.crop_grid(pose, 192), mode="nearest", align_corners=False)
        assert torch.equal(gmap.egocentric_semantic_crop(pose).counts, sampled.sum(1))
    assert gmap.occupancy[0, 0].sum() > 1000 and gmap.occupancy[1, 0].sum() == 0
