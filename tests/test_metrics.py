"""Parity of imr.evaluation.metrics with the official av2 metric functions, plus hand-made cases."""

from __future__ import annotations

import numpy as np
import pytest

from imr.evaluation.metrics import (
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


# --- evaluate: which agents count, errors, synthetic coverage -----------------------------

from types import SimpleNamespace  # noqa: E402

from imr.data.scene import Agents, MapFeatures, Scene  # noqa: E402
from imr.evaluation.evaluate import EvaluationError, evaluate, load_ground_truth  # noqa: E402
from imr.inference.predictions import PredictionSet, ScenePrediction  # noqa: E402

H = 50


def _scene(sid, rng, categories=(3, 2, 1, 0), T_f=T):
    A = len(categories)
    pos = np.cumsum(rng.normal(size=(A, H + T_f, 2)), axis=1) + np.arange(A)[:, None, None] * 50.0
    valid = np.ones((A, H + T_f), dtype=bool)
    valid[-1, H + 10 :] = False  # the last track's future is partial
    agents = Agents(
        track_id=np.array([f"{sid}-{a}" for a in range(A)], dtype=object), type=np.zeros(A, np.int64),
        category=np.array(categories, np.int64), position=pos, heading=np.zeros((A, H + T_f)),
        velocity=np.zeros((A, H + T_f, 2)), valid=valid,
    )
    return Scene(sid, "x", agents, MapFeatures.empty(), focal_index=0, av_index=-1, num_history=H)


def _perfect(scenes, K=6, shift=0.0):
    out = []
    for s in scenes:
        A = s.agents.num_agents
        traj = np.repeat(s.agents.position[:, None, H:], K, axis=1).copy()
        traj[:, 1:] += 20.0  # worlds 1.. are far off
        traj[:, 0, :, 0] += shift
        wp = np.full(K, 1.0 / K)
        out.append(ScenePrediction(s.scenario_id, s.agents.track_id.copy(), s.agents.category.copy(), traj, wp, np.tile(wp, (A, 1))))
    return PredictionSet(out, num_worlds=K, num_future=T)


def test_evaluate_perfect_and_shifted():
    rng = np.random.default_rng(0)
    scenes = [_scene(f"s{i}", rng) for i in range(3)]
    r = evaluate(_perfect(scenes), scenes)
    assert r["multi"]["avgMinFDE6"] == 0 and r["multi"]["actorMR6"] == 0 and r["single"]["minADE6"] == 0
    assert r["multi"]["num_actors"] == 6 and r["single"]["num_agents"] == 3  # categories 2 and 3 only
    r = evaluate(_perfect(scenes, shift=3.0), scenes, benchmark="multi")
    assert r["multi"]["avgMinFDE6"] == pytest.approx(3.0) and r["multi"]["actorMR6"] == 1.0 and "single" not in r
    assert r["multi"]["avgBrierMinFDE6"] == pytest.approx(3.0 + (5 / 6) ** 2)


def test_evaluate_refuses_mismatches():
    rng = np.random.default_rng(1)
    scenes = [_scene(f"s{i}", rng) for i in range(2)]
    pset = _perfect(scenes)
    with pytest.raises(EvaluationError, match="not in the ground truth"):
        evaluate(pset, scenes[:1])
    with pytest.raises(EvaluationError, match="have no prediction.*partial"):
        evaluate(PredictionSet(pset.scenes[:1], 6, T), scenes)
    assert evaluate(PredictionSet(pset.scenes[:1], 6, T), scenes, partial=True)["num_scenes"] == 1
    short = [_scene(f"s{i}", rng, T_f=30) for i in range(2)]
    with pytest.raises(EvaluationError, match="60 future steps, the ground truth 30"):
        evaluate(pset, short)
    s0 = pset.scenes[0]
    keep = [0, 2, 3]  # drop the scored track 1
    pset.scenes[0] = ScenePrediction(s0.scenario_id, s0.track_id[keep], s0.category[keep], s0.trajectory[keep],
                                     s0.world_probability, s0.mode_probability[keep])
    with pytest.raises(EvaluationError, match=r"s0.*\['s0-1'\] have no prediction"):
        evaluate(pset, scenes)


def test_mode_coverage_on_route_alternatives():
    rng = np.random.default_rng(2)
    scene = _scene("s0", rng)
    routes = {  # focal: 3 alternatives (one impossible), world 0 reaches the first, nobody the second
        "s0-0": SimpleNamespace(futures=np.stack([scene.agents.position[0, H:]] * 3) + np.array([[[0.0, 0.0]], [[50.0, 0.0]], [[0.5, 0.0]]]),
                                probabilities=np.array([0.7, 0.3, 0.0]), taken=0),
    }
    r = evaluate(_perfect([scene]), [(scene, routes)], benchmark="multi")
    assert r["synthetic"]["mode_coverage"] == 0.5 and r["synthetic"]["num_alternatives"] == 2
    assert r["synthetic"]["mode_coverage_weighted"] == pytest.approx(0.7)
    assert r["multi"]["collision_rate"] == 0 and r["multi"]["gt_collision_rate"] == 0  # tracks 50 m apart


def test_evaluate_real_av2_scenarios(shared_data):
    gt = load_ground_truth(shared_data / "av2" / "train")
    scenes = [s for s, _ in gt]
    r = evaluate(_perfect(scenes), gt)
    n_scored = sum(int((np.isin(s.agents.category, [2, 3]) & s.agents.valid[:, H:].all(-1)).sum()) for s in scenes)
    assert r["num_scenes"] == len(scenes) == 2 and r["multi"]["num_actors"] == n_scored > 2
    assert r["multi"]["avgMinFDE6"] == 0 and r["single"]["minFDE6"] == 0
    test_scene = next(iter(load_ground_truth(shared_data / "av2" / "test")))[0]
    with pytest.raises(EvaluationError, match="no future steps"):
        pset = PredictionSet([ScenePrediction(test_scene.scenario_id, np.array(["x"], object), np.array([3]),
                                              np.zeros((1, 6, T, 2)), np.full(6, 1 / 6), np.full((1, 6), 1 / 6))], 6, T)
        evaluate(pset, [test_scene])


def test_cache_and_folders_give_the_same_scores(shared_data, tmp_path):
    from imr.data.cache import prep

    raw = shared_data / "av2" / "train"
    prep("av2", raw, tmp_path / "cache", workers=1, progress=False)
    scenes = [s for s, _ in load_ground_truth(raw)]
    pset = _perfect(scenes, shift=1.5)
    a = evaluate(pset, load_ground_truth(raw))
    b = evaluate(pset, load_ground_truth(tmp_path / "cache"))
    assert a == b and a["multi"]["avgMinFDE6"] == pytest.approx(1.5)
    with pytest.raises(EvaluationError, match="no scenario folders"):
        load_ground_truth(tmp_path)  # holds only the cache folder, not scenario folders


def test_mode_coverage_single_benchmark_uses_the_focal_track():
    rng = np.random.default_rng(6)
    scene = _scene("s0", rng)
    fut = scene.agents.position[:, H:]
    routes = {"s0-0": SimpleNamespace(futures=fut[0][None] + [[[0.0, 9.0]]], probabilities=np.array([1.0]), taken=0),
              "s0-1": SimpleNamespace(futures=fut[1][None], probabilities=np.array([1.0]), taken=0)}
    r = evaluate(_perfect([scene]), [(scene, routes)], benchmark="single")
    assert r["synthetic"]["num_alternatives"] == 1 and r["synthetic"]["mode_coverage"] == 0.0
    r = evaluate(_perfect([scene]), [(scene, routes)], benchmark="multi")
    assert r["synthetic"]["num_alternatives"] == 2 and r["synthetic"]["mode_coverage"] == 0.5
