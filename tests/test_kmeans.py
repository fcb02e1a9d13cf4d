"""Batched weighted k-means: scikit-learn's objective, separated blobs, ties, the no-k-means rule."""

from __future__ import annotations

import numpy as np
import pytest

from imr.inference.kmeans import batched_weighted_kmeans, kmeans_labels


def _inertia(X: np.ndarray, w: np.ndarray, labels: np.ndarray) -> float:
    """Weighted within-cluster sum of squares of one problem ``X [N, F]`` under ``labels [N]``."""
    total = 0.0
    for c in np.unique(labels):
        sel = labels == c
        centre = (w[sel, None] * X[sel]).sum(0) / max(w[sel].sum(), 1e-300)
        total += float((w[sel] * ((X[sel] - centre) ** 2).sum(1)).sum())
    return total


def _fans(rng, P=40, N=40, F=12):
    """``P`` problems shaped like the ETH/UCY merge: two views of 20 modes, 6 points of x/y."""
    X = rng.normal(size=(P, 1, F)) * 3 + np.cumsum(rng.normal(size=(P, N, F)) * 0.3, axis=-1)
    return X, rng.dirichlet(np.ones(N) * 0.5, size=P)


def test_objective_level_with_sklearn():
    X, w = _fans(np.random.default_rng(0))
    ours = kmeans_labels(X, w, 20, algorithm="batched")
    ref = kmeans_labels(X, w, 20, algorithm="sklearn")
    ratio = np.array([_inertia(X[p], w[p], ours[p]) / _inertia(X[p], w[p], ref[p]) for p in range(len(X))])
    assert ratio.mean() < 1.01 and ratio.max() < 1.15, ratio  # measured: mean 0.9998, max 1.067 of 200
    assert (ratio <= 1 + 1e-9).mean() > 0.4  # as often better as worse: the same algorithm, other draws


def test_separated_blobs_are_found():
    rng = np.random.default_rng(1)
    P, K, per = 8, 5, 6
    centres = rng.normal(size=(P, K, 4)) * 100
    truth = np.tile(np.repeat(np.arange(K), per), (P, 1))  # [P, N]
    X = centres[np.arange(P)[:, None], truth] + rng.normal(size=(P, K * per, 4)) * 0.1
    labels = batched_weighted_kmeans(X, rng.random((P, K * per)) + 0.1, K, n_init=3)
    for p in range(P):  # the same partition, whatever the numbering
        pairs = set(zip(truth[p], labels[p]))
        assert len(pairs) == K and len({b for _, b in pairs}) == K


def test_identical_rows_share_a_label_and_zero_weights_are_fine():
    rng = np.random.default_rng(2)
    X, w = _fans(rng, P=10)
    X[:, 20:] = X[:, :20]  # the second view repeats the first
    w[:, 30:] = 0.0  # and some candidates weigh nothing
    labels = kmeans_labels(X, w, 8)
    np.testing.assert_array_equal(labels[:, 20:], labels[:, :20])
    assert labels.min() >= 0 and labels.max() < 8


def test_deterministic_for_a_seed():
    X, w = _fans(np.random.default_rng(3), P=6)
    a = kmeans_labels(X, w, 20, seed=5, n_init=4)
    np.testing.assert_array_equal(a, kmeans_labels(X, w, 20, seed=5, n_init=4))


def test_few_distinct_rows_or_no_weight_skip_kmeans():
    X = np.array([[[1.0], [2.0], [1.0], [3.0]], [[5.0], [4.0], [5.0], [6.0]]])  # [2, 4, 1]: 3 distinct each
    w = np.array([[0.1, 0.2, 0.3, 0.4], [0.0, 0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(kmeans_labels(X, w, 3), [[0, 1, 0, 2], [0, 1, 0, 2]])
    labels = kmeans_labels(X, w, 2)  # problem 0 is clustered; problem 1 has no weight: its distinct rows
    np.testing.assert_array_equal(labels[1], [0, 1, 0, 2])
    assert labels[0, 0] == labels[0, 2] and len(set(labels[0])) == 2


def test_bad_input():
    with pytest.raises(ValueError, match="X must be"):
        batched_weighted_kmeans(np.zeros((3, 4)), np.ones((3, 4)), 2)
    with pytest.raises(ValueError, match="non-negative"):
        batched_weighted_kmeans(np.zeros((1, 4, 2)), -np.ones((1, 4)), 2)
    with pytest.raises(ValueError, match="algorithm must be one of"):
        kmeans_labels(np.zeros((1, 4, 2)), np.ones((1, 4)), 2, algorithm="faiss")
