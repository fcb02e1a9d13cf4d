"""The output forms beyond the paper's on tiny configs: kinematic anchors (and their still-step
floor), turned world frames, offset refinement, speed units, bf16 precision of the heads; each
keeps the model's invariance to moving and rotating the scene."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from batch_factory import random_batch, transform_batch
from model_helpers import T_F, T_H, close, model, tiny

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@torch.no_grad()
def test_anchors_are_added_to_the_paper_form_and_keep_invariance():
    """With an anchor, the first iteration's outputs = the paper-form outputs + the anchor
    trajectories; later iterations re-encode the whole trajectory (anchor included), so they
    differ; moving and rotating the scene still changes nothing."""
    from imr.model.anchors import HYPOTHESES, anchor_trajectories

    kind = "kinematic"

    batch = random_batch(t_h=T_H, t_f=T_F, dtype=torch.float64)
    anchor = anchor_trajectories(batch, kind, 3, T_F)  # [B, A, K or 1, T_f, 2]
    anchored_model = model(tiny(anchor=kind), torch.float64)
    untrained = anchored_model(batch)  # zero-initialised offsets: exactly the anchors
    torch.testing.assert_close(untrained.loc, anchor[None].expand_as(untrained.loc), atol=0, rtol=0)
    plain_model = model(tiny(), torch.float64)
    plain = plain_model(batch)
    anchored_model.load_state_dict(plain_model.state_dict())  # same weights, other output form
    anchored = anchored_model(batch)
    torch.testing.assert_close(anchored.loc[0] - plain.loc[0], anchor.expand_as(plain.loc[0]))
    torch.testing.assert_close(anchored.scale[0], plain.scale[0])
    assert not torch.allclose(anchored.loc[1] - plain.loc[1], anchor.expand_as(plain.loc[1]))
    # hand check, agent (0, 0): world 0 repeats the last step k times; world 1 at half speed
    b, a = 0, 0
    assert bool(batch.agent_valid[b, a, -1] & batch.agent_valid[b, a, -2])
    d = batch.agent_position[b, a, -1] - batch.agent_position[b, a, -2]
    th = -batch.agent_theta[b, a]
    local = torch.stack([torch.cos(th) * d[0] - torch.sin(th) * d[1], torch.sin(th) * d[0] + torch.cos(th) * d[1]])
    torch.testing.assert_close(anchor[b, a, 0, 2], 3 * local)
    # the other worlds: slower, and turning
    torch.testing.assert_close(anchor[b, a, 1, 2], 1.5 * local)
    # world 2 turns left by HYPOTHESES[2][1] over the horizon at 0.8 speed: the last step's
    # direction is turned by (T_f - 1/2) / T_f of it, its chord is 0.8 |step| sinc
    last = anchor[b, a, 2, -1] - anchor[b, a, 2, -2]
    turn = torch.atan2(last[1], last[0]) - torch.atan2(local[1], local[0])
    assert abs(float(turn) - HYPOTHESES[2][1] * (T_F - 0.5) / T_F) < 1e-6
    w = HYPOTHESES[2][1] / T_F  # turn per step; a step is the chord of its arc
    assert abs(float(last.norm() / local.norm()) - HYPOTHESES[2][0] * math.sin(w / 2) / (w / 2)) < 1e-9
    close(anchored, anchored_model(transform_batch(batch, 0.7, (-60.0, 9.0))), atol=1e-8, unit=1.0)


@pytest.mark.parametrize("decoder", ["iterative", "propose_refine"])
def test_world_frames_fan_turns_each_world_of_the_paper_form_and_keeps_invariance(decoder):
    """``world_frames: fan``: with the same weights, the first iteration's world k is the
    agent-frame (paper) output turned by `world_turns`[k] about the agent (a pure rotation:
    norms kept, straight worlds unchanged, turning worlds apart); scales are untouched; later
    iterations re-encode the turned trajectory; moving and rotating the scene changes nothing."""
    from imr.geometry import rotate
    from imr.model.anchors import world_turns

    k = 4
    turns = torch.tensor(world_turns(k), dtype=torch.float64)  # [K]
    assert turns[0] == 0 and turns[2] > 0 > turns[3] and turns[2] == -turns[3]
    batch = random_batch(t_h=T_H, t_f=T_F, dtype=torch.float64)
    plain_model = model(tiny(num_modes=k, decoder=decoder), torch.float64)
    fan_model = model(tiny(num_modes=k, decoder=decoder, world_frames="fan"), torch.float64)
    fan_model.load_state_dict(plain_model.state_dict())  # no new parameters
    plain, fan = plain_model(batch), fan_model(batch)
    torch.testing.assert_close(fan.loc[0], rotate(plain.loc[0], turns[:, None]))
    torch.testing.assert_close(fan.scale[0], plain.scale[0])
    ends = fan.loc[0, :, :, :, -1] - plain.loc[0, :, :, :, -1]  # [B, A, K, 2]
    assert ends[..., :2, :].abs().max() == 0 and ends[..., 2:, :].abs().max() > 1e-3
    assert not torch.allclose(fan.loc[-1], rotate(plain.loc[-1], turns[:, None]))
    close(fan, fan_model(transform_batch(batch, -2.1, (35.0, -12.0))), atol=1e-8, unit=1.0)
    with pytest.raises(ValueError, match="world_frames 'fan'"):
        tiny(world_frames="fan", anchor="kinematic")
    with pytest.raises(ValueError, match="world_frames 'fan' has 20"):
        tiny(world_frames="fan", num_modes=21)


@pytest.mark.parametrize("frames", ["agent", "fan"])
def test_refine_offset_adds_each_later_iteration_to_the_one_before(frames):
    """``refine: offset``: untrained, every iteration repeats the first (later heads start at
    zero); with the absolute form's weights, iteration 1 = iteration 0 + the absolute form's
    iteration 1 (the same displacements, now added to the detached trajectory before it), and
    no gradient reaches iteration 0 through it; moving and rotating the scene changes nothing."""
    batch = random_batch(t_h=T_H, t_f=T_F, dtype=torch.float64)
    fresh = model(tiny(refine="offset", world_frames=frames), torch.float64)(batch)
    for i in (1, 2):
        torch.testing.assert_close(fresh.loc[i], fresh.loc[0], atol=0, rtol=0)
    absolute = model(tiny(world_frames=frames), torch.float64, seed=1)
    offset = model(tiny(refine="offset", world_frames=frames), torch.float64)
    offset.load_state_dict(absolute.state_dict())
    a, o = absolute(batch), offset(batch)
    torch.testing.assert_close(o.loc[0], a.loc[0])
    torch.testing.assert_close(o.loc[1], a.loc[0] + a.loc[1])
    torch.testing.assert_close(o.scale[1], a.scale[1])
    assert not torch.allclose(o.loc[2], a.loc[1] + a.loc[2])  # iteration 2 re-encodes another y_1
    first_heads = list(offset.decoder.heads[0].parameters())
    grads = torch.autograd.grad(o.loc[1].square().sum(), first_heads, allow_unused=True)
    assert all(g is None or g.abs().max() == 0 for g in grads)
    offset.eval()
    with torch.no_grad():
        close(offset(batch), offset(transform_batch(batch, 1.3, (-7.0, 22.0))), atol=1e-8, unit=1.0)
    with pytest.raises(ValueError, match="refine 'offset'"):
        tiny(refine="offset", decoder="propose_refine")


@pytest.mark.parametrize("decoder", ["iterative", "propose_refine"])
def test_step_unit_speed_scales_each_agents_outputs_by_its_own_last_step(decoder):
    """``step_unit: speed``: with the same weights, the first iteration's positions are the
    metre form's times the agent's last-step length (floored at ``step_unit_floor`` for an agent
    standing still), scales the same above ``min_scale``; later iterations re-encode other
    trajectories; moving and rotating the scene changes nothing."""
    import dataclasses

    from imr.model.anchors import last_step_local

    batch = random_batch(t_h=T_H, t_f=T_F, dtype=torch.float64)
    pos = batch.agent_position.clone()
    pos[0, 0, -2] = pos[0, 0, -1]  # agent (0, 0) stands still over its last step
    batch = dataclasses.replace(batch, agent_position=pos)
    metre_model = model(tiny(decoder=decoder, world_frames="fan"), torch.float64)
    speed_model = model(tiny(decoder=decoder, world_frames="fan", step_unit="speed",
                             step_unit_floor=0.3), torch.float64)
    speed_model.load_state_dict(metre_model.state_dict())  # no new parameters
    metre, speed = metre_model(batch), speed_model(batch)
    unit = last_step_local(batch).norm(dim=-1)  # [B, A]
    assert unit[0, 0] == 0 and bool(batch.agent_valid[0, 0, -1])
    unit = unit.clamp_min(0.3)[:, :, None, None, None]  # [B, A, 1, 1, 1]
    rows = batch.agent_valid[:, :, -1] & batch.agent_mask  # [B, A] query rows
    assert rows.sum() > 3 and unit[rows].std() > 0.1  # agents of different speeds
    torch.testing.assert_close(speed.loc[0][rows], (unit * metre.loc[0])[rows])
    min_scale = tiny().min_scale
    torch.testing.assert_close(speed.scale[0][rows] - min_scale,
                               (unit * (metre.scale[0] - min_scale))[rows])
    assert not torch.allclose(speed.loc[-1][rows], (unit * metre.loc[-1])[rows])
    close(speed, speed_model(transform_batch(batch, 2.4, (-18.0, 41.0))), atol=1e-8, unit=1.0)
    # a float32 batch (its agent_theta is float64) gives float32 outputs, as in training
    out = model(tiny(decoder=decoder, step_unit="speed"))(random_batch(t_h=T_H, t_f=T_F))
    assert out.loc.dtype == out.scale.dtype == torch.float32
    with pytest.raises(ValueError, match="step_unit_floor > 0"):
        tiny(step_unit="speed", step_unit_floor=0.0)


def test_heads_compute_in_float32_under_bf16_autocast():
    """Positions of ~100 m from a head under bf16 autocast agree with float32 to 1 mm (bf16
    alone rounds 100 m to 0.25-0.5 m), and the outputs are float32."""
    from imr.model.blocks import SegmentHead, accumulate

    torch.manual_seed(0)
    cfg = tiny()
    head = SegmentHead(cfg, 20)
    with torch.no_grad():
        head.loc.net[-1].bias.fill_(5.0)  # 5 m per step: 100 m after 20 steps
    h = torch.randn(7, 3, cfg.hidden_dim)
    ref, ref_s = accumulate(*map(lambda t: [t], head(h)), cfg.min_scale)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loc, scale = accumulate(*map(lambda t: [t], head(h)), cfg.min_scale)
        assert loc.dtype == torch.float32
    ref, ref_s, loc, scale = (t.detach() for t in (ref, ref_s, loc, scale))
    assert float(ref[..., -1, 0].abs().min()) > 80.0
    assert float((loc - ref).abs().max()) < 1e-3
    assert float((scale - ref_s).abs().max()) < 1e-3


@torch.no_grad()
def test_anchored_outputs_under_bf16_autocast_keep_metre_precision():
    """Untrained anchored model under bf16 autocast: positions of ~100 m equal the float32
    anchors to 1 mm (the anchor and the accumulation never pass through bf16)."""
    from imr.model.anchors import anchor_trajectories

    batch = random_batch(t_h=T_H, t_f=T_F)
    fast = dataclasses.replace(batch, agent_position=batch.agent_position * 40.0)
    m = model(tiny(anchor="kinematic"))
    anchor = anchor_trajectories(fast, "kinematic", 3, T_F)
    assert float(anchor.abs().amax()) > 100.0
    with torch.autocast("cpu", dtype=torch.bfloat16):
        p = m(fast)
    assert p.loc.dtype == torch.float32 and p.world_logits.dtype == torch.float32
    real = fast.agent_valid[:, :, -1] & fast.agent_mask
    err = (p.loc - anchor[None])[:, real]
    assert float(err.abs().max()) < 1e-3


def test_anchor_min_step_floors_only_still_steps_and_stays_causal():
    """A still last step reads ``min_step`` along the heading; moving agents, padding and the
    default (0, AV2) keep the last step; the future never enters."""
    from imr.model.anchors import anchor_step_local, anchor_trajectories, last_step_local

    batch = random_batch(t_h=T_H, t_f=T_F, dtype=torch.float64)
    pos = batch.agent_position.clone()
    pos[0, 2, -1] = pos[0, 2, -2]  # agent (0, 2) stands still at T_h - 1
    batch = dataclasses.replace(batch, agent_position=pos)
    plain = last_step_local(batch)
    torch.testing.assert_close(anchor_step_local(batch), plain, atol=0, rtol=0)
    floored = anchor_step_local(batch, 0.3)
    still = plain.norm(dim=-1) < 0.3
    assert still[0, 2] and still.sum() < still.numel() // 2
    torch.testing.assert_close(floored[still], torch.tensor([0.3, 0.0], dtype=torch.float64).expand(int(still.sum()), 2))
    torch.testing.assert_close(floored[~still], plain[~still], atol=0, rtol=0)
    anchors = anchor_trajectories(batch, "kinematic", 6, T_F, 0.3)  # [B, A, 6, T_f, 2]
    assert anchors[0, 2, :5].reshape(5, -1).unique(dim=0).shape[0] == 5  # no longer all on the spot
    torch.testing.assert_close(anchors[0, 2, 5], torch.zeros(T_F, 2, dtype=torch.float64))  # speed 0 stays
    torch.testing.assert_close(anchors[0, 2, 0, -1], torch.tensor([0.3 * T_F, 0.0], dtype=torch.float64))
    future = dataclasses.replace(batch, target=batch.target + 5.0)
    torch.testing.assert_close(anchor_trajectories(future, "kinematic", 6, T_F, 0.3), anchors, atol=0, rtol=0)
    with pytest.raises(ValueError, match="anchor_min_step"):
        tiny(anchor_min_step=-1.0)
