"""`Batch` (model input) and `Prediction` (model output): the contract between the data
layer, the model, the loss and everything downstream.

Symbols: ``B`` scenes, ``A`` agents (padded), ``T_h`` history steps, ``T_f`` future steps,
``P`` polygons (padded), ``V`` point vectors per polygon (padded), ``K`` worlds,
``I`` decoder iterations returned.

Frames:
- *scene frame*: the global city frame translated by ``origin [B, 2]`` (no rotation), in
  float32; every model input is in it. The model only uses relative quantities, so the
  choice of origin does not change its outputs.
- *agent frame*: origin at the agent's position at ``t = T_h - 1``, x-axis along its heading
  there; ``agent_origin`` / ``agent_theta`` give it in the global frame, in float64 so that
  local <-> global round trips are exact to well below a millimetre. Targets and
  predictions are in agent frames.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch


@dataclass
class Batch:
    """Padded scenes as torch tensors. Masks are ``*_valid`` / ``*_mask``, True = present."""

    scenario_id: list[str]  # [B]
    city: list[str]  # [B]
    track_id: list[list[str]]  # [B][A_b] real agents only, in the order of the A axis
    origin: torch.Tensor  # [B, 2] float64, global position of the scene frame's origin
    # agents (inputs: history only)
    agent_position: torch.Tensor  # [B, A, T_h, 2] float32, scene frame
    agent_heading: torch.Tensor  # [B, A, T_h] float32
    agent_velocity: torch.Tensor  # [B, A, T_h, 2] float32
    agent_valid: torch.Tensor  # [B, A, T_h] bool
    agent_type: torch.Tensor  # [B, A] int64, constants.ObjectType
    agent_category: torch.Tensor  # [B, A] int64, constants.TrackCategory
    agent_mask: torch.Tensor  # [B, A] bool, a real (non-padding) agent
    agent_origin: torch.Tensor  # [B, A, 2] float64, global, agent frame origin (t = T_h - 1)
    agent_theta: torch.Tensor  # [B, A] float64, agent frame heading
    # targets
    target: torch.Tensor  # [B, A, T_f, 2] float32, agent frame
    target_valid: torch.Tensor  # [B, A, T_f] bool
    predict_mask: torch.Tensor  # [B, A] bool, valid at T_h - 1 and (train/val) >= 1 valid future step
    score_mask: torch.Tensor  # [B, A] bool, predicted and category SCORED or FOCAL
    focal_index: torch.Tensor  # [B] int64, -1 if the scene has no focal track
    av_index: torch.Tensor  # [B] int64, -1 if none
    # map
    polygon_position: torch.Tensor  # [B, P, 2] float32, scene frame
    polygon_orientation: torch.Tensor  # [B, P] float32
    polygon_type: torch.Tensor  # [B, P] int64, constants.PolygonType
    polygon_is_intersection: torch.Tensor  # [B, P] int64, constants.IntersectionFlag
    polygon_valid: torch.Tensor  # [B, P] bool
    polygon_relation: torch.Tensor  # [B, P, P] int64, constants.PolygonRelation of j seen from i
    point_position: torch.Tensor  # [B, P, V, 2] float32, scene frame
    point_orientation: torch.Tensor  # [B, P, V] float32
    point_magnitude: torch.Tensor  # [B, P, V] float32
    point_type: torch.Tensor  # [B, P, V] int64, constants.PointType
    point_side: torch.Tensor  # [B, P, V] int64, constants.PointSide
    point_valid: torch.Tensor  # [B, P, V] bool

    @property
    def num_scenes(self) -> int:
        return len(self.scenario_id)

    @property
    def num_history(self) -> int:
        return int(self.agent_position.shape[2])

    @property
    def num_future(self) -> int:
        return int(self.target.shape[2])

    def to(self, device: torch.device | str, non_blocking: bool = False) -> "Batch":
        """The same batch with every tensor on ``device``."""
        moved = {
            f.name: getattr(self, f.name).to(device, non_blocking=non_blocking)
            for f in fields(self)
            if isinstance(getattr(self, f.name), torch.Tensor)
        }
        return replace(self, **moved)


@dataclass
class Prediction:
    """Model output: every decoder iteration's trajectories, plus world and mode scores."""

    loc: torch.Tensor  # [I, B, A, K, T_f, 2] agent-frame positions; loc[-1] is the final output
    scale: torch.Tensor  # [I, B, A, K, T_f, 2] Laplace scales (> 0)
    world_logits: torch.Tensor  # [B, K] joint (multi-agent) world scores
    mode_logits: torch.Tensor  # [B, A, K] marginal (single-agent) mode scores

    @property
    def num_iterations(self) -> int:
        return int(self.loc.shape[0])
