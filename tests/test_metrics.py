"""Parity of imr.metrics with the official av2 metric functions, plus hand-made cases."""

from __future__ import annotations

import numpy as np
import pytest

from imr.metrics import (
    aggregate_world_errors,
    collisions,
    displacement_errors,
    single_agent_errors,
    single_agent_metrics,
    world_errors,
)

av2m = pytest.importorskip("av2.datasets.motion_forecasting.eval.metrics")

T = 60


def _random_scene(rng, M, K):
    gt = np.cumsum(rng.normal(size=(M, T, 2)), axis=1) + rng.normal(size=(M, 1, 2)) * 20
    traj = gt[:, None] + rng.normal(size=(M, K, T, 2)) * rng.uniform(0.1, 4.0, (M, 1, 1, 1))
    p = rng.random(K)
    return traj, gt, p / p.sum()


@pytest.mark.parametrize("K", [1, 6])
def test_single_agent_parity_with_av2(K):
    rng = np.random.default_rng(K)
    N = 40
    traj, gt, _ = _random_scene(rng, N, K)
    prob = rng.random((N, K))
    prob /= prob.sum(-1, keepdims=True)
    ours = single_agent_errors(traj, gt, prob, ade_of="fde")
    own = single_agent_errors(traj, gt, prob, ade_of="own")
    for n in range(N):
        ade = av2m.compute_ade(traj[n], gt[n])
        fde = av2m.compute_fde(traj[n], gt[n])
        missed = av2m.compute_is_missed_prediction(traj[n], gt[n])
        brier = av2m.compute_brier_fde(traj[n], gt[n], prob[n])
        best, top = np.argmin(fde), np.argmax(prob[n])
        assert ours[f"minFDE{K}"][n] == pytest.approx(fde.min(), abs=1e-9)
        assert ours[f"minADE{K}"][n] == pytest.approx(ade[best], abs=1e-9)
        assert own[f"minADE{K}"][n] == pytest.approx(ade.min(), abs=1e-9)
        assert ours[f"MR{K}"][n] == float(missed[best])
        assert ours[f"brier-minFDE{K}"][n] == pytest.approx(brier[best], abs=1e-9)
        assert ours["minFDE1"][n] == pytest.approx(fde[top], abs=1e-9)
        assert ours["minADE1"][n] == pytest.approx(ade[top], abs=1e-9)
        assert ours["MR1"][n] == float(missed[top])
    # the miss threshold really splits the agents here (the parity above is not trivial)
    assert 0 < ours[f"MR{K}"].sum() < N


@pytest.mark.parametrize("K", [1, 6])
def test_world_parity_with_av2(K):
    rng = np.random.default_rng(10 + K)
    results = []
    for _ in range(30):
        M = int(rng.integers(1, 8))
        traj, gt, p = _random_scene(rng, M, K)
        r = world_errors(traj, gt, p)
        r_own = world_errors(traj, gt, p, ade_of="own")
        results.append(r)
        wfde = av2m.compute_world_fde(traj, gt)
        wade = av2m.compute_world_ade(traj, gt)
        wbrier = av2m.compute_world_brier_fde(traj, gt, p)
        wmiss = av2m.compute_world_misses(traj, gt)
        wcoll = av2m.compute_world_collisions(traj)
        best, top = np.argmin(wfde), np.argmax(p)
        assert r[f"avgMinFDE{K}"] == pytest.approx(wfde[best], abs=1e-9)
        assert r[f"avgMinADE{K}"] == pytest.approx(wade[best], abs=1e-9)
        assert r_own[f"avgMinADE{K}"] == pytest.approx(wade.min(), abs=1e-9)
        assert r[f"avgBrierMinFDE{K}"] == pytest.approx(wbrier[best], abs=1e-9)
        assert r["avgMinFDE1"] == pytest.approx(wfde[top], abs=1e-9)
        assert r["avgMinADE1"] == pytest.approx(wade[top], abs=1e-9)
        np.testing.assert_array_equal(r["missed"], wmiss[:, best])
        np.testing.assert_array_equal(r["collided"], wcoll[:, best])
        np.testing.assert_array_equal(collisions(traj), wcoll)
    agg = aggregate_world_errors(results, K, pooling="actor")
    pooled = np.concatenate([r["missed"] for r in results]).mean()
    per_scene = np.mean([r["missed"].mean() for r in results])
    assert agg[f"actorMR{K}"] == pytest.approx(pooled)
    assert aggregate_world_errors(results, K, pooling="scene")[f"actorMR{K}"] == pytest.approx(per_scene)
    assert agg["num_scenes"] == 30


def test_collisions_find_a_close_pair():
    rng = np.random.default_rng(3)
    traj = rng.normal(size=(3, 2, T, 2)) * 0.01 + np.array([0.0, 100.0, 200.0])[:, None, None, None]
    traj[1, 1, 30] = traj[0, 1, 30] + [0.5, 0.0]  # actors 0 and 1 meet in world 1 at step 30
    np.testing.assert_array_equal(collisions(traj), [[False, True], [False, True], [False, False]])
    np.testing.assert_array_equal(av2m.compute_world_collisions(traj), collisions(traj))


def test_partial_future_equals_av2_on_the_valid_prefix():
    rng = np.random.default_rng(4)
    N, K = 20, 6
    traj, gt, _ = _random_scene(rng, N, K)
    valid = np.ones((N, T), dtype=bool)
    lengths = rng.integers(1, T + 1, N)
    for n, L in enumerate(lengths):
        valid[n, L:] = False
    gt_padded = np.where(valid[..., None], gt, 1e6)  # invalid rows must be ignored
    ade, fde = displacement_errors(traj, gt_padded, valid)
    for n, L in enumerate(lengths):
        np.testing.assert_allclose(ade[n], av2m.compute_ade(traj[n, :, :L], gt[n, :L]), atol=1e-9)
        np.testing.assert_allclose(fde[n], av2m.compute_fde(traj[n, :, :L], gt[n, :L]), atol=1e-9)
    empty = np.zeros((1, T), dtype=bool)
    assert np.isnan(displacement_errors(traj[:1], gt[:1], empty)[1]).all()


def test_ground_truth_prediction_scores_zero():
    rng = np.random.default_rng(5)
    _, gt, p = _random_scene(rng, 5, 6)
    traj = np.repeat(gt[:, None], 6, axis=1)
    traj[:, 1:] += 10.0  # only world 0 is exact
    m = single_agent_metrics(traj, gt, np.tile(p, (5, 1)))
    assert m["minFDE6"] == 0 and m["minADE6"] == 0 and m["MR6"] == 0
    w = world_errors(traj, gt, p)
    assert w["avgMinFDE6"] == 0 and w["avgMinADE6"] == 0 and not w["missed"].any()
    assert w["avgBrierMinFDE6"] == pytest.approx((1 - p[0]) ** 2)


def test_hand_computed_values():
    gt = np.zeros((1, 4, 2))
    traj = np.zeros((1, 2, 4, 2))
    traj[0, 0, :, 0] = [0.0, 1.0, 2.0, 3.0]  # ADE 1.5, FDE 3
    traj[0, 1, :, 1] = [4.0, 0.0, 0.0, 1.0]  # ADE 1.25, FDE 1
    e = single_agent_errors(traj, gt, np.array([[0.8, 0.2]]))
    assert e["minFDE2"][0] == 1.0 and e["minADE2"][0] == 1.25 and e["minFDE1"][0] == 3.0
    assert e["brier-minFDE2"][0] == pytest.approx(1.0 + 0.8**2)
    assert e["MR2"][0] == 0.0 and e["MR1"][0] == 1.0
