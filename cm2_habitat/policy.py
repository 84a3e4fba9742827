"""The CM2 navigation policy: observations -> maps -> CM2 -> waypoints -> controller -> actions.

Simulator observations go through :class:`~cm2_habitat.observations.ObservationMapper` (ground projection,
per-environment global map, egocentric crop, chi_hat from the segmenter or from the workers' ``segmented_semantics``
/ ``projected_semantics``) and :func:`~cm2_habitat.observations.model_inputs`
(the transform the training dataset uses too) into :class:`~cm2_habitat.models.CM2`; its decoded waypoints (mode +
confidence) go to :class:`~cm2_habitat.controller.WaypointController`, which chooses the actions. Per-environment
episode state (global map, encoded instruction, collision marks) is reset where habitat's not-done mask is False.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from habitat_baselines.common.baseline_registry import baseline_registry
from habitat_baselines.rl.ppo.policy import Policy
from torch import nn

from cm2_habitat.checkpoints import checkpoint_geometry, load_checkpoint_file, load_weights
from cm2_habitat.configs import check_geometry, model_config
from cm2_habitat.controller import DDPPOLocalPolicy, WaypointController
from cm2_habitat.models import CM2, RGBSegmentationUNet, decode_waypoints
from cm2_habitat.models.inference import prepare_for_inference
from cm2_habitat.observations import (
    DEPTH,
    GT_SEMANTIC_MAP,
    INSTRUCTION,
    RELATIVE_POSE,
    ObservationMapper,
    camera_of,
    chi_hat_observation,
    main_process_segmenter,
    model_inputs,
    projection_rule,
)
from cm2_habitat.planner import FMMPlanner, PlannerConfig
from habitat_extensions.conventions import Action, Occupancy, local_to_world, world_to_local
from habitat_extensions.task.mapping import CameraIntrinsics
from habitat_extensions.task.poses import pose_from_position_rotation


@dataclass
class PolicyOutput:
    actions: torch.Tensor  # (B,) int64
    waypoints_episode_xz: np.ndarray  # (B, k, 2) predicted waypoints in the episode-start frame
    waypoints_local_xz: np.ndarray  # (B, k, 2) agent-local
    confidence: np.ndarray  # (B, k)
    goal_index: np.ndarray  # (B,) zeta
    extras: dict[str, Any] = field(default_factory=dict)


@baseline_registry.register_policy
class CM2Policy(nn.Module, Policy):
    """CM2 + segmenter + controller for B environments (habitat-baselines policy registry name "CM2Policy").

    Stateless across episodes apart from the mapping state; no recurrent hidden state (the paper's model is
    temporally independent), so habitat's ``rnn_hidden_states`` / ``prev_actions`` are ignored.
    """

    def __init__(
        self,
        cm2_cfg: Any,
        model: CM2,
        camera: CameraIntrinsics,
        num_envs: int,
        segmenter: RGBSegmentationUNet | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        nn.Module.__init__(self)
        Policy.__init__(self, None)
        self.cfg, self.model = cm2_cfg, model
        self.device = torch.device(device)
        self.geometry = model.config.geometry
        self.variant = model.config.variant
        self.num_envs = num_envs
        self.mapper = ObservationMapper(
            num_envs,
            camera,
            self.geometry,
            segmenter,
            chi_hat_observation(cm2_cfg),
            self.device,
            segmenter_downsample=int(cm2_cfg.segmenter.input_downsample),
            semantic_projection=self.variant == "cm2",
            projection=projection_rule(cm2_cfg),
        )
        c = cm2_cfg.controller
        local_policy = None
        if c.local_policy == "ddppo":
            local_policy = DDPPOLocalPolicy(c.ddppo_checkpoint, num_envs, self.device)
        elif c.local_policy != "fmm":
            raise ValueError(f"cm2.controller.local_policy must be 'fmm' or 'ddppo', got {c.local_policy!r}")
        planner = FMMPlanner(
            PlannerConfig(obstacle_inflation_m=c.obstacle_inflation_m, goal_radius_m=c.waypoint_reached_m),
            self.geometry,
        )
        self.controller = WaypointController(
            c.tau,
            c.gamma,
            planner,
            self.geometry,
            local_policy,
            skip_unconfident_goal=c.skip_unconfident_goal,
        )
        self.local_policy = local_policy
        self._features: torch.Tensor | None = None
        self._mask: torch.Tensor | None = None
        self._collisions: list[list[np.ndarray]] = [[] for _ in range(num_envs)]
        self._last: list[tuple[np.ndarray, int] | None] = [None] * num_envs

    @classmethod
    def from_config(
        cls, config: Any, observation_space: Any = None, action_space: Any = None, **kwargs: Any
    ) -> CM2Policy:
        """Build from a full habitat config; weights come from :meth:`load_checkpoint`."""
        device = kwargs.get("device", "cpu")
        model = CM2(model_config(config.cm2)).to(device).eval()
        segmenter = main_process_segmenter(config.cm2, torch.device(device))
        return cls(
            config.cm2,
            model,
            camera_of(config),
            kwargs.get("num_envs", config.habitat_baselines.num_environments),
            segmenter,
            device,
        )

    def load_checkpoint(self, path: str, checkpoint: dict | None = None) -> dict:
        """Load a checkpoint's weights (its map geometry must be this model's), then prepare for inference.
        ``checkpoint``: the file's contents when already loaded (:func:`load_checkpoint_file`)."""
        if checkpoint is None:
            checkpoint = load_checkpoint_file(path)
        check_geometry(
            checkpoint_geometry(checkpoint),
            self.geometry,
            f"checkpoint {path!r}",
            "this config's (cm2.model)",
        )
        load_weights(self.model, checkpoint, path)
        # BatchNorm folding + channels_last (+ bf16 where fast): the policy never trains.
        prepare_for_inference(self.model, self.cfg.eval.precision, "cm2.eval.precision")
        return checkpoint

    def pause(self, keep: list[int]) -> None:
        """Drop the state of paused environments (habitat's VectorEnv.pause_at), keeping ``keep`` in order."""
        self.mapper.keep(keep)
        if self._features is not None:
            self._features, self._mask = self._features[keep], self._mask[keep]
        self._collisions = [self._collisions[i] for i in keep]
        self._last = [self._last[i] for i in keep]
        if self.local_policy is not None:
            lp = self.local_policy
            lp.hidden, lp.prev_actions, lp.not_done = (
                lp.hidden[keep],
                lp.prev_actions[keep],
                lp.not_done[keep],
            )
        self.num_envs = len(keep)

    @torch.no_grad()
    def _encode(self, tokens: torch.Tensor, reset: torch.Tensor) -> None:
        ids, mask = tokens[:, 0].long(), tokens[:, 1].long()
        if (
            self._features is None
            or self._features.shape[0] != ids.shape[0]
            or self._features.shape[1] != ids.shape[1]
        ):
            reset = torch.ones_like(reset)
            self._features = torch.zeros(
                ids.shape[0], ids.shape[1], self.model.config.feature_dim, device=self.device
            )
            self._mask = torch.zeros(ids.shape[0], ids.shape[1], dtype=torch.bool, device=self.device)
        rows = torch.nonzero(reset).flatten()
        if len(rows):
            features, mask_b = self.model.encode_instruction(ids[rows], mask[rows])
            self._features[rows], self._mask[rows] = features.float(), mask_b  # bf16 under eval.precision

    def _obstacles(
        self, i: int, occupancy_u8: torch.Tensor, occupied_prob: torch.Tensor | None, pose: np.ndarray
    ) -> np.ndarray:
        occ = occupancy_u8.float() / 255.0  # (3, S, S)
        observed_occupied = (occ[1] > occ[2]) & (occ[0] < 0.5)
        obstacles = observed_occupied.cpu().numpy()
        if occupied_prob is not None:
            # Void at least as probable as either class: [1, 0, 0] (plugin rule) or uniform (authors' rule).
            unobserved = ((occ[0] >= occ[1]) & (occ[0] >= occ[2])).cpu().numpy()
            obstacles |= unobserved & (
                occupied_prob.cpu().numpy() > self.cfg.controller.predicted_occupied_threshold
            )
        if self._collisions[i]:
            local = world_to_local(np.stack(self._collisions[i]), pose[:2], float(pose[2]))
            rows, cols = self.geometry.local_to_cell(local[:, 0], local[:, 1])
            s = self.geometry.size
            for r, c in zip(np.floor(rows).astype(int), np.floor(cols).astype(int)):
                obstacles[max(r - 1, 0) : min(r + 2, s), max(c - 1, 0) : min(c + 2, s)] = True
        return obstacles

    @torch.no_grad()
    def act(
        self,
        observations: dict[str, torch.Tensor],
        rnn_hidden_states: Any = None,
        prev_actions: Any = None,
        masks: torch.Tensor | None = None,
        deterministic: bool = True,
    ) -> PolicyOutput:
        """observations: batched (``habitat_baselines.utils.common.batch_obs``); masks: habitat's (B, 1) not-done
        masks (False at the first step of an episode, which resets that environment's state)."""
        if masks is None:
            raise ValueError("CM2Policy.act needs the not-done masks (False on an episode's first step)")
        reset = ~masks.reshape(-1).bool().to(self.device)
        pose_t = observations[RELATIVE_POSE].to(self.device).float()
        poses = pose_t.cpu().double().numpy()
        for i in torch.nonzero(reset).flatten().tolist():
            self._collisions[i], self._last[i] = [], None
            if self.local_policy is not None:
                self.local_policy.reset(i)
        self._encode(observations[INSTRUCTION].to(self.device), reset)
        maps = self.mapper.step(observations, reset)
        gt = observations.get(GT_SEMANTIC_MAP)
        batch = model_inputs(
            {**maps, "gt_semantic": None if gt is None else gt.to(self.device)},
            pose_t,
            self.geometry,
            self.variant,
        )
        batch["instruction_features"], batch["instruction_mask"] = self._features, self._mask
        outputs = self.model(batch)
        decoded = decode_waypoints(outputs["waypoint_heatmaps"], self.geometry)
        local = decoded.local_xz.cpu().double().numpy()
        confidence = decoded.confidence.cpu().double().numpy()
        occupied_prob = None
        if "occupancy_logits" in outputs and self.cfg.controller.use_predicted_occupancy:
            occupied_prob = outputs["occupancy_logits"].softmax(1)[:, int(Occupancy.OCCUPIED)]
        depth_np = observations[DEPTH].cpu().numpy() if self.local_policy is not None else None
        actions, zetas = [], []
        for i in range(poses.shape[0]):
            # A forward step that did not move the agent: remember an obstacle just ahead of where it stood.
            if self._last[i] is not None and self._last[i][1] == int(Action.MOVE_FORWARD):
                prev = self._last[i][0]
                if np.linalg.norm(poses[i, :2] - prev[:2]) < 0.05:
                    ahead = local_to_world(np.array([0.0, -0.2]), prev[:2], float(prev[2]))
                    self._collisions[i].append(ahead)
            obstacles = self._obstacles(
                i, maps["occupancy_input"][i], None if occupied_prob is None else occupied_prob[i], poses[i]
            )
            depth_i = None
            if depth_np is not None:
                depth_i = self.mapper.projector.camera.metric_depth(
                    torch.as_tensor(depth_np[i, ..., 0])
                ).numpy()
            previous = None if self._last[i] is None else self._last[i][1]
            out = self.controller.act(
                local[i], confidence[i], obstacles, depth_i, env_index=i, previous_action=previous
            )
            actions.append(out.action)
            zetas.append(out.goal_index)
            self._last[i] = (poses[i].copy(), out.action)
        episode_xz = np.stack(
            [local_to_world(local[i], poses[i, :2], float(poses[i, 2])) for i in range(poses.shape[0])]
        )
        extras = {"maps": maps, "outputs": outputs, "decoded": decoded}
        return PolicyOutput(
            torch.tensor(actions, dtype=torch.long), episode_xz, local, confidence, np.array(zetas), extras
        )


def episode_to_world_xyz(
    points_episode_xz: np.ndarray, start_position: Any, start_rotation: Any
) -> np.ndarray:
    """Episode-frame (k, 2) points -> world (k, 3) at the start height (what the PCW measure reads)."""
    origin = pose_from_position_rotation(start_position, start_rotation)
    xz = local_to_world(points_episode_xz, origin[:2], float(origin[2]))
    y = np.full((xz.shape[0], 1), float(start_position[1]))
    return np.concatenate([xz[:, :1], y, xz[:, 1:]], axis=1)


__all__ = ["CM2Policy", "PolicyOutput", "episode_to_world_xyz"]
