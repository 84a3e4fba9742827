"""The authors' projection rule (ggeorgak11/CM2 ``datasets/util/map_utils.py``, ``models/semantic_grid.py``) on
hand-made depth and label images, against numbers computed from their formulas; the rule each config picks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from cm2_habitat.configs import CM2Config
from cm2_habitat.models import RGBSegmentationUNet
from cm2_habitat.observations import (
    ObservationMapper,
    model_inputs,
    projection_rule,
    quantize,
    segmented_chi_hat,
)
from habitat_extensions.conventions import DEFAULT_MAP, MapGeometry
from habitat_extensions.task.mapping import (
    POINT_FLOOR,
    POINT_IGNORED,
    POINT_OBSTACLE,
    CameraIntrinsics,
    GlobalMap,
    GroundProjector,
    authors_bands,
    authors_occupancy_evidence,
    authors_occupancy_probs,
    authors_projector,
)

# A 4 x 4 pinhole camera, HFOV 90 (focal 2 px) at 1.25 m: pixel rows look along v = 0.75, 0.25, -0.25, -0.75
# per metre of z-depth, columns along u = -0.75 .. 0.75. A point at z-depth d of row r is at height 1.25 + d v_r.
CAMERA = CameraIntrinsics(4, 4, 90.0, normalize_depth=False, max_depth=10.0)
OCC, FREE, IGN = POINT_OBSTACLE, POINT_FLOOR, POINT_IGNORED


def codes(projector: GroundProjector, depth_m: float) -> list[list[int]]:
    depth = torch.full((1, 1, 4, 4), depth_m)
    return projector.points(depth).code.view(4, 4).tolist()


def authors_frame_grid(n_occupied: float, n_free: float) -> np.ndarray:
    """``est_occ_from_depth``'s per-cell grid (map_utils.py:47-60): 1/3 each, a class with points n + 1e-5."""
    grid = np.full(3, 1.0 / 3.0)
    for channel, n in ((1, n_occupied), (2, n_free)):
        if n > 0:
            grid[channel] = n + 1e-5
    return grid / grid.sum()


def authors_bayes(frames: list[np.ndarray]) -> np.ndarray:
    """``SemanticGrid.update_proj_grid_bayes`` (semantic_grid.py:102-114) from a uniform prior."""
    posterior = np.full(3, 1.0 / 3.0)
    for grid in frames:
        posterior = posterior * grid
        posterior = posterior / posterior.sum()
    return posterior


def test_authors_heights_are_relative_to_the_camera() -> None:
    bands = authors_bands(CAMERA)
    assert (bands.floor_min, bands.obstacle_min, bands.obstacle_max) == (-math.inf, 0.25, 2.25)
    high = CameraIntrinsics(4, 4, 90.0, position=(0.0, 1.5, 0.0))
    assert (authors_bands(high).obstacle_min, authors_bands(high).obstacle_max) == (0.5, 2.5)


@pytest.mark.parametrize(
    "depth, authors, plugin",
    [
        # heights 2.75, 1.75, 0.75, -0.25: above 2.25 ignored, occupied above 0.25, free below (however low);
        # the plugin's obstacle band ends at 1.5 m and its floor band starts at -0.25 m.
        (2.0, [IGN, OCC, OCC, FREE], [IGN, IGN, OCC, FREE]),
        (0.4, [IGN, IGN, IGN, IGN], [IGN, OCC, OCC, OCC]),  # nearer than 0.5 m: not kept by the authors
        (3.5, [IGN, IGN, IGN, IGN], [IGN, IGN, OCC, IGN]),  # farther than 3 m: not kept by the authors
        (2.99, [IGN, OCC, OCC, FREE], [IGN, IGN, OCC, IGN]),  # -0.9925 m: below the plugin's floor band
    ],
)
def test_depth_range_and_heights(depth: float, authors: list[int], plugin: list[int]) -> None:
    assert codes(authors_projector(CAMERA), depth) == [[c] * 4 for c in authors]
    assert codes(GroundProjector(CAMERA), depth) == [[c] * 4 for c in plugin]


def test_occupancy_counts_per_cell() -> None:
    # z-depth 1 m: every pixel of a column falls in one cell (x = -0.75 .. 0.75 m, z = -1 m); heights
    # 2.0, 1.5, 1.0, 0.5 m: all four occupied (> 0.25 m).
    projector = authors_projector(CAMERA)
    depth = torch.full((1, 1, 4, 4), 1.0)
    depth[0, 0, 3, 0] = 2.0  # column 0's lowest pixel at 2 m: -0.25 m, free, in another cell
    counts = projector.occupancy_counts(projector.points(depth))
    row = DEFAULT_MAP.size // 2 - 20  # z = -1 m
    cols = [DEFAULT_MAP.size // 2 + math.floor(x / 0.05) for x in (-0.75, -0.25, 0.25, 0.75)]
    assert counts[0, :, row, cols].T.tolist() == [[3.0, 0.0], [4.0, 0.0], [4.0, 0.0], [4.0, 0.0]]
    far = (DEFAULT_MAP.size // 2 - 40, DEFAULT_MAP.size // 2 - 30)  # z = -2 m, x = -1.5 m
    assert counts[0, :, far[0], far[1]].tolist() == [0.0, 1.0]
    assert counts.sum().item() == 16.0


@pytest.mark.parametrize("n_occupied, n_free", [(3, 0), (1, 1), (0, 2), (0, 0), (250, 7)])
def test_a_frames_cell_histogram_is_the_authors(n_occupied: int, n_free: int) -> None:
    counts = torch.tensor([float(n_occupied), float(n_free)]).view(1, 2, 1, 1)
    probs = authors_occupancy_probs(authors_occupancy_evidence(counts))[0, :, 0, 0]
    np.testing.assert_allclose(probs.numpy(), authors_frame_grid(n_occupied, n_free), rtol=1e-6)
    if (n_occupied, n_free) == (3, 0):  # [1/3, 3.00001, 1/3] / 3.66668
        np.testing.assert_allclose(probs.numpy(), [0.0909089, 0.8181822, 0.0909089], rtol=1e-6)


def test_the_global_map_accumulates_by_the_authors_bayesian_product() -> None:
    geometry = MapGeometry(size=32, cell_size=0.1, heatmap_downsample=8)
    gmap = GlobalMap(1, size=64, cell_size=0.1, egocentric=geometry, rule="authors")
    frames = [(1, 0), (0, 1), (2, 0), (0, 0)]  # one cell's [occupied, free] points in four frames
    for n_occupied, n_free in frames:
        counts = torch.zeros(1, 2, 32, 32)
        counts[0, :, 5, 7] = torch.tensor([float(n_occupied), float(n_free)])
        gmap.update_evidence(authors_occupancy_evidence(counts), torch.zeros(1, 3))
    crop = gmap.egocentric_crop(torch.zeros(1, 3), 32)
    expected = authors_bayes([authors_frame_grid(*f) for f in frames])
    np.testing.assert_allclose(crop.probs[0, :, 5, 7].numpy(), expected, rtol=1e-5)
    # [0.2, 0.6, 0.2] x [0.2, 0.2, 0.6] x [1/8, 6/8, 1/8] (approximately), normalised:
    np.testing.assert_allclose(expected, [0.0454545, 0.8181818, 0.1363636], rtol=1e-4)
    assert crop.ids[0, 5, 7].item() == 1  # occupied
    # Nothing seen elsewhere: the uniform prior, void by the tie rule.
    np.testing.assert_allclose(crop.probs[0, :, 0, 0].numpy(), [1 / 3] * 3, rtol=1e-6)
    assert crop.ids[0, 0, 0].item() == 0 and int((crop.ids != 0).sum()) == 1


def test_authors_evidence_is_registered_by_the_pose() -> None:
    # A cell 2 m ahead seen from the start, cropped after walking 1 m forward (-z): 1 m ahead, 20 rows lower.
    gmap = GlobalMap(1, rule="authors")
    counts = torch.zeros(1, 2, DEFAULT_MAP.size, DEFAULT_MAP.size)
    c = DEFAULT_MAP.size // 2
    counts[0, 0, c - 40, c + 3] = 5.0
    gmap.update_evidence(authors_occupancy_evidence(counts), torch.zeros(1, 3))
    crop = gmap.egocentric_crop(torch.tensor([[0.0, -1.0, 0.0]]))
    assert torch.nonzero(crop.ids[0] == 1).tolist() == [[c - 20, c + 3]]
    with pytest.raises(ValueError, match="update_evidence"):
        gmap.update(torch.zeros(1, DEFAULT_MAP.size, DEFAULT_MAP.size, dtype=torch.uint8), torch.zeros(1, 3))


def test_chi_hat_histograms_of_a_label_image() -> None:
    projector = authors_projector(CAMERA)
    points = projector.points(torch.full((1, 1, 4, 4), 2.0))  # rows 1-3 kept, row 0 above 2.25 m
    labels = torch.tensor([[9, 4, 4, 0], [5, 4, 4, 3], [5, 4, 4, 3], [7, 4, 4, 0]]).unsqueeze(0)
    hist = projector.label_histograms(labels, 27, points)
    row = DEFAULT_MAP.size // 2 - 40  # z = -2 m; columns at x = -1.5, -0.5, 0.5, 1.5 m
    cols = [DEFAULT_MAP.size // 2 + k for k in (-30, -10, 10, 30)]
    eps = 1e-5
    expected = np.full((4, 27), eps / 3)
    expected[0, 5], expected[0, 7] = (2 + eps) / 3, (1 + eps) / 3  # column 0 keeps labels 5, 5, 7
    expected[1, 4] = expected[2, 4] = (3 + eps) / 3
    expected[3, 3], expected[3, 0] = (2 + eps) / 3, (1 + eps) / 3  # void (0) is counted like any class
    np.testing.assert_allclose(hist[0, :, row, cols].T.numpy(), expected, rtol=1e-6)
    # Every other cell saw nothing: uniform 1/27.
    hist[0, :, row, cols] = 1.0 / 27
    assert torch.all(hist == 1.0 / 27)
    with pytest.raises(ValueError, match="label ids"):
        projector.label_histograms(labels + 30, 27, points)


def test_segmented_chi_hat_by_the_authors_rule_is_the_histogram_of_the_argmax_labels() -> None:
    torch.manual_seed(0)
    segmenter = RGBSegmentationUNet(widths=(4, 8, 8, 16)).eval()
    camera = CameraIntrinsics(16, 16, 90.0, normalize_depth=False, max_depth=10.0)
    projector = authors_projector(camera)
    rgb = torch.randint(0, 256, (1, 16, 16, 3), dtype=torch.uint8)
    depth = torch.full((1, 1, 16, 16), 1.5)
    points = projector.points(depth)
    with torch.no_grad():
        chi = segmented_chi_hat(segmenter, projector, rgb, depth, points, rule="authors")
        labels = segmenter(rgb.permute(0, 3, 1, 2).float() / 255.0).argmax(1)
    assert chi.shape == (1, 27, DEFAULT_MAP.size, DEFAULT_MAP.size) and chi.dtype == torch.uint8
    assert torch.equal(chi, quantize(projector.label_histograms(labels, 27, points)))
    assert int(chi[0, :, 0, 0].sum()) == 27 * 9  # unseen: 1/27 quantized to 9 / 255
    # The model reads the histograms de-quantized, batched or not (the pose's batch dims tell them apart).
    pose = torch.zeros(1, 3)
    inputs = model_inputs({"occupancy_input": torch.zeros(1, 3, 192, 192, dtype=torch.uint8),
                           "semantic_projection": chi}, pose, DEFAULT_MAP, "cm2")  # fmt: skip
    assert torch.equal(inputs["semantic_projection"], chi.float() / 255.0)
    single = model_inputs({"occupancy_input": torch.zeros(3, 192, 192, dtype=torch.uint8),
                           "semantic_projection": chi[0]}, pose[0], DEFAULT_MAP, "cm2")  # fmt: skip
    assert torch.equal(single["semantic_projection"], chi[0].float() / 255.0)


def test_the_mapper_gives_the_authors_occupancy_input() -> None:
    mapper = ObservationMapper(
        1,
        CAMERA,
        DEFAULT_MAP,
        None,
        None,
        torch.device("cpu"),
        semantic_projection=False,
        projection="authors",
    )
    depth = torch.full((1, 4, 4, 1), 1.0)
    obs = {"depth": depth, "relative_pose": torch.zeros(1, 3)}
    for _ in range(2):
        occupancy = mapper.step(obs, torch.tensor([False]))["occupancy_input"]
    c = DEFAULT_MAP.size // 2
    # 4 occupied points per cell, twice: [1/9, 16.00008, 1/9] / 16.2223
    np.testing.assert_array_equal(occupancy[0, :, c - 20, c - 15].numpy(), quantize(torch.tensor(
        authors_bayes([authors_frame_grid(4, 0)] * 2))).numpy())  # fmt: skip
    assert occupancy[0, :, c - 20, c - 15].tolist() == [2, 252, 2]
    assert occupancy[0, :, 0, 0].tolist() == [85, 85, 85]  # unseen: uniform
    assert mapper.step(obs, torch.tensor([True]))["occupancy_input"][0, :, c - 20, c - 15].tolist() == [
        18,
        219,
        18,
    ]  # a reset forgets the first two frames: one frame's [1/3, 4.00001, 1/3] / 4.6667


def _cm2_node(**model: object) -> object:
    node = OmegaConf.structured(CM2Config)
    for key, value in model.items():
        section, name = key.split("__")
        node[section][name] = value
    return node


@pytest.mark.parametrize(
    "settings, rule",
    [
        ({}, "authors"),  # the dataclass defaults: faithful CM2
        ({"model__preset": "cpu_small"}, "plugin"),
        ({"model__variant": "cm2_gt"}, "plugin"),  # CM2-GT's o_t feeds only its planner
        ({"model__projection": "plugin"}, "plugin"),
        ({"model__preset": "cpu_small", "model__projection": "authors"}, "authors"),
        ({"model__variant": "cm2_gt", "model__projection": "authors"}, "authors"),
    ],
)
def test_which_rule_a_config_picks(settings: dict, rule: str) -> None:
    assert projection_rule(_cm2_node(**settings)) == rule


def test_bad_rules_are_named() -> None:
    with pytest.raises(ValueError, match=r"cm2\.model\.projection must be one of"):
        projection_rule(_cm2_node(model__projection="bayes"))
    with pytest.raises(ValueError, match="use_gt_semantics"):
        projection_rule(_cm2_node(segmenter__use_gt_semantics=True))
    assert projection_rule(_cm2_node(segmenter__use_gt_semantics=True, model__preset="cpu_small")) == "plugin"


def test_the_workers_sensor_gives_the_mappers_chi_hat(tmp_path) -> None:
    """segmented_semantics (env workers) and the main process's mapper: the same authors' chi_hat, bit for bit."""
    from types import SimpleNamespace

    from cm2_habitat.checkpoints import atomic_torch_save
    from cm2_habitat.observations import load_segmenter
    from cm2_habitat.sensors import SegmentedSemanticsSensor, SegmentedSemanticsSensorConfig

    torch.manual_seed(0)
    path = tmp_path / "seg.pth"
    net = RGBSegmentationUNet(widths=(4, 8, 8, 16))
    atomic_torch_save({"state_dict": net.state_dict(), "use_depth": False, "widths": [4, 8, 8, 16]}, path)
    camera = {
        "width": 16,
        "height": 16,
        "hfov": 90,
        "position": [0.0, 1.25, 0.0],
        "orientation": [0.0, 0.0, 0.0],
    }
    depth_cfg = OmegaConf.create({**camera, "min_depth": 0.0, "max_depth": 10.0, "normalize_depth": True})
    sensors = {
        "depth": SimpleNamespace(config=depth_cfg),
        "rgb": SimpleNamespace(config=OmegaConf.create(camera)),
    }
    sim = SimpleNamespace(sensor_suite=SimpleNamespace(sensors=sensors))
    config = OmegaConf.structured(SegmentedSemanticsSensorConfig)
    config.merge_with({"checkpoint": str(path), "precision": "float32", "projection": "authors"})
    sensor = SegmentedSemanticsSensor(sim, config)
    assert sensor.observation_space.shape == (27, DEFAULT_MAP.size, DEFAULT_MAP.size)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    depth = rng.uniform(0.02, 0.4, (16, 16, 1)).astype(np.float32)  # 0.2-4 m, normalised by 10 m
    chi = sensor.get_observation({"rgb": rgb, "depth": depth})
    mapper = ObservationMapper(
        1,
        CameraIntrinsics(16, 16, 90.0, max_depth=10.0, normalize_depth=True),
        DEFAULT_MAP,
        load_segmenter(str(path), "float32", torch.device("cpu")),
        None,
        torch.device("cpu"),
        projection="authors",
    )
    obs = {
        "rgb": torch.from_numpy(rgb)[None],
        "depth": torch.from_numpy(depth)[None],
        "relative_pose": torch.zeros(1, 3),
    }
    expected = mapper.step(obs, torch.tensor([True]))["semantic_projection"][0]
    assert chi.dtype == np.uint8 and np.array_equal(chi, expected.numpy())
    assert 0 < int((chi != 9).any(0).sum()) < 200  # a few cells seen, the rest uniform


def test_the_planners_unobserved_cells_are_the_same_under_the_plugin_rule() -> None:
    """The planner fills predicted occupancy where void is at least as probable as either class; on the plugin's
    o_t (void 255 or 0) that is exactly where void >= 0.5, so CM2-GT's evaluation plans on the same cells."""
    mapper = ObservationMapper(
        1, CAMERA, DEFAULT_MAP, None, None, torch.device("cpu"), semantic_projection=False
    )
    depth = torch.full((1, 4, 4, 1), 1.0)
    depth[0, 3] = 2.0  # the lowest row sees the floor: free cells too
    for t, yaw in enumerate((0.0, 0.3, 0.6)):
        obs = {"depth": depth, "relative_pose": torch.tensor([[0.0, -0.1 * t, yaw]])}
        occ = mapper.step(obs, torch.tensor([t == 0]))["occupancy_input"][0].float() / 255.0
    new = (occ[0] >= occ[1]) & (occ[0] >= occ[2])
    assert torch.equal(new, occ[0] >= 0.5)
    assert 0 < int((~new).sum()) < new.numel() and {0.0, 1.0} >= set(occ[0].unique().tolist())


def test_a_store_records_its_rule_and_training_refuses_the_other(tmp_path) -> None:
    from cm2_habitat.data.store import SampleStore, StoreError
    from cm2_habitat.data.store_settings import check_store_for_training, store_settings
    from cm2_habitat.data.synthetic import write_synthetic_store
    from cm2_habitat.registration import compose_config

    def config(*overrides: str) -> object:
        return compose_config(
            "cm2",
            ["cm2.model.map_size=64", f"cm2.segmenter.checkpoint={tmp_path / 'seg.pth'}", *overrides],
        )

    path = tmp_path / "store"
    write_synthetic_store(str(path), episodes=2, steps=2, map_size=64)
    plugin = store_settings(config())
    assert plugin["projection"] == "plugin"
    assert store_settings(config("cm2.model.preset=faithful"))["projection"] == "authors"
    # A store that records no rule (collected before the choice) holds the plugin's maps.
    with SampleStore(path) as store:
        store.write_meta({**store.meta(), "settings": {k: v for k, v in plugin.items() if k != "projection"}})
    check_store_for_training(config(), str(path))
    with pytest.raises(StoreError, match=r"projection: store 'plugin', config 'authors'"):
        check_store_for_training(config("cm2.model.preset=faithful"), str(path))


def test_a_checkpoint_evaluates_with_the_rule_it_was_trained_with() -> None:
    from cm2_habitat.evaluation import with_checkpoint_model
    from cm2_habitat.registration import compose_config

    config = compose_config("cm2", [])
    trained = OmegaConf.to_container(compose_config("cm2", ["cm2.model.preset=faithful"]).cm2.model)
    assert (
        projection_rule(with_checkpoint_model(config, {"config": {"cm2": {"model": trained}}}).cm2)
        == "authors"
    )
    older = {k: v for k, v in trained.items() if k != "projection"}  # written before the setting existed
    assert (
        projection_rule(with_checkpoint_model(config, {"config": {"cm2": {"model": older}}}).cm2) == "plugin"
    )
