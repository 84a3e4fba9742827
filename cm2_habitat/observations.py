"""Observations -> CM2's inputs: the observation uuids, the per-environment mapping state, the segmenter, and the
one transform from maps (live or stored) to the float tensors the model takes.

Data flows one way: simulator observations (depth, RGB, ``relative_pose``, ``instruction_tokens``) ->
:class:`ObservationMapper` (ground projection, per-environment :class:`~habitat_extensions.task.mapping.GlobalMap`,
egocentric crop, segmenter chi_hat; uint8 maps, what the sample store keeps) -> :func:`model_inputs`. The policy
calls it on live maps and the training dataset on stored ones, so training and navigation see identical inputs.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from cm2_habitat.models import RGBSegmentationUNet
from cm2_habitat.models.inference import prepare_for_inference
from cm2_habitat.models.targets import start_heatmap
from habitat_extensions.conventions import MapGeometry, world_to_local
from habitat_extensions.semantics import CM2_CLASS_ID, NUM_CM2_CLASSES
from habitat_extensions.task.mapping import CameraIntrinsics, GlobalMap, GroundProjector

# Observation uuids (habitat's stock sensors and habitat_extensions.task.sensors).
RGB, DEPTH = "rgb", "depth"
RELATIVE_POSE = "relative_pose"
INSTRUCTION = "instruction_tokens"
PROJECTED_SEMANTICS = "projected_semantics"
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


def policy_observations(variant: str, use_gt_semantics: bool) -> tuple[set[str], set[str]]:
    """(lab sensor uuids, camera uuids) the policy of ``variant`` reads: depth for the occupancy map always;
    CM2 its chi_hat source (RGB for the segmenter, or the semantic camera through ``projected_semantics``);
    CM2-GT the ground-truth map and no chi_hat at all. What evaluation renders and ships from its workers."""
    lab, cameras = set(POLICY_SENSORS), {DEPTH}
    if variant == "cm2_gt":
        lab.add(GT_SEMANTIC_MAP)
    elif use_gt_semantics:
        lab.add(PROJECTED_SEMANTICS)
        cameras.add(SEMANTIC)
    else:
        cameras.add(RGB)
    return lab, cameras


def camera_of(config: Any) -> CameraIntrinsics:
    """The depth camera's intrinsics (the projection's camera) of a full habitat config."""
    return CameraIntrinsics.from_sensor_config(
        config.habitat.simulator.agents.main_agent.sim_sensors.depth_sensor
    )


def quantize(probs: torch.Tensor) -> torch.Tensor:
    """Probabilities -> uint8 (how the store keeps them); the model always sees the de-quantized values."""
    return (probs.clamp(0, 1) * 255.0).round().to(torch.uint8)


def load_segmenter(cm2_cfg: Any, device: torch.device) -> RGBSegmentationUNet:
    """The pretrained RGB segmenter named by ``cm2.segmenter.checkpoint`` (clear error when missing/bad)."""
    path = cm2_cfg.segmenter.checkpoint
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"segmenter checkpoint {path!r} (cm2.segmenter.checkpoint) does not exist: run the segmenter stage "
            "(--config-name=rgb_segmentation) first, or set cm2.segmenter.use_gt_semantics=True"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
        net = RGBSegmentationUNet(use_depth=bool(state["use_depth"]), widths=tuple(state["widths"]))
        net.load_state_dict(state["state_dict"])
    except Exception as err:
        raise ValueError(
            f"segmenter checkpoint {path!r} (cm2.segmenter.checkpoint) is unusable: {err}"
        ) from err
    return prepare_for_inference(net.to(device), cm2_cfg.eval.precision, "cm2.eval.precision")


def segment(
    segmenter: RGBSegmentationUNet, rgb: torch.Tensor, depth_m: torch.Tensor, downsample: int = 1
) -> torch.Tensor:
    """Per-pixel class probabilities (B, 27, H, W) from RGB (B, H, W, 3) uint8 (and depth (B, 1, H, W) m)."""
    image = rgb.permute(0, 3, 1, 2).float() / 255.0
    if segmenter.use_depth:
        image = torch.cat([image, depth_m], dim=1)
    size = image.shape[-2:]
    if downsample > 1:
        image = F.interpolate(image, scale_factor=1.0 / downsample, mode="bilinear", align_corners=False)
    logits = segmenter(image)
    if downsample > 1:
        # The net's logits are channels-last; upsampled and softmaxed in that layout they cost ~2.5x more on
        # the CPU (softmax over the class dim converts the full-size tensor). Same bits with bf16 weights;
        # float32 logits differ by rounding (<= 3e-8 in a probability: the two upsampling kernels).
        logits = F.interpolate(logits.contiguous(), size=size, mode="bilinear", align_corners=False)
    return logits.softmax(dim=1)


class ObservationMapper:
    """Per-environment mapping state and the map inputs of CM2 for one batch of observations."""

    def __init__(
        self,
        num_envs: int,
        camera: CameraIntrinsics,
        geometry: MapGeometry,
        segmenter: RGBSegmentationUNet | None,
        use_gt_semantics: bool,
        device: torch.device,
        global_size: int | None = None,
        segmenter_downsample: int = 1,
        semantic_projection: bool = True,
    ) -> None:
        self.geometry, self.device = geometry, device
        # False (CM2-GT, whose input is the ground-truth map): no chi_hat, no segmenter.
        self.semantic_projection = semantic_projection
        self.projector = GroundProjector(camera, geometry, device=device)
        # Large enough for a 500-step episode (125 m of travel is unlikely; VLN-CE paths are ~10 m).
        self.global_map = GlobalMap(
            num_envs,
            size=global_size or 4 * geometry.size,
            cell_size=geometry.cell_size,
            egocentric=geometry,
            device=device,
        )
        self.segmenter, self.use_gt_semantics = segmenter, use_gt_semantics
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
        accumulated occupancy and (unless built without) "semantic_projection" (B, S, S) chi_hat class ids of
        this frame."""
        if reset.any():
            self.global_map.reset(torch.nonzero(reset).flatten().tolist())
        depth = observations[DEPTH].to(self.device).float().permute(0, 3, 1, 2)  # (B, 1, H, W)
        pose = observations[RELATIVE_POSE].to(self.device).float()
        points = self.projector.points(depth)
        self.global_map.update(self.projector.occupancy_from_points(points).ids, pose)
        occupancy = quantize(self.global_map.egocentric_crop(pose, self.geometry.size).probs)
        if not self.semantic_projection:
            return {"occupancy_input": occupancy}
        if self.use_gt_semantics or self.segmenter is None:
            if PROJECTED_SEMANTICS not in observations:
                raise KeyError(f"no segmenter and no {PROJECTED_SEMANTICS!r} observation for chi_hat")
            chi = observations[PROJECTED_SEMANTICS].to(self.device).to(torch.uint8)
        else:
            probs = segment(
                self.segmenter,
                observations[RGB].to(self.device),
                self.projector.camera.metric_depth(depth),
                self.segmenter_downsample,
            )
            chi = self.projector.project_labels(probs, NUM_CM2_CLASSES, points, free_class=FREE_SPACE).ids
        return {"occupancy_input": occupancy, "semantic_projection": chi}


def _one_hot(ids: torch.Tensor) -> torch.Tensor:
    """Class ids (..., S, S) -> one-hot float (..., 27, S, S) (a scatter: 5x cheaper than F.one_hot + movedim)."""
    out = torch.zeros(*ids.shape[:-2], NUM_CM2_CLASSES, *ids.shape[-2:], device=ids.device)
    return out.scatter_(-3, ids.long().unsqueeze(-3), 1.0)


def model_inputs(
    maps: Mapping[str, torch.Tensor], pose: torch.Tensor, geometry: MapGeometry, variant: str
) -> dict[str, torch.Tensor]:
    """uint8 maps + relative poses -> the float tensors CM2 takes, batched (B, ...) or one sample.

    maps: "occupancy_input" (..., 3, S, S) quantized probabilities and "semantic_projection" (..., S, S) chi_hat
    class ids for ``cm2``; "gt_semantic" (..., S, S) ground-truth class ids for ``cm2_gt``. pose: (..., 3) the
    agent's pose in the episode-start frame. Returns "occupancy_input" (..., 3, S, S) and "semantic_projection"
    (..., 27, S, S) (cm2) or "semantic_map_gt" (..., 27, S, S) (cm2_gt), and "start_heatmap" (..., 1, u, v).
    """
    out: dict[str, torch.Tensor] = {}
    if variant == "cm2":
        out["occupancy_input"] = maps["occupancy_input"].float() / 255.0
        out["semantic_projection"] = _one_hot(maps["semantic_projection"])
    else:
        if maps.get("gt_semantic") is None:
            raise KeyError(
                f"cm2_gt needs the ground-truth semantic map (the {GT_SEMANTIC_MAP!r} observation)"
            )
        out["semantic_map_gt"] = _one_hot(maps["gt_semantic"])
    poses = pose.detach().cpu().double().numpy().reshape(-1, 3)
    heatmaps = [start_heatmap(world_to_local(np.zeros(2), p[:2], float(p[2])), geometry) for p in poses]
    out["start_heatmap"] = torch.stack(heatmaps).reshape(*pose.shape[:-1], *heatmaps[0].shape).to(pose.device)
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
    "SEMANTIC",
    "SEMANTIC_FRAME",
    "ObservationMapper",
    "camera_of",
    "load_segmenter",
    "model_inputs",
    "policy_observations",
    "quantize",
    "segment",
]
