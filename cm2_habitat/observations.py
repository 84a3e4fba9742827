"""Observations -> CM2's inputs: the observation uuids, the per-environment mapping state, the segmenter, and the
one transform from maps (live or stored) to the float tensors the model takes.

Data flows one way: simulator observations (depth, RGB, ``relative_pose``, ``instruction_tokens``) ->
:class:`ObservationMapper` (ground projection, per-environment :class:`~habitat_extensions.task.mapping.GlobalMap`,
egocentric crop, chi_hat from the segmenter here or from the env workers' ``segmented_semantics`` /
``projected_semantics``; uint8 maps, what the sample store keeps) -> :func:`model_inputs`. The policy
calls it on live maps and the training dataset on stored ones, so training and navigation see identical inputs.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from habitat.config import read_write

from cm2_habitat.models import RGBSegmentationUNet
from cm2_habitat.models.inference import prepare_for_inference
from cm2_habitat.models.inputs import class_ids, dense_occupancy, dense_semantic_projection
from cm2_habitat.models.targets import start_heatmap
from habitat_extensions.conventions import MapGeometry, world_to_local
from habitat_extensions.semantics import CM2_CLASS_ID, NUM_CM2_CLASSES
from habitat_extensions.task.mapping import (
    CameraIntrinsics,
    GlobalMap,
    GroundProjector,
    ProjectedPoints,
    authors_occupancy_evidence,
    authors_projector,
    check_projection_rule,
)

# Observation uuids (habitat's stock sensors and habitat_extensions.task.sensors).
RGB, DEPTH = "rgb", "depth"
RELATIVE_POSE = "relative_pose"
INSTRUCTION = "instruction_tokens"
PROJECTED_SEMANTICS = "projected_semantics"
# chi_hat computed by the RGB segmenter inside the env workers (this package's own lab sensor,
# cm2_habitat.sensors.SegmentedSemanticsSensor).
SEGMENTED_SEMANTICS = "segmented_semantics"
GT_SEMANTIC_MAP = "gt_semantic_map"
GT_OCCUPANCY_MAP = "gt_occupancy_map"
REFERENCE_WAYPOINTS = "reference_waypoints"
# Per-pixel CM2 class ids of the semantic camera (cm2_habitat.envs.CM2Env.enable_semantic_frames).
SEMANTIC_FRAME = "semantic_frame"
# Lab sensors the policy itself needs (the others only feed training).
POLICY_SENSORS = (RELATIVE_POSE, INSTRUCTION)
SEMANTIC = "semantic"  # the semantic camera (instance ids), read by the projected_semantics sensor
# habitat's camera sensor types -> their observation uuids (the sensor configs do not hold the uuid).
CAMERA_UUIDS = {
    "HabitatSimRGBSensor": RGB,
    "HabitatSimDepthSensor": DEPTH,
    "HabitatSimSemanticSensor": SEMANTIC,
}
FREE_SPACE = CM2_CLASS_ID["free-space"]
SEGMENTER_PLACES = ("auto", "main", "env_workers")  # cm2.segmenter.runs_in


def projection_rule(cm2_cfg: Any) -> str:
    """How depth and labels become o_t and chi_hat (:data:`~habitat_extensions.task.mapping.PROJECTION_RULES`):
    ``cm2.model.projection`` if set, else the authors' for CM2 with the ``faithful`` preset and the plugin's
    otherwise (the ``cpu_small`` configs, and CM2-GT, whose only projected map is its planner's o_t)."""
    rule = cm2_cfg.model.get("projection")
    if rule is None:
        # No preset: a config from before presets, whose network is cpu_small (configs.LEGACY_MODEL_PRESET).
        faithful_cm2 = cm2_cfg.model.get("preset") == "faithful" and cm2_cfg.model.variant == "cm2"
        rule = "authors" if faithful_cm2 else "plugin"
    rule = check_projection_rule(str(rule), "cm2.model.projection")
    if rule == "authors" and cm2_cfg.model.variant == "cm2" and cm2_cfg.segmenter.use_gt_semantics:
        raise ValueError(
            "cm2.segmenter.use_gt_semantics gives chi_hat as class ids (the plugin's projection); with "
            "cm2.model.projection=authors chi_hat is the segmenter's class histograms: set "
            "cm2.model.projection=plugin or cm2.segmenter.use_gt_semantics=False"
        )
    return rule


def segmenter_runs_in_env_workers(cm2_cfg: Any) -> bool:
    """Whether the RGB segmenter runs in the env workers (``cm2.segmenter.runs_in``; auto: on a CPU-only
    machine, where the workers' cores segment beside the main process; with CUDA, batched on the GPU here)."""
    runs_in = str(cm2_cfg.segmenter.runs_in)
    if runs_in not in SEGMENTER_PLACES:
        raise ValueError(f"cm2.segmenter.runs_in must be one of {SEGMENTER_PLACES}, got {runs_in!r}")
    if runs_in == "auto":
        return not torch.cuda.is_available()
    return runs_in == "env_workers"


def chi_hat_observation(cm2_cfg: Any) -> str | None:
    """The observation uuid CM2 reads chi_hat from: ``projected_semantics`` (ground truth, with
    ``cm2.segmenter.use_gt_semantics``), ``segmented_semantics`` (the segmenter in the env workers), or None:
    the segmenter runs in this process (:class:`ObservationMapper`). CM2-GT has no chi_hat: None too."""
    if cm2_cfg.model.variant == "cm2_gt":
        return None
    if cm2_cfg.segmenter.use_gt_semantics:
        return PROJECTED_SEMANTICS
    return SEGMENTED_SEMANTICS if segmenter_runs_in_env_workers(cm2_cfg) else None


def policy_observations(cm2_cfg: Any) -> tuple[set[str], set[str]]:
    """(lab sensor uuids, camera uuids) the policy reads: depth for the occupancy map always; CM2 its chi_hat
    source (RGB for the segmenter, wherever it runs; or the semantic camera through ``projected_semantics``);
    CM2-GT the ground-truth map and no chi_hat at all. What evaluation (and, with the training targets,
    collection) renders and ships from its workers."""
    lab, cameras = set(POLICY_SENSORS), {DEPTH}
    chi_uuid = chi_hat_observation(cm2_cfg)
    if cm2_cfg.model.variant == "cm2_gt":
        lab.add(GT_SEMANTIC_MAP)
    elif chi_uuid == PROJECTED_SEMANTICS:
        lab.add(PROJECTED_SEMANTICS)
        cameras.add(SEMANTIC)
    else:
        if chi_uuid is not None:  # the workers segment: their chi_hat sensor
            lab.add(chi_uuid)
        cameras.add(RGB)
    return lab, cameras


def keep_observations(cfg: Any, lab: set[str], cameras: set[str]) -> None:
    """Keep only the lab sensors ``lab`` and the cameras ``cameras`` (uuids) of the environments' config ``cfg``
    (modified in place): the workers neither render, compute nor ship the others."""
    with read_write(cfg):
        cfg.habitat.task.lab_sensors = {k: v for k, v in cfg.habitat.task.lab_sensors.items() if k in lab}
        sim_sensors = cfg.habitat.simulator.agents.main_agent.sim_sensors
        cfg.habitat.simulator.agents.main_agent.sim_sensors = {
            k: v for k, v in sim_sensors.items() if CAMERA_UUIDS.get(v.type, "") in cameras
        }


def camera_of(config: Any) -> CameraIntrinsics:
    """The depth camera's intrinsics (the projection's camera) of a full habitat config."""
    return CameraIntrinsics.from_sensor_config(
        config.habitat.simulator.agents.main_agent.sim_sensors.depth_sensor
    )


def quantize(probs: torch.Tensor) -> torch.Tensor:
    """Probabilities -> uint8 (how the store keeps them); the model always sees the de-quantized values."""
    return (probs.clamp(0, 1) * 255.0).round().to(torch.uint8)


_MISSING_SEGMENTER_HINT = (
    "run the segmenter stage first (--config-name=rgb_segmentation for the embedded configs, "
    "--config-name=mp3d/rgb_segmentation for config/mp3d/), or set cm2.segmenter.use_gt_semantics=True"
)


def load_segmenter(
    path: str,
    precision: str,
    device: torch.device,
    setting: str = "cm2.segmenter.checkpoint",
    precision_setting: str = "cm2.eval.precision",
    hint: str = _MISSING_SEGMENTER_HINT,
) -> RGBSegmentationUNet:
    """The pretrained RGB segmenter in ``path``, prepared for inference (clear error naming ``setting``, with
    ``hint``, when the file is missing or bad)."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"segmenter checkpoint {path!r} ({setting}) does not exist: {hint}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
        # A checkpoint that names no architecture holds the plain UNet (the only one before the choice).
        net = RGBSegmentationUNet(
            use_depth=bool(state["use_depth"]),
            widths=tuple(state["widths"]),
            architecture=str(state.get("architecture", "plain")),
        )
        net.load_state_dict(state["state_dict"])
    except Exception as err:
        raise ValueError(f"segmenter checkpoint {path!r} ({setting}) is unusable: {err}") from err
    return prepare_for_inference(net.to(device), precision, precision_setting)


def load_configured_segmenter(cm2_cfg: Any, device: torch.device) -> RGBSegmentationUNet:
    """The segmenter named by ``cm2.segmenter.checkpoint`` at ``cm2.eval.precision``."""
    return load_segmenter(cm2_cfg.segmenter.checkpoint, cm2_cfg.eval.precision, device)


def main_process_segmenter(cm2_cfg: Any, device: torch.device) -> RGBSegmentationUNet | None:
    """The segmenter this process runs for chi_hat; None for CM2-GT, ground-truth chi_hat, or when the env
    workers run it (:func:`chi_hat_observation`). Its checkpoint is loaded here in every case that needs one,
    so that a missing or bad file is one clear error before any worker starts."""
    if cm2_cfg.model.variant != "cm2" or cm2_cfg.segmenter.use_gt_semantics:
        return None
    segmenter = load_configured_segmenter(cm2_cfg, device)
    return None if chi_hat_observation(cm2_cfg) is not None else segmenter


def segment_logits(
    segmenter: RGBSegmentationUNet, rgb: torch.Tensor, depth_m: torch.Tensor, downsample: int = 1
) -> torch.Tensor:
    """Per-pixel class logits (B, 27, H, W) from RGB (B, H, W, 3) uint8 (and depth (B, 1, H, W) m), at the
    frame's size. Their softmax is taken by the projection, for the pixels it uses
    (:meth:`~habitat_extensions.task.mapping.GroundProjector.project_labels` with ``softmax``)."""
    image = rgb.permute(0, 3, 1, 2).float() / 255.0
    if segmenter.use_depth:
        image = torch.cat([image, depth_m], dim=1)
    size = image.shape[-2:]
    if downsample > 1:
        image = F.interpolate(image, scale_factor=1.0 / downsample, mode="bilinear", align_corners=False)
    # The net's logits are channels-last; upsampled in that layout they cost ~2.5x more on the CPU. Same bits
    # with bf16 weights; float32 logits differ by rounding (<= 3e-8 in a probability: the two kernels).
    logits = segmenter(image).contiguous()
    if downsample > 1:
        logits = F.interpolate(logits, size=size, mode="bilinear", align_corners=False)
    return logits


def authors_chi_hat(
    projector: GroundProjector, labels: torch.Tensor, points: ProjectedPoints
) -> torch.Tensor:
    """The authors' chi_hat of per-pixel class ids (B, H, W) through ``points``: (B, 27, S, S) uint8, the quantized
    :meth:`~habitat_extensions.task.mapping.GroundProjector.label_histograms` (written on the cells with points
    only: the same values at a fraction of the dense passes)."""
    s = projector.geometry.size
    uniform = quantize(torch.tensor(1.0 / NUM_CM2_CLASSES))
    out = torch.empty(labels.shape[0], NUM_CM2_CLASSES, s * s, dtype=torch.uint8, device=labels.device)
    out.copy_(uniform.expand_as(out))
    for env, (cells, hist) in enumerate(projector.label_histogram_cells(labels, NUM_CM2_CLASSES, points)):
        out[env][:, cells] = quantize(hist)
    return out.view(-1, NUM_CM2_CLASSES, s, s)


def segmented_chi_hat(
    segmenter: RGBSegmentationUNet,
    projector: GroundProjector,
    rgb: torch.Tensor,
    depth: torch.Tensor,
    points: ProjectedPoints,
    downsample: int = 1,
    rule: str = "plugin",
) -> torch.Tensor:
    """chi_hat of RGB (B, H, W, 3) uint8 ground-projected through the depth observation (B, 1, H, W) whose
    points are ``points``. ``rule`` "plugin": (B, S, S) uint8 class ids, a cell's most probable class over its
    points' segmenter probabilities, objects over free-space; "authors": (B, 27, S, S) uint8 quantized class
    histograms of the segmenter's per-pixel most probable classes (uniform 1/27 where no point fell;
    ``projector`` is then :func:`~habitat_extensions.task.mapping.authors_projector`'s)."""
    logits = segment_logits(segmenter, rgb, projector.camera.metric_depth(depth), downsample)
    if check_projection_rule(rule) == "authors":
        return authors_chi_hat(projector, logits.argmax(1), points)
    return projector.project_labels(logits, NUM_CM2_CLASSES, points, free_class=FREE_SPACE, softmax=True).ids


class ObservationMapper:
    """Per-environment mapping state and the map inputs of CM2 for one batch of observations."""

    def __init__(
        self,
        num_envs: int,
        camera: CameraIntrinsics,
        geometry: MapGeometry,
        segmenter: RGBSegmentationUNet | None,
        chi_hat_uuid: str | None,
        device: torch.device,
        global_size: int | None = None,
        segmenter_downsample: int = 1,
        semantic_projection: bool = True,
        projection: str = "plugin",
    ) -> None:
        """projection: the rule of o_t and chi_hat (:func:`projection_rule`)."""
        self.geometry, self.device = geometry, device
        # False (CM2-GT, whose input is the ground-truth map): no chi_hat, no segmenter.
        self.semantic_projection = semantic_projection
        self.projection = check_projection_rule(projection, "projection")
        if self.projection == "authors":
            self.projector = authors_projector(camera, geometry, device=device)
        else:
            self.projector = GroundProjector(camera, geometry, device=device)
        # Large enough for a 500-step episode (125 m of travel is unlikely; VLN-CE paths are ~10 m).
        self.global_map = GlobalMap(
            num_envs,
            size=global_size or 4 * geometry.size,
            cell_size=geometry.cell_size,
            egocentric=geometry,
            device=device,
            rule=self.projection,
        )
        # chi_hat: read from the observation ``chi_hat_uuid`` if given, else segmented here.
        self.segmenter, self.chi_hat_uuid = segmenter, chi_hat_uuid
        if semantic_projection and chi_hat_uuid is None and segmenter is None:
            raise ValueError("chi_hat needs a segmenter or the observation that carries it (chi_hat_uuid)")
        self.segmenter_downsample = segmenter_downsample

    @property
    def num_envs(self) -> int:
        return self.global_map.num_envs

    def keep(self, envs: list[int]) -> None:
        """Keep the state of ``envs`` only, in that order (the others were paused)."""
        self.global_map.occupancy = self.global_map.occupancy[envs]
        self.global_map.num_envs = len(envs)

    @torch.no_grad()
    def step(self, observations: dict[str, torch.Tensor], reset: torch.Tensor) -> dict[str, torch.Tensor]:
        """reset (B,) bool: first step of a new episode. Returns uint8 "occupancy_input" (B, 3, S, S) quantized
        accumulated occupancy and (unless built without) "semantic_projection", chi_hat of this frame: (B, S, S)
        class ids (plugin rule) or (B, 27, S, S) quantized class histograms (authors' rule). New tensors, never
        views of ``observations``."""
        if reset.any():
            self.global_map.reset(torch.nonzero(reset).flatten().tolist())
        depth = observations[DEPTH].to(self.device).float().permute(0, 3, 1, 2)  # (B, 1, H, W)
        pose = observations[RELATIVE_POSE].to(self.device).float()
        points = self.projector.points(depth)
        if self.projection == "authors":
            self.global_map.update_evidence(
                authors_occupancy_evidence(self.projector.occupancy_counts(points)), pose
            )
        else:
            self.global_map.update(self.projector.occupancy_from_points(points).ids, pose)
        occupancy = quantize(self.global_map.egocentric_crop(pose, self.geometry.size).probs)
        if not self.semantic_projection:
            return {"occupancy_input": occupancy}
        if self.chi_hat_uuid is not None:
            if self.chi_hat_uuid not in observations:
                raise KeyError(
                    f"chi_hat is read from the {self.chi_hat_uuid!r} observation, which is missing: build the "
                    "environments' config with cm2_habitat.evaluation.eval_config (or data.collect."
                    "collection_config), or set cm2.segmenter.runs_in=main"
                )
            # A copy: batch_obs refills the same buffers every step, and collection keeps these maps.
            chi = observations[self.chi_hat_uuid].to(self.device, torch.uint8, copy=True)
        else:
            chi = segmented_chi_hat(
                self.segmenter,
                self.projector,
                observations[RGB].to(self.device),
                depth,
                points,
                self.segmenter_downsample,
                self.projection,
            )
        return {"occupancy_input": occupancy, "semantic_projection": chi}


def start_heatmaps(pose: np.ndarray | torch.Tensor, geometry: MapGeometry) -> torch.Tensor:
    """P^0 for relative poses (..., 3) (the agent's pose in the episode-start frame): (..., 1, u, v) float, on
    the poses' device."""
    device = pose.device if isinstance(pose, torch.Tensor) else torch.device("cpu")
    shape = tuple(pose.shape[:-1])
    if isinstance(pose, torch.Tensor):
        pose = pose.detach().cpu()
    poses = np.asarray(pose, dtype=np.float64).reshape(-1, 3)
    heatmaps = [start_heatmap(world_to_local(np.zeros(2), p[:2], float(p[2])), geometry) for p in poses]
    return torch.stack(heatmaps).reshape(*shape, *heatmaps[0].shape).to(device)


def model_inputs(
    maps: Mapping[str, torch.Tensor], pose: torch.Tensor, geometry: MapGeometry, variant: str
) -> dict[str, torch.Tensor]:
    """uint8 maps + relative poses -> the float tensors CM2 takes, batched (B, ...) or one sample.

    maps: "occupancy_input" (..., 3, S, S) quantized probabilities and "semantic_projection" chi_hat for
    ``cm2``, (..., S, S) class ids (one-hot here) or (..., 27, S, S) quantized class histograms (the authors'
    rule; de-quantized here) (:mod:`cm2_habitat.models.inputs`); "gt_semantic" (..., S, S) ground-truth class
    ids for ``cm2_gt``. pose: (..., 3) the agent's pose in the episode-start frame. Returns "occupancy_input"
    (..., 3, S, S) and "semantic_projection" (..., 27, S, S) (cm2) or "semantic_map_gt" (..., S, S) int64 class
    ids (cm2_gt), and "start_heatmap" (..., 1, u, v).
    """
    out: dict[str, torch.Tensor] = {}
    if variant == "cm2":
        out["occupancy_input"] = dense_occupancy(maps["occupancy_input"])
        out["semantic_projection"] = dense_semantic_projection(
            maps["semantic_projection"], out["occupancy_input"].dim()
        )
    else:
        if maps.get("gt_semantic") is None:
            raise KeyError(
                f"cm2_gt needs the ground-truth semantic map (the {GT_SEMANTIC_MAP!r} observation)"
            )
        # Class ids: the model's map encoder convolves their one-hot maps without building them.
        out["semantic_map_gt"] = class_ids(maps["gt_semantic"])
    out["start_heatmap"] = start_heatmaps(pose, geometry)
    return out


__all__ = [
    "CAMERA_UUIDS",
    "DEPTH",
    "GT_OCCUPANCY_MAP",
    "GT_SEMANTIC_MAP",
    "INSTRUCTION",
    "POLICY_SENSORS",
    "PROJECTED_SEMANTICS",
    "REFERENCE_WAYPOINTS",
    "RELATIVE_POSE",
    "RGB",
    "SEGMENTED_SEMANTICS",
    "SEGMENTER_PLACES",
    "SEMANTIC",
    "SEMANTIC_FRAME",
    "ObservationMapper",
    "authors_chi_hat",
    "camera_of",
    "chi_hat_observation",
    "keep_observations",
    "load_configured_segmenter",
    "load_segmenter",
    "main_process_segmenter",
    "model_inputs",
    "policy_observations",
    "projection_rule",
    "quantize",
    "segment_logits",
    "segmented_chi_hat",
    "segmenter_runs_in_env_workers",
    "start_heatmaps",
]
