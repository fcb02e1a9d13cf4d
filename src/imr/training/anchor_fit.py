"""Kinematic anchor hypotheses fitted to a training split (``ModelConfig.anchor_hypotheses``).

The hand-set `imr.model.anchors.HYPOTHESES` were made for AV2's vehicles: six of the 20 turn by
1.1-1.5 rad over the horizon, and on ETH/UCY's walkers those worlds almost never hold the best
of 20 (docs/results.md, section 5). A world whose anchor is never near the truth gets no
regression gradient under the winner-takes-all loss, so it stays where it started. The fit puts
the K anchors where the training agents go instead (MultiPath's anchors, in this project's
(speed, turn) form):

1. each training agent's true end point, in its own anchor frame (x along the anchor step,
   `imr.model.anchors.anchor_step_local`, so a still agent uses the floored step as its anchors
   do) and in units of the anchor's straight end point (``T_f`` steps): ``c [N, 2]``;
2. k-means with K clusters over ``c`` (scikit-learn, k-means++, fixed seed);
3. each centre as the (speed scale ``s``, turn ``phi``) whose constant-turn-rate rollout ends
   on it: the chord of that arc points at ``phi / 2`` and has length ``s * sinc(phi / 2)``
   (`imr.geometry.turn_rollout`), so ``phi = 2 atan2(c_y, c_x)`` and ``s = |c| / sinc(phi / 2)``.
   A centre behind the agent (chord angle beyond 90 degrees: pedestrians who turn round, or
   whose held heading points away from where they go) gets a negative speed scale instead, the
   arc run backwards, so that ``|phi| <= pi`` and no anchor loops round a circle.

Worlds are ordered by cluster size (the most common motion first). Fitting reads the training
split only, so a leave-one-out run's anchors never see its held-out scene. Measured on ETH/UCY
(docs/results.md, section 5, `scripts/anchor_coverage.py`): the fitted sets alone cover each
fold's val split better than the hand-set ones and its held-out test scene worse on four of
five folds, so they fit the training scenes' motion more than pedestrians' in general.
"""

from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np
import torch

from imr.batch import Batch
from imr.data.dataset import scene_batches
from imr.model.anchors import anchor_step_local

MIN_STEP_NORM = 1e-6  # metres; an agent without any step (min_step 0, standing) cannot be normalised
DECIMALS = 4  # the fitted values are rounded: they enter run keys through the config


def anchor_frame_ends(batch: Batch, min_step: float) -> np.ndarray:
    """``c [N, 2]``: every scored agent's true end point (full future, a step to normalise by) in
    its anchor frame and in units of ``T_f`` anchor steps, pooled over the batch."""
    step = anchor_step_local(batch, min_step).double()  # [B, A, 2] agent frame
    end = batch.target[:, :, -1].double()  # [B, A, 2] agent frame
    norm = step.norm(dim=-1)  # [B, A]
    keep = batch.score_mask & batch.target_valid.all(-1) & (norm > MIN_STEP_NORM)  # [B, A]
    step, end, norm = step[keep], end[keep], norm[keep]  # [N, 2], [N, 2], [N]
    cos, sin = step[:, 0] / norm, step[:, 1] / norm
    along = cos * end[:, 0] + sin * end[:, 1]
    across = -sin * end[:, 0] + cos * end[:, 1]
    return (torch.stack([along, across], -1) / (norm[:, None] * batch.num_future)).numpy()


def hypotheses_of_centres(centres: np.ndarray) -> tuple[tuple[float, float], ...]:
    """``centres [K, 2]`` (anchor-frame end points in units of the straight anchor) -> the K
    (speed scale, turn) pairs whose rollouts end there (module docstring, step 3)."""
    half = np.arctan2(centres[:, 1], centres[:, 0])  # [K] chord angle
    back = np.abs(half) > math.pi / 2  # behind the agent: the arc run backwards
    half = np.where(back, half - np.copysign(math.pi, half), half)  # now in [-pi/2, pi/2]
    sinc = np.where(np.abs(half) < 1e-9, 1.0, np.sin(half) / np.where(half == 0, 1.0, half))  # >= 2 / pi
    speed = np.where(back, -1.0, 1.0) * np.linalg.norm(centres, axis=-1) / sinc
    return tuple((round(float(s), DECIMALS), round(float(2 * h), DECIMALS)) for s, h in zip(speed, half))


def fit_centres(ends: np.ndarray, num: int, seed: int = 0, n_init: int = 10) -> np.ndarray:
    """``[num, 2]`` k-means centres of ``ends [N, 2]``, largest cluster first."""
    if len(ends) < num:
        raise ValueError(f"fit_hypotheses: {len(ends)} training agents with a full future for {num} anchors")
    from sklearn.cluster import KMeans  # lazy: slow to import, needed only here

    km = KMeans(n_clusters=num, n_init=n_init, random_state=seed).fit(ends)
    sizes = np.bincount(km.labels_, minlength=num)
    return km.cluster_centers_[np.argsort(-sizes, kind="stable")]


def fit_hypotheses(batches: Iterable[Batch], num: int, min_step: float, seed: int = 0
                   ) -> tuple[tuple[float, float], ...]:
    """The ``num`` (speed scale, turn) anchor hypotheses fitted to the scored agents of
    ``batches`` (a training split), for anchors with ``anchor_min_step = min_step``."""
    ends = np.concatenate([anchor_frame_ends(b, min_step) for b in batches])
    return hypotheses_of_centres(fit_centres(ends, num, seed))


def anchor_end_errors(batch: Batch, hypotheses: Sequence[tuple[float, float]], num: int,
                      min_step: float) -> np.ndarray:
    """``[N]``: for every scored agent with a full future, the end-point error of the nearest of
    the first ``num`` anchors of ``hypotheses`` alone (no model): the best of ``num`` an anchor
    set gives before any learning."""
    from imr.model.anchors import anchor_trajectories

    anchors = anchor_trajectories(batch, "kinematic", num, batch.num_future, min_step, hypotheses)  # [B, A, K, T_f, 2]
    err = (anchors[:, :, :, -1] - batch.target[:, :, None, -1].double()).norm(dim=-1).min(-1).values  # [B, A]
    return err[batch.score_mask & batch.target_valid.all(-1)].numpy()


def fit_hypotheses_to_scenes(scenes: Sequence, num: int, min_step: float, seed: int = 0,
                             batch_size: int = 64) -> tuple[tuple[float, float], ...]:
    """`fit_hypotheses` over ``scenes`` (`imr.data.dataset.scene_batches`)."""
    return fit_hypotheses(scene_batches(scenes, batch_size), num, min_step, seed)
