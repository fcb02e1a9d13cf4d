"""`Batch`es and `Prediction`s for tests, and whole-scene transforms of them.

`random_batch` builds agents driving smooth arcs (heading along velocity) over a small map of
straight polygons with left/right/centre point vectors; `transform_batch` rotates and
translates every scene-frame quantity; `pad_batch` appends masked agents / polygons / points
filled with garbage. `stub_batch` / `stub_prediction` wrap hand-made targets and outputs for
loss and metric tests: only the target side is meaningful, history and map are empty stubs.
"""

from __future__ import annotations

import math
from dataclasses import replace

import torch

from imr.batch import Batch, Prediction
from imr.constants import (
    NUM_OBJECT_TYPES, NUM_POINT_TYPES, NUM_POLYGON_RELATIONS, NUM_POLYGON_TYPES, PointSide,
    TrackCategory,
)
from imr.geometry import rotate, wrap_angle

STUB_HISTORY_STEPS = 2  # T_h of `stub_batch`: its history is never read by loss or metrics


def random_batch(b: int = 2, a: int = 5, p: int = 6, v: int = 4, t_h: int = 8, t_f: int = 6,
                 seed: int = 0, dtype: torch.dtype = torch.float32, extent: float = 30.0
                 ) -> Batch:
    """``b`` scenes of ``a`` agents and ``p`` polygons of ``v`` point vectors, in ``extent`` m."""
    g = torch.Generator().manual_seed(seed)

    def rand(*shape):
        return torch.rand(*shape, generator=g, dtype=torch.float64)

    # agents: start pose, speed, yaw rate -> smooth arcs at 10 Hz
    start = (rand(b, a, 2) - 0.5) * extent
    yaw0 = (rand(b, a) - 0.5) * 2 * math.pi
    speed = rand(b, a) * 8.0
    # yaw rates bounded away from 0 and heading noise: a previous position is never exactly
    # behind (azimuth +-pi), where QCNet's raw-angle Fourier feature jumps by 2 pi and
    # rounding after a rotation could pick either side
    yaw_rate = (0.1 + rand(b, a) * 0.3) * torch.where(rand(b, a) > 0.5, 1.0, -1.0)
    dt = 0.1
    steps = torch.arange(t_h + t_f, dtype=torch.float64)
    yaw = yaw0.unsqueeze(-1) + yaw_rate.unsqueeze(-1) * steps * dt  # [B, A, T]
    vel = speed[..., None, None] * torch.stack([yaw.cos(), yaw.sin()], -1)
    pos = start.unsqueeze(2) + torch.cumsum(vel * dt, dim=2) - vel * dt  # moves along yaw(t-1)
    yaw = yaw + (rand(b, a, t_h + t_f) - 0.5) * 0.1
    valid = torch.ones(b, a, t_h, dtype=torch.bool)
    valid[:, -1, : t_h // 2] = False  # one late-appearing track per scene
    valid[:, 0, 1] = False  # a gap
    agent_mask = torch.ones(b, a, dtype=torch.bool)
    hist = valid.unsqueeze(-1)
    origin_t = pos[:, :, t_h - 1]
    theta_t = yaw[:, :, t_h - 1]
    target = rotate(pos[:, :, t_h:] - origin_t.unsqueeze(2), -theta_t.unsqueeze(2))
    category = torch.full((b, a), int(TrackCategory.UNSCORED_TRACK), dtype=torch.long)
    category[:, 0] = int(TrackCategory.FOCAL_TRACK)
    category[:, 1 % a] = int(TrackCategory.SCORED_TRACK)
    predict = valid[:, :, -1].clone()
    # map: straight polygons with points on left / right / centre lines
    p_pos = (rand(b, p, 2) - 0.5) * extent
    p_ori = (rand(b, p) - 0.5) * 2 * math.pi
    side = torch.arange(v) % 3  # LEFT, RIGHT, CENTER in turn
    lateral = torch.tensor([1.75, -1.75, 0.0], dtype=torch.float64)[side]  # [V]
    along = (torch.arange(v) // 3).to(torch.float64) * 5.0
    local = torch.stack([along, lateral], -1)  # [V, 2]
    pt_pos = p_pos.unsqueeze(2) + rotate(local.expand(b, p, v, 2), p_ori.unsqueeze(-1))
    pt_ori = p_ori.unsqueeze(-1) + (rand(b, p, v) - 0.5) * 0.2
    pt_valid = torch.ones(b, p, v, dtype=torch.bool)
    pt_valid[:, 0, -1] = False
    f32 = dtype
    return Batch(
        scenario_id=[f"s{i}" for i in range(b)], city=["x"] * b,
        track_id=[[f"t{j}" for j in range(a)] for _ in range(b)],
        origin=torch.zeros(b, 2, dtype=torch.float64),
        agent_position=(pos[:, :, :t_h] * hist).to(f32),
        agent_heading=(yaw[:, :, :t_h] * valid).to(f32),
        agent_velocity=(vel[:, :, :t_h] * hist).to(f32),
        agent_valid=valid,
        agent_type=torch.randint(0, NUM_OBJECT_TYPES, (b, a), generator=g),
        agent_category=category, agent_mask=agent_mask,
        agent_origin=origin_t, agent_theta=theta_t,
        target=target.to(f32), target_valid=predict.unsqueeze(-1).expand(b, a, t_f).clone(),
        predict_mask=predict, score_mask=predict & (category >= int(TrackCategory.SCORED_TRACK)),
        focal_index=torch.zeros(b, dtype=torch.long), av_index=torch.full((b,), -1),
        polygon_position=p_pos.to(f32), polygon_orientation=p_ori.to(f32),
        polygon_type=torch.randint(0, NUM_POLYGON_TYPES, (b, p), generator=g),
        polygon_is_intersection=torch.randint(0, 3, (b, p), generator=g),
        polygon_valid=torch.ones(b, p, dtype=torch.bool),
        polygon_relation=torch.randint(0, NUM_POLYGON_RELATIONS, (b, p, p), generator=g),
        point_position=pt_pos.to(f32), point_orientation=pt_ori.to(f32),
        point_magnitude=(rand(b, p, v) * 5.0).to(f32),
        point_type=torch.randint(0, NUM_POINT_TYPES, (b, p, v), generator=g),
        point_side=side.expand(b, p, v).clone().clamp_max(int(PointSide.CENTER)),
        point_valid=pt_valid,
    )


def transform_batch(batch: Batch, theta: float, shift: tuple[float, float]) -> Batch:
    """Rotate every scene by ``theta`` about the scene origin, then translate by ``shift``.

    Scene-frame positions, headings, velocities, polygon/point poses change; agent-frame
    targets do not (they are relative to each agent's own pose).
    """
    th = torch.tensor(theta, dtype=torch.float64)
    sh = torch.tensor(shift, dtype=torch.float64)

    def move(xy: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        out = rotate(xy.double(), th) + sh
        return (out * valid.unsqueeze(-1)).to(xy.dtype)

    def turn(ang: torch.Tensor) -> torch.Tensor:
        return wrap_angle(ang.double() + th).to(ang.dtype)

    return replace(
        batch,
        agent_position=move(batch.agent_position, batch.agent_valid),
        agent_heading=turn(batch.agent_heading),
        agent_velocity=rotate(batch.agent_velocity.double(), th).to(batch.agent_velocity.dtype),
        agent_theta=wrap_angle(batch.agent_theta + th),
        polygon_position=move(batch.polygon_position, batch.polygon_valid),
        polygon_orientation=turn(batch.polygon_orientation),
        point_position=move(batch.point_position, batch.point_valid),
        point_orientation=turn(batch.point_orientation),
    )


def pad_batch(batch: Batch, extra_agents: int = 2, extra_polygons: int = 3,
              extra_points: int = 2, seed: int = 1) -> Batch:
    """Append masked-out agents, polygons and points whose values are random garbage."""
    g = torch.Generator().manual_seed(seed)

    def cat(x: torch.Tensor, dim: int, n: int, fill: str) -> torch.Tensor:
        shape = list(x.shape)
        shape[dim] = n
        if x.dtype == torch.bool:
            extra = torch.zeros(shape, dtype=torch.bool) if fill == "false" else (
                torch.rand(shape, generator=g) > 0.5)
        elif x.dtype.is_floating_point:
            extra = ((torch.rand(shape, generator=g, dtype=torch.float64) - 0.5) * 40).to(x.dtype)
        else:
            extra = torch.randint(0, 3, shape, generator=g, dtype=x.dtype)
        return torch.cat([x, extra], dim=dim)

    b = batch
    na, npl, npt = extra_agents, extra_polygons, extra_points
    agent = {n: cat(getattr(b, n), 1, na, "garbage") for n in (
        "agent_position", "agent_heading", "agent_velocity", "agent_valid", "agent_type",
        "agent_category", "agent_origin", "agent_theta", "target", "target_valid")}
    agent.update({n: cat(getattr(b, n), 1, na, "false") for n in (
        "agent_mask", "predict_mask", "score_mask")})
    poly = {n: cat(getattr(b, n), 1, npl, "garbage") for n in (
        "polygon_position", "polygon_orientation", "polygon_type", "polygon_is_intersection")}
    poly["polygon_valid"] = cat(b.polygon_valid, 1, npl, "false")
    poly["polygon_relation"] = cat(cat(b.polygon_relation, 1, npl, "g"), 2, npl, "g")
    pts = {}
    for n in ("point_position", "point_orientation", "point_magnitude", "point_type",
              "point_side", "point_valid"):
        x = cat(cat(getattr(b, n), 1, npl, "garbage"), 2, npt, "garbage")
        pts[n] = x
    pv = torch.zeros_like(pts["point_valid"])
    pv[:, : b.point_valid.shape[1], : b.point_valid.shape[2]] = b.point_valid
    pts["point_valid"] = pv
    pts["point_type"] = pts["point_type"].clamp(0, NUM_POINT_TYPES - 1)
    pts["point_side"] = pts["point_side"].clamp(0, 2)
    return replace(b, **agent, **poly, **pts,
                   track_id=[ids + ["pad"] * 0 for ids in b.track_id])


def stub_batch(target: torch.Tensor, target_valid: torch.Tensor | None = None,
               predict_mask: torch.Tensor | None = None, score_mask: torch.Tensor | None = None,
               focal_index: torch.Tensor | list[int] | None = None,
               agent_origin: torch.Tensor | None = None, agent_theta: torch.Tensor | None = None,
               scene_origin: float = 0.0) -> Batch:
    """A Batch around hand-made agent-frame targets ``[B, A, T_f, 2]``; no polygons.

    Defaults: every future step valid, ``predict_mask`` = any valid step, ``score_mask`` =
    ``predict_mask``, agent 0 focal, agent frames at the global origin with heading 0, scene
    origin ``(scene_origin, scene_origin)``. History is all-valid zeros.
    """
    b, a, t, _ = target.shape
    th = STUB_HISTORY_STEPS
    if target_valid is None:
        target_valid = torch.ones(b, a, t, dtype=torch.bool)
    if predict_mask is None:
        predict_mask = target_valid.any(-1)  # [B, A]
    if score_mask is None:
        score_mask = predict_mask.clone()
    if focal_index is None:
        focal_index = torch.zeros(b, dtype=torch.int64)
    if agent_origin is None:
        agent_origin = torch.zeros(b, a, 2, dtype=torch.float64)
    if agent_theta is None:
        agent_theta = torch.zeros(b, a, dtype=torch.float64)

    def z(*shape: int, dt: torch.dtype = torch.float32) -> torch.Tensor:
        return torch.zeros(*shape, dtype=dt)

    return Batch(
        scenario_id=[f"s{i}" for i in range(b)], city=["c"] * b,
        track_id=[[str(j) for j in range(a)] for _ in range(b)],
        origin=torch.full((b, 2), scene_origin, dtype=torch.float64),
        agent_position=z(b, a, th, 2), agent_heading=z(b, a, th), agent_velocity=z(b, a, th, 2),
        agent_valid=torch.ones(b, a, th, dtype=torch.bool),
        agent_type=z(b, a, dt=torch.int64),
        agent_category=torch.full((b, a), int(TrackCategory.SCORED_TRACK), dtype=torch.int64),
        agent_mask=torch.ones(b, a, dtype=torch.bool),
        agent_origin=agent_origin, agent_theta=agent_theta,
        target=target.float(), target_valid=target_valid,
        predict_mask=predict_mask, score_mask=score_mask,
        focal_index=torch.as_tensor(focal_index, dtype=torch.int64),
        av_index=torch.full((b,), -1, dtype=torch.int64),
        polygon_position=z(b, 0, 2), polygon_orientation=z(b, 0),
        polygon_type=z(b, 0, dt=torch.int64), polygon_is_intersection=z(b, 0, dt=torch.int64),
        polygon_valid=z(b, 0, dt=torch.bool), polygon_relation=z(b, 0, 0, dt=torch.int64),
        point_position=z(b, 0, 0, 2), point_orientation=z(b, 0, 0), point_magnitude=z(b, 0, 0),
        point_type=z(b, 0, 0, dt=torch.int64), point_side=z(b, 0, 0, dt=torch.int64),
        point_valid=z(b, 0, 0, dt=torch.bool),
    )


def stub_prediction(loc: torch.Tensor, scale: torch.Tensor | None = None,
                    world_logits: torch.Tensor | None = None,
                    mode_logits: torch.Tensor | None = None,
                    requires_grad: bool = False) -> Prediction:
    """A Prediction from ``loc [I, B, A, K, T_f, 2]`` (copied, float32).

    Unit scales and zero logits unless given; ``requires_grad`` makes the copied ``loc`` and
    the default logits leaves that collect gradients.
    """
    _, b, a, k, _, _ = loc.shape
    loc = loc.clone().float().requires_grad_(requires_grad)
    scale = torch.ones_like(loc) if scale is None else scale.float()
    if world_logits is None:
        world_logits = torch.zeros(b, k, requires_grad=requires_grad)
    if mode_logits is None:
        mode_logits = torch.zeros(b, a, k, requires_grad=requires_grad)
    return Prediction(loc=loc, scale=scale, world_logits=world_logits, mode_logits=mode_logits)
