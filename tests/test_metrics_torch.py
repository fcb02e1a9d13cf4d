import math

import numpy as np
import pytest
import torch
from av2.datasets.motion_forecasting.eval import metrics as av2m

from batch_factory import stub_batch, stub_prediction
from imr.batch import Batch, Prediction
from imr.geometry import to_global
from imr.evaluation import metrics as np_metrics
from imr.evaluation.metrics_torch import ForecastMetrics, displacement_errors


SCENE_ORIGIN = 1000.0  # metrics subtract the scene origin: keep it away from 0


def random_case(seed, b=4, a=5, k=6, t=12):
    g = torch.Generator().manual_seed(seed)
    target = torch.randn(b, a, t, 2, generator=g).cumsum(2)
    noise = torch.randn(b, a, k, t, 2, generator=g).cumsum(3) / math.sqrt(t)
    loc = target[:, :, None] + 1.5 * noise
    score = torch.rand(b, a, generator=g) > 0.4
    score[:, 0] = True
    focal = torch.zeros(b, dtype=torch.int64)
    focal[-1] = -1  # the last scene has no focal track: its scored agents are single-agent cases
    origin = 1000.0 + 3.0 * torch.randn(b, a, 2, generator=g, dtype=torch.float64)
    theta = (torch.rand(b, a, generator=g, dtype=torch.float64) - 0.5) * 2 * math.pi
    # scene 0: agent 1 shadows agent 0 within 0.3 m, so both collide in every world
    origin[0, 1], theta[0, 1], score[0, 1] = origin[0, 0], theta[0, 0], True
    target[0, 1] = target[0, 0]
    loc[0, 1] = loc[0, 0] + 0.1 * torch.randn(k, t, 2, generator=g)
    wl, ml = torch.randn(b, k, generator=g), torch.randn(b, a, k, generator=g)
    batch = stub_batch(target, score_mask=score, focal_index=focal, agent_origin=origin,
                       agent_theta=theta, scene_origin=SCENE_ORIGIN)  # fmt: skip
    return stub_prediction(loc[None], world_logits=wl, mode_logits=ml), batch


def av2_reference(pred: Prediction, batch: Batch) -> dict[str, float]:
    """The same metrics from the official av2 functions, on global-frame numpy arrays."""
    o, th = batch.agent_origin.numpy(), batch.agent_theta.numpy()
    gp = to_global(pred.loc[-1].double().numpy(), o[:, :, None, None], th[:, :, None, None])
    gg = to_global(batch.target.double().numpy(), o[:, :, None], th[:, :, None])
    pm = pred.mode_logits.double().softmax(-1).numpy()
    pw = pred.world_logits.double().softmax(-1).numpy()
    sa, ma, actors = [], [], []
    for s in range(batch.num_scenes):
        scored = np.flatnonzero(batch.score_mask[s].numpy())
        f = int(batch.focal_index[s])
        for i in [f] if f >= 0 else scored:
            fde = av2m.compute_fde(gp[s, i], gg[s, i])
            ade = av2m.compute_ade(gp[s, i], gg[s, i])
            brier = av2m.compute_brier_fde(gp[s, i], gg[s, i], pm[s, i])
            miss = av2m.compute_is_missed_prediction(gp[s, i], gg[s, i])
            k, k1 = fde.argmin(), pm[s, i].argmax()
            sa.append([ade[k], fde[k], miss[k], brier[k], ade[k1], fde[k1], miss[k1]])
        w_fde = av2m.compute_world_fde(gp[s, scored], gg[s, scored])
        w_ade = av2m.compute_world_ade(gp[s, scored], gg[s, scored])
        w_brier = av2m.compute_world_brier_fde(gp[s, scored], gg[s, scored], pw[s])
        w_miss = av2m.compute_world_misses(gp[s, scored], gg[s, scored])
        w_coll = av2m.compute_world_collisions(gp[s, scored])
        k, k1 = w_fde.argmin(), pw[s].argmax()
        ma.append([w_ade[k], w_fde[k], w_brier[k], w_ade[k1], w_fde[k1]])
        actors += list(zip(w_miss[:, k], w_coll[:, k], w_miss[:, k1]))
    sa, ma, actors = np.mean(sa, 0), np.mean(ma, 0), np.mean(actors, 0)
    names_sa = ["minADE6", "minFDE6", "MR6", "brier-minFDE6", "minADE1", "minFDE1", "MR1"]
    names_ma = ["avgMinADE6", "avgMinFDE6", "avgBrierMinFDE6", "avgMinADE1", "avgMinFDE1"]
    out = dict(zip(names_sa, sa)) | dict(zip(names_ma, ma))
    return out | dict(zip(["actorMR6", "actorCR6", "actorMR1"], actors))


def computed(metric: ForecastMetrics) -> dict[str, float]:
    return {k: float(v) for k, v in metric.compute().items()}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_equals_official_av2_functions(seed):
    pred, batch = random_case(seed)
    m = ForecastMetrics()
    m.update(pred, batch)
    ours, ref = computed(m), av2_reference(pred, batch)
    assert set(ref) <= set(ours)
    for key, value in ref.items():
        assert ours[key] == pytest.approx(value, rel=1e-5, abs=1e-6), key
    # the test is not vacuous: misses and collisions both occur and not everywhere
    assert 0 < ref["MR6"] + ref["actorMR6"] and 0 < ref["actorCR6"] < 1


def test_perfect_prediction_scores_zero():
    pred, batch = random_case(3)
    pred.loc[-1] = batch.target[:, :, None]
    m = ForecastMetrics()
    m.update(pred, batch)
    out = computed(m)
    for key in ("minADE6", "minFDE6", "MR6", "avgMinADE6", "avgMinFDE6", "actorMR6",
                "minADE1", "minFDE1", "avgMinFDE1"):  # fmt: skip
        assert out[key] == pytest.approx(0.0, abs=1e-6), key


def test_hand_made_scene():
    # 1 scene, 2 scored agents (agent 0 focal), 2 worlds, 2 steps, errors along x.
    # agent 0: world 0 -> (0, 1), world 1 -> (2, 3); agent 1: world 0 -> (0, 5), world 1 -> (0, 1)
    target = torch.zeros(1, 2, 2, 2)
    loc = torch.zeros(1, 2, 2, 2, 2)
    loc[0, 0, 0, :, 0] = torch.tensor([0.0, 1.0])
    loc[0, 0, 1, :, 0] = torch.tensor([2.0, 3.0])
    loc[0, 1, 0, :, 0] = torch.tensor([0.0, 5.0])
    loc[0, 1, 1, :, 0] = torch.tensor([0.0, 1.0])
    wl = torch.tensor([[0.0, math.log(3.0)]])  # p_world = (1/4, 3/4)
    ml = torch.tensor([[[math.log(4.0), 0.0], [0.0, 0.0]]])  # focal p_mode = (4/5, 1/5)
    batch = stub_batch(target, score_mask=torch.ones(1, 2, dtype=torch.bool), focal_index=[0],
                       scene_origin=SCENE_ORIGIN)  # fmt: skip
    pred = stub_prediction(loc[None], world_logits=wl, mode_logits=ml)
    m = ForecastMetrics(num_modes=2)
    m.update(pred, batch)
    out = computed(m)
    assert out["minFDE2"] == pytest.approx(1.0) and out["minADE2"] == pytest.approx(0.5)
    assert out["brier-minFDE2"] == pytest.approx(1.0 + (1 / 5) ** 2)
    assert out["MR2"] == 0.0
    # worlds: mean FDE (3, 2) -> world 1; mean ADE there (2.5 + 0.5) / 2
    assert out["avgMinFDE2"] == pytest.approx(2.0) and out["avgMinADE2"] == pytest.approx(1.5)
    assert out["avgBrierMinFDE2"] == pytest.approx(2.0 + (1 / 4) ** 2)
    assert out["actorMR2"] == pytest.approx(0.5)  # agent 0 misses (FDE 3 > 2) in world 1
    assert out["avgMinFDE1"] == pytest.approx(2.0) and out["minFDE1"] == pytest.approx(1.0)
    # in world 1 the two agents (same frame) stay 2 m apart: a collision only above 2 m
    assert out["actorCR2"] == 0.0
    m3 = ForecastMetrics(num_modes=2, collision_threshold=2.5)
    m3.update(pred, batch)
    assert computed(m3)["actorCR2"] == pytest.approx(1.0)
    m2 = ForecastMetrics(num_modes=2, ade_of="own")
    m2.update(pred, batch)
    assert computed(m2)["avgMinADE2"] == pytest.approx(1.5)  # world ADEs (1.5, 1.5)


def test_two_updates_equal_one_on_the_union():
    pred, batch = random_case(4, b=4)
    halves = []
    for sl in (slice(0, 2), slice(2, 4)):
        sub = stub_batch(batch.target[sl], score_mask=batch.score_mask[sl],
                         focal_index=batch.focal_index[sl], agent_origin=batch.agent_origin[sl],
                         agent_theta=batch.agent_theta[sl], scene_origin=SCENE_ORIGIN)
        part = stub_prediction(pred.loc[:, sl], world_logits=pred.world_logits[sl],
                               mode_logits=pred.mode_logits[sl])  # fmt: skip
        halves.append((part, sub))
    m_all, m_parts = ForecastMetrics(), ForecastMetrics()
    m_all.update(pred, batch)
    for p, bt in halves:
        m_parts.update(p, bt)
    # what DDP does: each rank holds one half, states are summed
    m_rank0, m_rank1 = ForecastMetrics(), ForecastMetrics()
    m_rank0.update(*halves[0])
    m_rank1.update(*halves[1])
    m_rank0.merge_state(m_rank1)
    a, b, c = computed(m_all), computed(m_parts), computed(m_rank0)
    for key in a:
        assert b[key] == pytest.approx(a[key], rel=1e-9), key
        assert c[key] == pytest.approx(a[key], rel=1e-9), key
    assert computed(m_rank1)["minFDE6"] != pytest.approx(a["minFDE6"])


def test_missing_final_step_is_skipped():
    pred, batch = random_case(5)
    valid = batch.target_valid.clone()
    valid[:, 1, -1] = False  # agent 1 loses its final step
    # stub_prediction copies loc, so pred keeps its values
    pred2 = stub_prediction(pred.loc, world_logits=pred.world_logits,
                            mode_logits=pred.mode_logits)  # fmt: skip
    pred2.loc[-1, :, 1] = 1e4  # ... and is predicted very badly: must not matter
    frames = dict(focal_index=batch.focal_index, agent_origin=batch.agent_origin,
                  agent_theta=batch.agent_theta, scene_origin=SCENE_ORIGIN)  # fmt: skip
    skipped = stub_batch(batch.target, valid, score_mask=batch.score_mask, **frames)
    score = batch.score_mask.clone()
    score[:, 1] = False
    removed = stub_batch(batch.target, score_mask=score, **frames)
    m1, m2 = ForecastMetrics(), ForecastMetrics()
    m1.update(pred2, skipped)
    m2.update(pred, removed)
    a, b = computed(m1), computed(m2)
    for key in a:
        assert a[key] == pytest.approx(b[key], rel=1e-6), key


def test_extra_modes_keep_most_probable():
    pred, batch = random_case(6, k=6)
    loc = torch.cat([pred.loc[-1], batch.target[:, :, None].expand(-1, -1, 2, -1, -1)], 2)
    low = torch.full((4, 2), -30.0)
    wl = torch.cat([pred.world_logits, low], 1)
    ml = torch.cat([pred.mode_logits, low[:, None].expand(-1, 5, -1)], 2)
    m, ref = ForecastMetrics(num_modes=6), ForecastMetrics(num_modes=6)
    # 8 outputs; the 2 perfect ones are improbable
    m.update(stub_prediction(loc[None], world_logits=wl, mode_logits=ml), batch)
    ref.update(pred, batch)
    a, b = computed(m), computed(ref)
    for key in a:
        assert a[key] == pytest.approx(b[key], rel=1e-5), key


def test_no_cases_is_nan():
    pred, batch = random_case(7)
    batch.score_mask[:] = False
    batch.focal_index[:] = -1
    m = ForecastMetrics()
    m.update(pred, batch)
    assert all(math.isnan(v) for v in computed(m).values())


def partially_valid(seed, b=4, a=5, t=12):
    """``random_case(seed)`` with holes: steps missing inside futures, some final steps missing."""
    pred, batch = random_case(seed, b=b, a=a, t=t)
    g = torch.Generator().manual_seed(100 + seed)
    valid = torch.rand(b, a, t, generator=g) > 0.3
    valid[..., 0] = True  # every agent keeps a valid step
    valid[:, 0, -1] = True  # agent 0 (focal, scored) is scorable in every scene
    valid[0, 2, -1] = False  # and one scored agent is not
    target = torch.where(valid[..., None], batch.target, torch.full_like(batch.target, 1e4))
    frames = dict(score_mask=batch.score_mask, focal_index=batch.focal_index, agent_origin=batch.agent_origin,
                  agent_theta=batch.agent_theta, scene_origin=SCENE_ORIGIN)
    return pred, stub_batch(target, valid, **frames)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_displacements_equal_numpy_on_partial_futures(seed):
    pred, batch = partially_valid(seed)
    loc, target, valid = pred.loc[-1].double(), batch.target.double(), batch.target_valid
    ade, fde = displacement_errors(loc, target, valid)
    ade_np, fde_np = np_metrics.displacement_errors(loc.numpy(), target.numpy(), valid.numpy())
    np.testing.assert_allclose(ade.numpy(), ade_np, rtol=1e-12)
    np.testing.assert_allclose(fde.numpy(), fde_np, rtol=1e-12)
    # not vacuous: FDE at the last valid step differs from the final step's where that is missing
    final = torch.linalg.vector_norm(loc[..., -1, :] - target[..., None, -1, :], dim=-1)
    assert not torch.allclose(fde, final)


@pytest.mark.parametrize("seed", [3, 4])
def test_forecast_metrics_equal_numpy_on_partial_futures(seed):
    """ForecastMetrics = the numpy metrics on the cases it scores (final step observed)."""
    pred, batch = partially_valid(seed)
    m = ForecastMetrics()
    m.update(pred, batch)
    ours = computed(m)
    loc, target = pred.loc[-1].double().numpy(), batch.target.double().numpy()
    valid = batch.target_valid.numpy()
    pm = pred.mode_logits.double().softmax(-1).numpy()
    pw = pred.world_logits.double().softmax(-1).numpy()
    scorable = valid[..., -1]
    cases, worlds = [], []
    for s in range(batch.num_scenes):
        scored = np.flatnonzero(batch.score_mask[s].numpy() & scorable[s])
        f = int(batch.focal_index[s])
        cases += [(s, i) for i in ([f] if f >= 0 else scored) if scorable[s, i]]
        worlds.append(np_metrics.world_errors(loc[s, scored], target[s, scored], pw[s], valid[s, scored]))
    s_idx, a_idx = map(np.array, zip(*cases))
    single = np_metrics.single_agent_metrics(loc[s_idx, a_idx], target[s_idx, a_idx], pm[s_idx, a_idx],
                                             valid[s_idx, a_idx])
    multi = np_metrics.aggregate_world_errors(worlds, 6)
    ref = {k: v for k, v in (single | multi).items() if not k.startswith(("num_", "actorCR"))}
    for key, value in ref.items():
        assert ours[key] == pytest.approx(value, rel=1e-5, abs=1e-6), key
