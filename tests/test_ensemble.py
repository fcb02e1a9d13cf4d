"""Weighted k-means ensembling: identity on identical members, determinism, recovered clusters."""

from __future__ import annotations

import numpy as np
import pytest

from imr.inference.ensemble import default_feature_steps, ensemble
from imr.inference.predictions import PredictionFormatError, PredictionSet, ScenePrediction

T = 60


def _pset(rng, num_scenes=3, K=6, source="") -> PredictionSet:
    scenes = []
    for s in range(num_scenes):
        A = int(rng.integers(1, 4))
        w, m = rng.random(K), rng.random((A, K))
        scenes.append(ScenePrediction(
            f"s{s}", np.array([f"a{a}" for a in range(A)], object), np.array([3] + [2] * (A - 1)),
            rng.normal(size=(A, K, T, 2)) * 10, w / w.sum(), m / m.sum(-1, keepdims=True)))
    return PredictionSet(scenes, K, T, source=source)


def test_feature_steps_are_every_second():
    np.testing.assert_array_equal(default_feature_steps(60), [9, 19, 29, 39, 49, 59])
    assert default_feature_steps(12)[-1] == 11


def test_identical_members_give_back_the_input_multi():
    pset = _pset(np.random.default_rng(0))
    out = ensemble([pset, pset, pset], mode="multi")
    for a, b in zip(pset, out):
        order = np.argsort(-a.world_probability, kind="stable")
        np.testing.assert_allclose(b.world_probability, a.world_probability[order], atol=1e-12)
        np.testing.assert_allclose(b.trajectory, a.trajectory[:, order], atol=1e-9)
        np.testing.assert_allclose(b.mode_probability, a.mode_probability[:, order], atol=1e-12)
        assert list(b.track_id) == list(a.track_id)
        assert np.all(np.diff(b.world_probability) <= 0)


@pytest.mark.parametrize("kmeans", ["batched", "sklearn"])
def test_identical_members_give_back_the_input_single(kmeans):
    pset = _pset(np.random.default_rng(1))
    out = ensemble([pset, pset], mode="single", kmeans=kmeans)
    for a, b in zip(pset, out):
        for i in range(a.num_agents):
            order = np.argsort(-a.mode_probability[i], kind="stable")
            np.testing.assert_allclose(b.mode_probability[i], a.mode_probability[i, order], atol=1e-12)
            np.testing.assert_allclose(b.trajectory[i], a.trajectory[i, order], atol=1e-9)
        assert b.world_probability.sum() == pytest.approx(1.0)


@pytest.mark.parametrize("mode", ["multi", "single"])
def test_different_members_valid_and_deterministic(mode):
    members = [_pset(np.random.default_rng(i), source=f"m{i}") for i in range(3)]
    a = ensemble(members, mode=mode, seed=7, n_init=3)
    b = ensemble(members, mode=mode, seed=7, n_init=3)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.trajectory, y.trajectory)
        np.testing.assert_array_equal(x.world_probability, y.world_probability)
        assert x.world_probability.sum() == pytest.approx(1.0)
        np.testing.assert_allclose(x.mode_probability.sum(-1), 1.0)
    assert a.num_worlds == 6 and a.source == "ensemble(m0; m1; m2)"


@pytest.mark.parametrize("kmeans", ["batched", "sklearn"])
def test_two_separated_clusters_are_recovered(kmeans):
    rng = np.random.default_rng(3)
    left = np.stack([np.linspace(0, -30, T), np.linspace(0, 5, T)], -1)  # [T, 2]
    right = np.stack([np.linspace(0, 30, T), np.linspace(0, -5, T)], -1)
    members, all_traj, all_w = [], [], []
    for m in range(2):  # each member: world 0 goes left, world 1 right, with small noise
        traj = np.stack([left, right])[None] + rng.normal(size=(1, 2, T, 2)) * 0.1  # [1, 2, T, 2]
        w = np.array([0.7, 0.3]) if m == 0 else np.array([0.5, 0.5])
        members.append(PredictionSet([ScenePrediction("s", np.array(["a"], object), np.array([3]), traj, w,
                                                      w[None].copy())], 2, T))
        all_traj.append(traj[0]), all_w.append(w / 2)
    out = ensemble(members, mode="multi", num_clusters=2, kmeans=kmeans).scenes[0]
    np.testing.assert_allclose(out.world_probability, [0.6, 0.4])  # left: (0.7 + 0.5) / 2
    wl = np.array([all_w[0][0], all_w[1][0]])
    expect_left = (wl[0] * all_traj[0][0] + wl[1] * all_traj[1][0]) / wl.sum()
    np.testing.assert_allclose(out.trajectory[0, 0], expect_left, atol=1e-9)
    assert np.linalg.norm(out.trajectory[0, 1, -1] - right[-1]) < 1.0


def test_single_mode_separates_each_agents_modes():
    """Per agent: 40 modes in two tight bundles per member (left, right) merge into the two bundles."""
    rng = np.random.default_rng(5)
    t = np.linspace(0, 1, T)[:, None]
    ends = np.array([[[-20.0, 3.0], [20.0, -3.0]], [[0.0, 25.0], [0.0, -25.0]]])  # [A, 2 bundles, 2]
    members = []
    for _ in range(2):
        side = rng.integers(0, 2, size=(2, 20))  # [A, K] which bundle each mode follows
        traj = ends[np.arange(2)[:, None], side][:, :, None] * t + rng.normal(size=(2, 20, T, 2)) * 0.05
        m = rng.random((2, 20))
        members.append(PredictionSet([ScenePrediction("s", np.array(["a", "b"], object), np.array([3, 3]), traj,
                                                      np.full(20, 0.05), m / m.sum(-1, keepdims=True))], 20, T))
    out = ensemble(members, mode="single", num_clusters=2).scenes[0]
    for a in range(2):
        got = sorted(map(tuple, np.round(out.trajectory[a, :, -1], 0)))
        assert got == sorted(map(tuple, ends[a] + 0.0)), got
        np.testing.assert_allclose(out.mode_probability[a].sum(), 1.0)


def test_members_must_cover_the_same_scenes():
    a, b = _pset(np.random.default_rng(0)), _pset(np.random.default_rng(1), num_scenes=2)
    with pytest.raises(PredictionFormatError, match="other scenes"):
        ensemble([a, b])


def test_fewer_distinct_candidates_than_clusters():
    rng = np.random.default_rng(4)
    traj = np.repeat(rng.normal(size=(2, 1, T, 2)), 6, axis=1)  # every world the same: one distinct candidate
    w = np.array([0.5, 0.5, 0, 0, 0, 0])  # zero-probability worlds too
    m = np.full((2, 6), 1 / 6)
    p = PredictionSet([ScenePrediction("s", np.array(["a", "b"], object), np.array([3, 2]), traj, w, m)], 6, T)
    out = ensemble([p, p], mode="multi").scenes[0]
    np.testing.assert_allclose(out.world_probability, [1, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(out.trajectory, traj, atol=1e-12)
    # two distinct candidates, one with zero weight: both kept, the weightless one last
    traj2 = traj.copy()
    traj2[:, 3:] += 5.0
    w2 = np.array([0.4, 0.3, 0.3, 0, 0, 0])
    p2 = PredictionSet([ScenePrediction("s", np.array(["a", "b"], object), np.array([3, 2]), traj2, w2, m)], 6, T)
    out = ensemble([p2], mode="multi").scenes[0]
    np.testing.assert_allclose(out.world_probability, [1, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(out.trajectory[:, 1], traj2[:, 3], atol=1e-12)
    np.testing.assert_allclose(out.mode_probability.sum(-1), 1.0)
