"""Kinematic anchors: what the position heads are relative to under ``ModelConfig.anchor``.

Each agent's motion at ``T_h - 1`` is its last observed step (``p[T_h-1] - p[T_h-2]``, in its
own frame), so no step length is needed and the anchors work at any frequency (AV2 10 Hz,
ETH/UCY 2.5 Hz). A hypothesis ``(speed scale s, turn phi)`` rolls that step out at constant
speed ``s * |step|`` while the heading turns at a constant rate, by ``phi`` radians over the
whole horizon (`imr.geometry.turn_rollout`, the exact integral of constant-turn-rate motion).

A still last step (``|step| < min_step``, ``ModelConfig.anchor_min_step``; off by default) is
replaced by ``min_step`` metres along the agent's heading (`anchor_step_local`): otherwise every
hypothesis is a multiple of a zero step and all K anchors sit on the current position, which
is common for ETH/UCY pedestrians at 2.5 Hz. A causal average over the last observed steps
does not help them (they are still for the whole history), so the floor, not an average, is
what keeps the anchors apart (the counts are in docs/results.md, section 5). The
rest hypotheses (speed scale 0 and 0.25) still cover standing on; the heading is the reader's,
held from the last moving step, so the floor is causal and rotates with the scene.

`HYPOTHESES` lists them in world order; the first six are the constant-turn-rate baseline's
(`imr.inference.baselines.MULTI_HYPOTHESES`, whose yaw rates over AV2's 6 s give the turns here) so that
``anchor: kinematic`` starts where the ``cv_multi`` baseline is. Up to 20 worlds (ETH/UCY's K).
"""

from __future__ import annotations

from typing import Sequence

import torch

from imr.batch import Batch
from imr.constants import AV2_FREQ_HZ, NUM_KINEMATIC_ANCHORS
from imr.geometry import rotate, turn_rollout
from imr.model.lanes import LaneCache, lane_hypotheses

# (speed scale, turn over the horizon [rad]) per world
HYPOTHESES: tuple[tuple[float, float], ...] = (
    (1.0, 0.0), (0.5, 0.0), (0.8, 1.5), (0.8, -1.5), (1.3, 0.0), (0.0, 0.0),  # = cv_multi at 6 s
    (1.0, 0.6), (1.0, -0.6), (0.6, 0.75), (0.6, -0.75), (1.15, 0.3), (1.15, -0.3),
    (0.25, 0.0), (0.8, 0.0), (1.0, 1.1), (1.0, -1.1), (0.4, 1.5), (0.4, -1.5), (1.6, 0.0), (1.3, 0.5),
)
assert len(HYPOTHESES) == NUM_KINEMATIC_ANCHORS, "update imr.constants.NUM_KINEMATIC_ANCHORS"


def world_turns(num_modes: int) -> tuple[float, ...]:
    """The ``world_frames: fan`` turn of each of the first ``num_modes`` worlds, radians: half
    the total turn of its hypothesis, the direction of the chord of that constant-turn-rate
    arc (its end point seen from the start)."""
    if num_modes > len(HYPOTHESES):
        raise ValueError(f"world_turns: {len(HYPOTHESES)} hypotheses; num_modes={num_modes}")
    return tuple(turn / 2 for _, turn in HYPOTHESES[:num_modes])


def last_step_local(batch: Batch) -> torch.Tensor:
    """``[B, A, 2]``: each agent's last observed step T_h-2 -> T_h-1 in its own frame (origin at
    T_h-1, x along its heading); zero where either step is missing or the agent is padding."""
    p, v = batch.agent_position, batch.agent_valid  # [B, A, T_h, 2], [B, A, T_h]
    if p.shape[2] < 2:
        return p.new_zeros(*p.shape[:2], 2)
    ok = v[:, :, -1] & v[:, :, -2] & batch.agent_mask  # [B, A]
    step = torch.where(ok[..., None], p[:, :, -1] - p[:, :, -2], torch.zeros_like(p[:, :, -1]))
    theta = torch.where(ok, batch.agent_theta, torch.zeros_like(batch.agent_theta))
    return rotate(step, -theta)


def anchor_step_local(batch: Batch, min_step: float = 0.0) -> torch.Tensor:
    """``[B, A, 2]``: `last_step_local`, with a step shorter than ``min_step`` metres (> 0) replaced
    by ``(min_step, 0)``, i.e. ``min_step`` along the agent's heading (a missing step counts as
    still); padding stays zero."""
    step = last_step_local(batch)  # [B, A, 2]
    if min_step <= 0:
        return step
    still = (step.norm(dim=-1) < min_step) & batch.agent_mask  # [B, A]
    floor = torch.zeros_like(step)
    floor[..., 0] = min_step
    return torch.where(still[..., None], floor, step)


def anchor_trajectories(batch: Batch, kind: str, num_modes: int, num_future: int, min_step: float = 0.0,
                        hypotheses: Sequence[tuple[float, float]] | None = None,
                        lane_cache: LaneCache | None = None) -> torch.Tensor:
    """``[B, A, K, T_f, 2]`` agent-frame anchors of ``kind`` ``kinematic`` (the first K of
    ``hypotheses``, `HYPOTHESES` if None or empty) or ``lane``
    (`imr.model.lanes.lane_hypotheses` over the kinematic ones: a road vehicle's first worlds
    follow its lane-graph paths), in the dtype of
    ``batch.agent_position``; ``min_step`` as `anchor_step_local`; ``lane_cache`` (``lane``
    only) reuses scenes' lane searches (`imr.model.lanes.LaneCache`). Translation- and
    rotation-invariant."""
    step = anchor_step_local(batch, min_step)  # [B, A, 2]
    if kind not in ("kinematic", "lane"):
        raise ValueError(f"unknown anchor {kind!r}: use kinematic or lane (or model.anchor none)")
    hypotheses = hypotheses or HYPOTHESES
    if num_modes > len(hypotheses):
        raise ValueError(f"anchor 'kinematic' has {len(hypotheses)} hypotheses; num_modes={num_modes}")
    hyp = torch.tensor(tuple(hypotheses)[:num_modes], dtype=torch.float64)  # [K, 2]
    # turn_rollout takes a yaw rate per step of length dt = 1 (the step is in metres per step)
    loc = turn_rollout(step, hyp[:, 0], hyp[:, 1] / num_future, num_future, 1.0)  # [B, A, K, T_f, 2]
    if kind == "lane":  # road vehicles' first worlds follow the lane graph (AV2-format maps, 10 Hz)
        loc, _ = lane_hypotheses(batch, loc, num_future, 1.0 / AV2_FREQ_HZ, cache=lane_cache)
    return loc.to(batch.agent_position.dtype)
