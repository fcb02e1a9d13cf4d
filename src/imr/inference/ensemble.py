"""Merge several models' predictions by weighted k-means (QCNeXt's ensemble).

``M`` members with ``K_m`` worlds each give ``C = sum_m K_m`` candidates per scene.

- ``mode="multi"``: a candidate is one member's world. Its weight is the world probability / M;
  its feature is the positions of the scene's scored/focal agents (all common agents if none)
  at ``feature_steps`` (default every second: steps 9, 19, ..., 59), flattened. Weighted
  k-means (k-means++ init, Lloyd iterations, best of ``n_init``; `imr.inference.kmeans`, batched
  or scikit-learn's ``KMeans``) clusters them; each output world is the weighted mean of the full
  trajectories (every agent, every step) of its cluster, with probability = the cluster's
  weight. Mode probabilities follow the same clusters: an agent's mode probability of output
  world c is the sum of its members' mode probabilities in c, divided by M.
- ``mode="single"``: the same per agent, on its own ``C`` modes weighted by mode probability / M.
  There are no joint worlds then; ``world_probability`` is set to the mean over agents of their
  sorted mode probabilities, so "world k" reads as "every agent's k-th most likely mode".

Agents: those every member predicted (order of the first member); categories of the first
member. Every member must cover the same scenes. When a scene has at most ``num_clusters``
distinct candidate features, k-means is skipped and identical candidates are merged directly
(so M identical inputs give back the input); if that leaves fewer than ``num_clusters`` worlds,
the most likely one is repeated with probability 0. Output worlds are sorted by descending
probability (stable, so ties keep candidate order: member order, then world index).
"""

from __future__ import annotations

from typing import Literal, Sequence

import numpy as np

from imr.constants import SCORED_CATEGORIES
from imr.inference.kmeans import kmeans_labels
from imr.inference.predictions import PredictionFormatError, PredictionSet, ScenePrediction


def default_feature_steps(num_future: int, num_points: int = 6) -> np.ndarray:
    """``[num_points]`` step indices, evenly spaced and ending at the last step (9, 19, ..., 59 for 60)."""
    stride = max(1, num_future // num_points)
    return np.arange(stride - 1, num_future, stride)[-num_points:]


def _merge(traj: np.ndarray, w: np.ndarray, labels: np.ndarray, extra: np.ndarray, num_clusters: int):
    """Cluster centres of candidates ``traj [C, ...]`` (weights ``w [C]``), sorted by weight.

    ``extra [C, E]`` is summed per cluster (mode probabilities). Returns centres
    ``[num_clusters, ...]``, probabilities ``[num_clusters]``, summed extra ``[num_clusters, E]``.
    """
    used = np.unique(labels)
    centres, probs, sums = [], [], []
    for c in used:
        sel = labels == c
        wc = w[sel]
        mean_w = wc / wc.sum() if wc.sum() > 0 else np.full(len(wc), 1.0 / len(wc))
        centres.append(np.tensordot(mean_w, traj[sel], axes=1))
        probs.append(wc.sum())
        sums.append(extra[sel].sum(0))
    order = np.argsort(-np.asarray(probs), kind="stable")
    centres, probs, sums = np.stack(centres)[order], np.asarray(probs)[order], np.stack(sums)[order]
    pad = num_clusters - len(used)
    if pad > 0:  # fewer clusters than asked: repeat the most likely one with zero probability
        centres = np.concatenate([centres, np.repeat(centres[:1], pad, 0)])
        probs = np.concatenate([probs, np.zeros(pad)])
        sums = np.concatenate([sums, np.zeros((pad, sums.shape[1]))])
    return centres, probs / probs.sum(), sums


def _members_of_scene(psets: Sequence[PredictionSet], sid: str):
    """Common agents of scene ``sid``: (first member's scene, agent index per member)."""
    scenes = [p.scene(sid) for p in psets]
    common = set.intersection(*(set(map(str, s.track_id)) for s in scenes))
    tracks = [str(t) for t in scenes[0].track_id if str(t) in common]
    if not tracks:
        raise PredictionFormatError(f"scenario {sid}: the ensemble members share no predicted agent")
    return scenes, tracks, [s.agent_index(tracks) for s in scenes]


def ensemble(
    psets: Sequence[PredictionSet],
    mode: Literal["multi", "single"] = "multi",
    num_clusters: int = 6,
    seed: int = 0,
    n_init: int = 10,
    feature_steps: Sequence[int] | None = None,
    kmeans: Literal["batched", "sklearn"] = "batched",
) -> PredictionSet:
    """One `PredictionSet` with ``num_clusters`` worlds from the members ``psets`` (module docstring).

    ``kmeans``: the clustering (`imr.inference.kmeans.kmeans_labels`): ``"batched"`` clusters all
    agents of a scene in one set of array operations, ``"sklearn"`` calls scikit-learn once per
    agent (``mode="single"``) or scene (``"multi"``), 12-15x slower (docs/benchmarks.md).
    """
    if mode not in ("multi", "single"):
        raise ValueError(f"mode must be 'multi' or 'single', got {mode!r}")
    if not psets:
        raise ValueError("ensemble: no prediction sets given")
    T = psets[0].num_future
    for i, p in enumerate(psets):
        if p.num_future != T:
            raise PredictionFormatError(f"ensemble member {i} predicts {p.num_future} steps, member 0 {T}")
        if set(p.scenario_ids) != set(psets[0].scenario_ids):
            diff = sorted(set(p.scenario_ids) ^ set(psets[0].scenario_ids))
            raise PredictionFormatError(f"ensemble member {i} covers other scenes than member 0 (first differences: {diff[:3]})")
    steps = np.asarray(default_feature_steps(T) if feature_steps is None else feature_steps)
    M = len(psets)
    out = []
    for sid in psets[0].scenario_ids:
        scenes, tracks, idx = _members_of_scene(psets, sid)
        traj = np.concatenate([s.trajectory[i].swapaxes(0, 1) for s, i in zip(scenes, idx)])  # [C, A, T, 2]
        mode_p = np.concatenate([s.mode_probability[i].T for s, i in zip(scenes, idx)]) / M  # [C, A]
        category = scenes[0].category[idx[0]]
        if mode == "multi":
            w = np.concatenate([s.world_probability for s in scenes]) / M  # [C]
            feat_agents = np.isin(category, SCORED_CATEGORIES)
            feat_agents = feat_agents if feat_agents.any() else np.ones_like(feat_agents)
            X = traj[:, feat_agents][:, :, steps].reshape(len(w), -1)  # [C, A' * S * 2]
            labels = kmeans_labels(X[None], w[None], num_clusters, seed, n_init, kmeans)[0]
            centres, world_p, mode_sums = _merge(traj, w, labels, mode_p, num_clusters)  # [K, A, T, 2], [K], [K, A]
            trajectory = centres.swapaxes(0, 1)  # [A, K, T, 2]
            mode_prob = mode_sums.T / mode_sums.T.sum(-1, keepdims=True)
        else:
            A = len(tracks)
            trajectory = np.empty((A, num_clusters, T, 2))
            mode_prob = np.empty((A, num_clusters))
            X = traj[:, :, steps].swapaxes(0, 1).reshape(A, len(traj), -1)  # [A, C, S * 2]
            labels = kmeans_labels(X, mode_p.T, num_clusters, seed, n_init, kmeans)  # [A, C]
            for a in range(A):
                trajectory[a], mode_prob[a], _ = _merge(traj[:, a], mode_p[:, a], labels[a], mode_p[:, a : a + 1], num_clusters)
            world_p = mode_prob.mean(0)
            world_p = world_p / world_p.sum()
        out.append(ScenePrediction(sid, np.array(tracks, object), category.copy(), trajectory, world_p, mode_prob))
    source = "ensemble(" + "; ".join(p.source or f"member {i}" for i, p in enumerate(psets)) + ")"
    result = PredictionSet(out, num_worlds=num_clusters, num_future=T, iteration=-1, source=source)
    result.validate("ensemble output")
    return result
