import math

import pytest
import torch

from batch_factory import stub_batch, stub_prediction
from imr.evaluation.metrics_torch import final_displacement
from imr.training.loss import (
    LossConfig,
    compute_loss,
    displacement_cost,
    laplace_nll,
    softmax_focal_loss,
)


def two_agent_case():
    """1 scene, 2 agents, 2 worlds, 1 step, target at 0; errors along x:
    agent 0: world 0 -> 0, world 1 -> 3;  agent 1: world 0 -> 10, world 1 -> 1.
    Mode winners (0, 1); world costs (10, 4) -> world winner 1."""
    target = torch.zeros(1, 2, 1, 2)
    loc = torch.zeros(1, 1, 2, 2, 1, 2)
    loc[0, 0, 0, 1, 0, 0] = 3.0
    loc[0, 0, 1, 0, 0, 0] = 10.0
    loc[0, 0, 1, 1, 0, 0] = 1.0
    return loc, target


LOG4 = 2 * math.log(2.0)  # log(2b) summed over x, y with b = 1


def test_mode_and_world_winners_differ():
    loc, target = two_agent_case()
    out = compute_loss(stub_prediction(loc), stub_batch(target), LossConfig())
    assert out["reg_mode"].item() == pytest.approx(LOG4 + (0.0 + 1.0) / 2)
    assert out["reg_world"].item() == pytest.approx(LOG4 + (3.0 + 1.0) / 2)
    expected = 0.5 * (LOG4 + 0.5) + 1.0 * (LOG4 + 2.0)
    assert out["reg"].item() == pytest.approx(expected)
    assert out["reg_0"].item() == pytest.approx(expected)


def test_world_winner_uses_scored_agents_only():
    loc, target = two_agent_case()
    # agent 1 unscored: world cost = agent 0 only -> (0, 3), winner 0
    batch = stub_batch(target, score_mask=torch.tensor([[True, False]]))
    out = compute_loss(stub_prediction(loc), batch, LossConfig())
    assert out["reg_world"].item() == pytest.approx(LOG4 + (0.0 + 10.0) / 2)


def test_scene_without_scored_agents_uses_predicted():
    loc, target = two_agent_case()
    none_scored = stub_batch(target, score_mask=torch.zeros(1, 2, dtype=torch.bool))
    all_scored = stub_batch(target)
    a = compute_loss(stub_prediction(loc), none_scored, LossConfig())
    b = compute_loss(stub_prediction(loc), all_scored, LossConfig())
    for key in ("loss", "reg_world", "reg_mode", "cls_world"):
        assert torch.isfinite(a[key])
        assert a[key].item() == pytest.approx(b[key].item())


def test_laplace_nll_value():
    y = torch.tensor([1.0, -3.0])
    b = torch.tensor([2.0, 2.0])
    assert laplace_nll(y, b, torch.zeros(2)).item() == pytest.approx(2 * math.log(4.0) + 0.5 + 1.5)


def test_nll_scale_enters_loss():
    loc, target = two_agent_case()
    scale = torch.full_like(loc, 2.0)
    out = compute_loss(stub_prediction(loc, scale=scale), stub_batch(target), LossConfig())
    assert out["reg_mode"].item() == pytest.approx(2 * math.log(4.0) + (0.0 + 1.0) / 2 / 2)


def test_focal_matches_formula():
    logits = torch.tensor([[0.0, math.log(3.0)], [0.0, math.log(3.0)]])  # p = (1/4, 3/4)
    target = torch.tensor([0, 1])
    f0 = -((3 / 4) ** 2) * math.log(1 / 4)
    f1 = -((1 / 4) ** 2) * math.log(3 / 4)
    assert softmax_focal_loss(logits, target, 2.0).item() == pytest.approx((f0 + f1) / 2)
    mask = torch.tensor([True, False])
    assert softmax_focal_loss(logits, target, 2.0, mask).item() == pytest.approx(f0)
    # gamma 0 is cross-entropy
    ce = torch.nn.functional.cross_entropy(logits, target)
    assert softmax_focal_loss(logits, target, 0.0).item() == pytest.approx(ce.item())


def test_cost_is_half_ade_half_mde_on_valid_steps():
    loc = torch.tensor([[[1.0, 0.0], [3.0, 0.0], [7.0, 0.0]]])[None]  # [1, K=1, T=3, 2]
    target = torch.zeros(1, 3, 2)
    allv = torch.ones(1, 3, dtype=torch.bool)
    assert displacement_cost(loc, target, allv).item() == pytest.approx(0.5 * 11 / 3 + 0.5 * 7)
    some = torch.tensor([[True, True, False]])
    assert displacement_cost(loc, target, some).item() == pytest.approx(0.5 * 2 + 0.5 * 3)


def test_fde_at_last_valid_step():
    loc = torch.tensor([[[1.0, 0.0], [3.0, 0.0], [7.0, 0.0]]])[None]  # [1, 1, 3, 2]
    target = torch.zeros(1, 3, 2)
    assert final_displacement(loc, target, torch.tensor([[True, True, True]])).item() == 7.0
    assert final_displacement(loc, target, torch.tensor([[True, True, False]])).item() == 3.0


def test_invalid_steps_change_nothing_and_grads_finite():
    torch.manual_seed(0)
    loc = torch.randn(2, 2, 3, 4, 5, 2)
    scale = torch.rand(2, 2, 3, 4, 5, 2) + 0.5
    target = torch.randn(2, 3, 5, 2)
    valid = torch.rand(2, 3, 5) > 0.3
    valid[:, :, 0] = True
    wl, ml = torch.randn(2, 4), torch.randn(2, 3, 4)
    cfg = LossConfig()
    ref = compute_loss(stub_prediction(loc, scale, wl, ml), stub_batch(target, valid), cfg)
    inv = ~valid
    loc2, target2, scale2 = loc.clone(), target.clone(), scale.clone()
    m = inv[None, :, :, None, :, None].expand_as(loc)  # [I, B, A, K, T, 2]
    loc2[m] = 1e3
    scale2[m] = 0.0
    target2[inv] = float("nan")
    pred = stub_prediction(loc2, scale2, wl, ml, requires_grad=True)
    out = compute_loss(pred, stub_batch(target2, valid), cfg)
    for key in ref:
        assert out[key].item() == pytest.approx(ref[key].item(), rel=1e-6), key
    out["loss"].backward()
    assert torch.isfinite(pred.loc.grad).all()
    assert (pred.loc.grad[m] == 0).all()


def test_no_predicted_agents_gives_zero_with_graph():
    loc, target = two_agent_case()
    batch = stub_batch(target, predict_mask=torch.zeros(1, 2, dtype=torch.bool))
    pred = stub_prediction(loc, requires_grad=True)
    out = compute_loss(pred, batch, LossConfig())
    assert out["loss"].item() == 0.0
    out["loss"].backward()
    assert (pred.loc.grad == 0).all() and (pred.world_logits.grad == 0).all()


def test_scene_without_agents_contributes_nothing():
    loc, target = two_agent_case()
    loc2 = torch.cat([loc, torch.randn_like(loc)], dim=1)  # second scene: random, no agents
    target2 = torch.cat([target, torch.randn_like(target)], dim=0)
    pm = torch.tensor([[True, True], [False, False]])
    out2 = compute_loss(stub_prediction(loc2), stub_batch(target2, predict_mask=pm), LossConfig())
    out1 = compute_loss(stub_prediction(loc), stub_batch(target), LossConfig())
    for key in out1:
        assert out2[key].item() == pytest.approx(out1[key].item()), key


def test_regression_switch():
    loc, target = two_agent_case()
    batch = stub_batch(target)
    res = {
        r: compute_loss(stub_prediction(loc), batch, LossConfig(regression=r))
        for r in ("mode", "world", "mode_world")
    }
    lm, lw = res["mode_world"]["reg_mode"].item(), res["mode_world"]["reg_world"].item()
    assert lm != pytest.approx(lw)
    assert res["mode"]["reg"].item() == pytest.approx(0.5 * lm)
    assert res["world"]["reg"].item() == pytest.approx(1.0 * lw)
    assert res["mode_world"]["reg"].item() == pytest.approx(0.5 * lm + lw)
    cls = res["mode"]["cls_world"] + res["mode"]["cls_mode"]
    assert res["mode"]["loss"].item() == pytest.approx(0.5 * lm + cls.item())


def test_world_warmup_ramps_the_world_term_linearly():
    """``world_warmup_steps = 10``: at step 0 the loss is the mode-only loss, at step 5 the world
    term counts half, from step 10 on (and with no step given) fully; the logged terms are
    unweighted throughout; a negative warm-up is an error."""
    loc, target = two_agent_case()
    batch = stub_batch(target)
    full = compute_loss(stub_prediction(loc), batch, LossConfig())
    mode = compute_loss(stub_prediction(loc), batch, LossConfig(regression="mode"))
    cfg = LossConfig(world_warmup_steps=10)
    lw = full["reg_world"].item()
    at = {s: compute_loss(stub_prediction(loc), batch, cfg, step=s) for s in (0, 5, 10, 50, None)}
    assert at[0]["loss"].item() == pytest.approx(mode["loss"].item())
    assert at[5]["reg"].item() == pytest.approx(mode["reg"].item() + 0.5 * lw)
    for s in (10, 50, None):
        assert at[s]["loss"].item() == pytest.approx(full["loss"].item())
    assert all(o["reg_world"].item() == pytest.approx(lw) for o in at.values())
    with pytest.raises(ValueError, match="world_warmup_steps"):
        LossConfig(world_warmup_steps=-1)


def test_world_from_iteration_leaves_the_first_iterations_to_the_mode_term():
    """``world_from_iteration = 1``: iteration 0's regression is the mode term alone, iteration 1's
    both terms, as by default; the logged world term is unchanged; asking for the world term
    from an iteration the prediction does not have (or below 0) is an error."""
    loc, target = two_agent_case()
    both = torch.cat([loc, loc.flip(3)], dim=0)  # two iterations with different winners
    batch = stub_batch(target)
    full = compute_loss(stub_prediction(both), batch, LossConfig())
    mode = compute_loss(stub_prediction(both), batch, LossConfig(regression="mode"))
    late = compute_loss(stub_prediction(both), batch, LossConfig(world_from_iteration=1))
    assert late["reg_0"].item() == pytest.approx(mode["reg_0"].item())
    assert late["reg_0"].item() < full["reg_0"].item() - 1.0
    assert late["reg_1"].item() == pytest.approx(full["reg_1"].item())
    assert late["reg"].item() == pytest.approx(mode["reg_0"].item() + full["reg_1"].item())
    assert late["reg_world"].item() == pytest.approx(full["reg_world"].item())
    with pytest.raises(ValueError, match="no iteration would get the world term"):
        compute_loss(stub_prediction(both), batch, LossConfig(world_from_iteration=2))
    compute_loss(stub_prediction(both), batch, LossConfig(regression="mode", world_from_iteration=2))
    with pytest.raises(ValueError, match="world_from_iteration"):
        LossConfig(world_from_iteration=-1)


def test_sum_over_iterations_with_own_winners():
    loc, target = two_agent_case()
    other = loc.flip(3)  # iteration 1: worlds swapped, so winners differ from iteration 0
    both = torch.cat([loc, other], dim=0)
    batch = stub_batch(target)
    cfg = LossConfig()
    r0 = compute_loss(stub_prediction(loc), batch, cfg)["reg"].item()
    r1 = compute_loss(stub_prediction(other), batch, cfg)["reg"].item()
    out = compute_loss(stub_prediction(both), batch, cfg)
    assert out["reg"].item() == pytest.approx(r0 + r1)
    assert out["reg_0"].item() == pytest.approx(r0) and out["reg_1"].item() == pytest.approx(r1)
    w = compute_loss(stub_prediction(both), batch, LossConfig(iteration_weights=(0.25, 2.0)))
    assert w["reg"].item() == pytest.approx(0.25 * r0 + 2.0 * r1)
    with pytest.raises(ValueError, match="iteration_weights"):
        compute_loss(stub_prediction(both), batch, LossConfig(iteration_weights=(1.0,)))


def test_classification_targets_by_fde():
    # T = 2: world 0 is better on the average, world 1 at the end (FDE) -> FDE target is 1
    target = torch.zeros(1, 1, 2, 2)
    loc = torch.zeros(1, 1, 1, 2, 2, 2)
    loc[..., 0, 1, 0] = 2.0  # world 0: errors (0, 2)
    loc[..., 1, 0, 0] = 3.0  # world 1: errors (3, 1)
    loc[..., 1, 1, 0] = 1.0
    wl = torch.tensor([[0.5, -0.2]])
    ml = torch.tensor([[[0.1, 0.7]]])
    pred = stub_prediction(loc, world_logits=wl, mode_logits=ml)
    out = compute_loss(pred, stub_batch(target), LossConfig())
    focal = lambda lg, t: softmax_focal_loss(lg, torch.tensor(t), 2.0).item()  # noqa: E731
    assert out["cls_world"].item() == pytest.approx(focal(wl, [1]))
    assert out["cls_mode"].item() == pytest.approx(focal(ml, [[1]]))
    # with the last step missing, FDE is taken at step 0 -> target 0
    valid = torch.tensor([[[True, False]]])
    out = compute_loss(pred, stub_batch(target, valid), LossConfig())
    assert out["cls_world"].item() == pytest.approx(focal(wl, [0]))
    assert out["cls_mode"].item() == pytest.approx(focal(ml, [[0]]))


def test_float32_under_autocast():
    loc, target = two_agent_case()
    pred = stub_prediction(loc)
    pred.loc = pred.loc.bfloat16()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = compute_loss(pred, stub_batch(target), LossConfig())
    assert out["loss"].dtype == torch.float32
    assert out["reg_mode"].item() == pytest.approx(LOG4 + 0.5)


def test_shape_mismatch_is_reported():
    loc, target = two_agent_case()
    with pytest.raises(ValueError, match="batch.target"):
        compute_loss(stub_prediction(loc), stub_batch(torch.zeros(1, 3, 1, 2)), LossConfig())
