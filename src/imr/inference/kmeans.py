"""Weighted k-means for many small problems at once (the per-pedestrian merge of an ensemble).

scikit-learn's ``KMeans`` costs ~25 ms a call however small the problem, and a ``mode="single"``
ensemble of ETH/UCY's univ test set is 24 334 problems of 40 candidates each (10 minutes).
`batched_weighted_kmeans` solves ``P`` problems of the same size in one set of array operations,
with the same algorithm scikit-learn runs (Arthur & Vassilvitskii's k-means++ in its greedy form,
``2 + floor(ln K)`` candidates per centre, then Lloyd iterations, the best of ``n_init`` runs by
weighted inertia). It is not bit-for-bit scikit-learn: the random draws differ, and a cluster
left without weight keeps its old centre instead of being moved to a far point. Its inertia is
checked against scikit-learn's in tests/test_kmeans.py.

Identical rows of one problem always share a label (they have the same distances to every
centre, and ties go to the lowest centre index).
"""

from __future__ import annotations

import warnings
from typing import Literal

import numpy as np

KMEANS_ALGORITHMS = ("batched", "sklearn")
"""`kmeans_labels` algorithms: this module's batched k-means, or one scikit-learn call per problem."""

MAX_ITER = 300
"""Lloyd iterations at most (scikit-learn's default); they stop early when no label changes."""


def _sq_dist(X: np.ndarray, C: np.ndarray) -> np.ndarray:
    """``[B, N, M]`` squared distances of rows ``X [B, N, F]`` to rows ``C [B, M, F]``.

    By ``|x|^2 - 2 x.c + |c|^2`` (one batched matrix product), clipped at 0; equal rows of ``X``
    get equal distances, so they still share a label.
    """
    d = (X * X).sum(-1)[:, :, None] - 2.0 * (X @ C.transpose(0, 2, 1)) + (C * C).sum(-1)[:, None, :]
    return np.maximum(d, 0.0)


def _sample(p: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``[B, L]`` indices drawn from the unnormalised distributions ``p [B, N]`` by uniforms ``u [B, L]``."""
    cdf = np.cumsum(p, axis=1)  # [B, N]
    target = u * cdf[:, -1:]  # [B, L]
    idx = (cdf[:, None, :] <= target[:, :, None]).sum(-1)  # first index whose cdf exceeds the target
    return np.minimum(idx, p.shape[1] - 1)


def _kmeans_pp(X: np.ndarray, w: np.ndarray, K: int, rng: np.random.Generator) -> np.ndarray:
    """Greedy k-means++ centres ``[B, K, F]`` of ``X [B, N, F]`` with weights ``w [B, N]``."""
    B, N, _ = X.shape
    trials = 2 + int(np.log(K))
    rows = np.arange(B)
    D = _sq_dist(X, X)  # [B, N, N], every candidate's distances computed once
    # a problem whose weighted points all sit on centres already draws among the rest, uniformly
    first = _sample(np.where(w.sum(1, keepdims=True) > 0, w, 1.0), rng.random((B, 1)))[:, 0]  # [B]
    chosen = [first]  # K x [B] row indices
    closest = D[rows, first]  # [B, N]
    for _ in range(1, K):
        pot = w * closest  # [B, N]
        pot = np.where(pot.sum(1, keepdims=True) > 0, pot, closest > 0)
        cand = _sample(pot, rng.random((B, trials)))  # [B, L]
        d_cand = np.minimum(closest[:, None, :], D[rows[:, None], cand])  # [B, L, N]
        best = np.argmin((d_cand * w[:, None, :]).sum(-1), axis=1)  # [B]
        chosen.append(cand[rows, best])
        closest = d_cand[rows, best]
    return X[rows[:, None], np.stack(chosen, 1)]


def _lloyd(X: np.ndarray, w: np.ndarray, centres: np.ndarray, max_iter: int) -> tuple[np.ndarray, np.ndarray]:
    """Labels ``[B, N]`` and weighted inertia ``[B]`` after Lloyd iterations from ``centres [B, K, F]``."""
    K = centres.shape[1]
    centres = centres.copy()
    labels = np.argmin(_sq_dist(X, centres), axis=2)  # [B, N]
    active = np.arange(len(X))  # problems whose labels still change
    for _ in range(max_iter):
        Xa, wa, la = X[active], w[active], labels[active]
        onehot = (la[:, :, None] == np.arange(K)) * wa[:, :, None]  # [B', N, K]
        mass = onehot.sum(1)  # [B', K]
        sums = onehot.transpose(0, 2, 1) @ Xa  # [B', K, F]
        ca = centres[active]
        ca = np.where(mass[:, :, None] > 0, sums / np.maximum(mass, 1e-300)[:, :, None], ca)
        centres[active] = ca
        new = np.argmin(_sq_dist(Xa, ca), axis=2)
        changed = (new != la).any(1)
        labels[active] = new
        active = active[changed]
        if len(active) == 0:
            break
    d = _sq_dist(X, centres)
    inertia = (np.take_along_axis(d, labels[:, :, None], 2)[..., 0] * w).sum(1)
    return labels, inertia


def batched_weighted_kmeans(
    X: np.ndarray, w: np.ndarray, num_clusters: int, seed: int = 0, n_init: int = 10, max_iter: int = MAX_ITER
) -> np.ndarray:
    """Labels ``[P, N]`` in ``0 .. num_clusters - 1`` of ``P`` problems ``X [P, N, F]`` with weights ``w [P, N]``.

    Every problem needs more than ``num_clusters`` distinct rows (`kmeans_labels` handles the
    others). Deterministic for a given ``seed`` and input (the same problem in another batch may
    draw differently).
    """
    X, w = np.asarray(X, np.float64), np.asarray(w, np.float64)
    if X.ndim != 3 or w.shape != X.shape[:2]:
        raise ValueError(f"batched_weighted_kmeans: X must be [P, N, F] and w [P, N], got {X.shape} and {w.shape}")
    if np.any(w < 0):
        raise ValueError("batched_weighted_kmeans: weights must be non-negative")
    P, N, F = X.shape
    if P == 0:
        return np.zeros((0, N), np.int64)
    rng = np.random.default_rng(seed)
    Xr = np.repeat(X, n_init, axis=0)  # [P * R, N, F], problem-major
    wr = np.repeat(w, n_init, axis=0)
    labels, inertia = _lloyd(Xr, wr, _kmeans_pp(Xr, wr, num_clusters, rng), max_iter)
    best = np.argmin(inertia.reshape(P, n_init), axis=1)  # first of the equal best
    return labels.reshape(P, n_init, N)[np.arange(P), best].astype(np.int64)


def _distinct_labels(X: np.ndarray, w: np.ndarray, num_clusters: int) -> np.ndarray | None:
    """Labels ``[N]`` of one problem that needs no k-means (at most ``num_clusters`` distinct rows,
    or no weight): the distinct rows numbered in order of first appearance. None otherwise."""
    _, first, inverse = np.unique(X, axis=0, return_index=True, return_inverse=True)
    if len(first) > num_clusters and w.sum() > 0:
        return None
    rank = np.argsort(np.argsort(first, kind="stable"), kind="stable")  # distinct row -> order of first appearance
    return rank[inverse.reshape(-1)]


def _sklearn_labels(X: np.ndarray, w: np.ndarray, num_clusters: int, seed: int, n_init: int) -> np.ndarray:
    """Labels ``[N]`` of one problem by ``sklearn.cluster.KMeans``."""
    from sklearn.cluster import KMeans  # lazy: scikit-learn is slow to import

    with warnings.catch_warnings():  # zero-weight duplicates can leave a cluster empty; handled by the caller
        warnings.simplefilter("ignore")
        km = KMeans(n_clusters=num_clusters, n_init=n_init, random_state=seed).fit(X, sample_weight=w)
    return km.labels_.astype(np.int64)


def kmeans_labels(
    X: np.ndarray, w: np.ndarray, num_clusters: int, seed: int = 0, n_init: int = 10,
    algorithm: Literal["batched", "sklearn"] = "batched",
) -> np.ndarray:
    """Cluster labels ``[P, N]`` of ``P`` problems ``X [P, N, F]`` with weights ``w [P, N]``.

    Identical rows of a problem always share a label. A problem with at most ``num_clusters``
    distinct rows (or no weight) is not clustered: its labels are its distinct rows, numbered in
    order of first appearance. The others go to `batched_weighted_kmeans` together, or to
    scikit-learn's ``KMeans(num_clusters, n_init=n_init, random_state=seed)`` one at a time.
    """
    if algorithm not in KMEANS_ALGORITHMS:
        raise ValueError(f"k-means algorithm must be one of {KMEANS_ALGORITHMS}, got {algorithm!r}")
    X, w = np.asarray(X, np.float64), np.asarray(w, np.float64)
    labels = np.zeros(X.shape[:2], np.int64)
    todo = []
    for p in range(len(X)):
        if (direct := _distinct_labels(X[p], w[p], num_clusters)) is not None:
            labels[p] = direct
        else:
            todo.append(p)
    if todo and algorithm == "batched":
        labels[todo] = batched_weighted_kmeans(X[todo], w[todo], num_clusters, seed, n_init)
    elif todo:
        for p in todo:
            labels[p] = _sklearn_labels(X[p], w[p], num_clusters, seed, n_init)
    return labels
