"""Argoverse 2 motion-forecasting metrics in numpy (single- and multi-agent).

This docstring is the one statement of the metric definitions; `imr.evaluation.metrics_torch`
(training-time, torch) implements the same ones and `tests/test_metrics_torch.py` checks that the
two agree on random inputs with partially observed futures.

Shapes: ``N`` agents (single-agent), ``M`` scored actors of one scene (multi-agent),
``K`` predicted modes / worlds, ``T`` future steps. Metric names are the AV2 leaderboard's with
``K`` appended (``minFDE6``, ``brier-minFDE6``, ``avgBrierMinFDE6``, ``actorMR6`` for K = 6);
the ``1`` variants use the most likely mode/world.

**Displacements** (the rule every metric, the torch twin and the loss's winner selection use):
``ADE`` is the mean distance over the valid future steps; ``FDE`` is the distance at the **last
valid** future step, which is the final step whenever the final step is observed (AV2's scored
tracks always are). On full futures this equals ``av2.datasets.motion_forecasting.eval.metrics``
(``tests/test_metrics.py``); on partial ones it equals the av2 functions applied to the valid
prefix. An agent without any valid future step gets NaN and must be left out by the caller.

Definitions:

- single-agent, per agent: ``minFDE_K = min_k FDE[k]``; ``minADE_K`` = ADE at the minFDE mode
  (``ade_of="fde"``, the convention of the AV1/AV2 challenges and QCNet) or ``min_k ADE[k]``
  (``ade_of="own"``); ``MR_K`` = ``minFDE_K > 2 m``; ``brier-minFDE_K = FDE + (1 - p)^2`` at the
  minFDE mode with ``p`` normalised over the K modes; ``*1`` = the same for the top mode only.
  Averaged over agents.
- multi-agent, per scene: ``worldFDE[k]`` / ``worldADE[k]`` = mean over actors of FDE / ADE in
  world k; best world ``k* = argmin worldFDE``; ``avgMinFDE_K = worldFDE[k*]``; ``avgMinADE_K`` =
  ``worldADE[k*]`` (``ade_of="fde"``) or ``min_k worldADE`` (``ade_of="own"``);
  ``avgBrierMinFDE_K = worldFDE[k*] + (1 - p[k*])^2``; ``*1`` at the most likely world.
  Averaged over scenes. ``actorMR_K``: actors whose FDE in world k* exceeds 2 m; ``actorCR_K``:
  actors that come within 1 m of another scored actor at the same step in world k*. Both are
  pooled over all actors of the dataset (``pooling="actor"``, default) or averaged per scene
  first (``pooling="scene"``); the official server's choice is not published.
"""

from __future__ import annotations

from typing import Any, Iterable, Literal, get_args

import numpy as np

from imr.constants import AV2_COLLISION_THRESHOLD_M, AV2_MISS_THRESHOLD_M

AdeOf = Literal["fde", "own"]
Pooling = Literal["actor", "scene"]


def displacement_errors(
    traj: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """ADE and FDE ``[..., K]`` of ``traj [..., K, T, 2]`` against ``gt [..., T, 2]`` (module doc).

    ``valid [..., T]`` (optional, None = all valid) masks ground-truth steps; NaN where an agent
    has no valid step.
    """
    dist = np.linalg.norm(traj - gt[..., None, :, :], axis=-1)  # [..., K, T]
    if valid is None:
        return dist.mean(-1), dist[..., -1]
    valid = np.asarray(valid, dtype=bool)
    n = valid.sum(-1)  # [...]
    with np.errstate(invalid="ignore", divide="ignore"):
        ade = np.where(valid[..., None, :], dist, 0.0).sum(-1) / n[..., None]  # [..., K]
    last = valid.shape[-1] - 1 - np.argmax(valid[..., ::-1], axis=-1)  # [...]
    fde = np.take_along_axis(dist, np.broadcast_to(last[..., None, None], dist.shape[:-1] + (1,)), -1)[..., 0]
    fde = np.where(n[..., None] > 0, fde, np.nan)
    ade = np.where(n[..., None] > 0, ade, np.nan)
    return ade, fde


def check_choice(name: str, value: str, choices: Any) -> None:
    """Raise ``ValueError`` unless ``value`` is one of the ``Literal`` type ``choices``."""
    allowed = get_args(choices)
    if value not in allowed:
        raise ValueError(f"{name} must be {' or '.join(map(repr, allowed))}, got {value!r}")


def _normalise(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    if (p < 0).any() or not np.isfinite(p).all():
        raise ValueError(f"probabilities must be finite and >= 0, got min {p.min()}")
    return p / p.sum(-1, keepdims=True)


# --- single-agent -------------------------------------------------------------------------


def single_agent_errors(
    traj: np.ndarray,
    gt: np.ndarray,
    prob: np.ndarray,
    valid: np.ndarray | None = None,
    ade_of: AdeOf = "fde",
    miss_threshold: float = AV2_MISS_THRESHOLD_M,
) -> dict[str, np.ndarray]:
    """Per-agent single-agent metrics ``[N]`` of ``traj [N, K, T, 2]``, ``gt [N, T, 2]``, ``prob [N, K]``."""
    check_choice("ade_of", ade_of, AdeOf)
    K = traj.shape[1]
    ade, fde = displacement_errors(traj, gt, valid)  # [N, K]
    p = _normalise(prob)  # [N, K]
    rows = np.arange(traj.shape[0])
    best = np.argmin(fde, -1)  # [N]
    top = np.argmax(p, -1)  # [N]
    min_fde = fde[rows, best]
    out = {
        f"minFDE{K}": min_fde,
        f"minADE{K}": ade[rows, best] if ade_of == "fde" else ade.min(-1),
        f"MR{K}": (min_fde > miss_threshold).astype(np.float64),
        f"brier-minFDE{K}": min_fde + (1.0 - p[rows, best]) ** 2,
        "minFDE1": fde[rows, top],
        "minADE1": ade[rows, top],
        "MR1": (fde[rows, top] > miss_threshold).astype(np.float64),
    }
    return out


def single_agent_metrics(
    traj: np.ndarray,
    gt: np.ndarray,
    prob: np.ndarray,
    valid: np.ndarray | None = None,
    ade_of: AdeOf = "fde",
) -> dict[str, float]:
    """Single-agent metrics averaged over the ``N`` agents (see `single_agent_errors`)."""
    errs = single_agent_errors(traj, gt, prob, valid, ade_of)
    return {k: float(np.mean(v)) for k, v in errs.items()} | {"num_agents": int(traj.shape[0])}


# --- multi-agent --------------------------------------------------------------------------


def collisions(world_traj: np.ndarray, threshold: float = AV2_COLLISION_THRESHOLD_M) -> np.ndarray:
    """``[M, K]`` bool: actor m comes within ``threshold`` of another actor at one step of world k.

    ``world_traj [M, K, T, 2]``; the same as av2's ``compute_world_collisions``.
    """
    M = world_traj.shape[0]
    d = np.linalg.norm(world_traj[:, None] - world_traj[None, :], axis=-1)  # [M, M, K, T]
    d[np.arange(M), np.arange(M)] = np.inf
    return d.min(-1).min(1) < threshold  # [M, K]


def world_errors(
    traj: np.ndarray,
    gt: np.ndarray,
    world_prob: np.ndarray,
    valid: np.ndarray | None = None,
    ade_of: AdeOf = "fde",
    miss_threshold: float = AV2_MISS_THRESHOLD_M,
    collision_threshold: float = AV2_COLLISION_THRESHOLD_M,
) -> dict[str, float | np.ndarray]:
    """Multi-agent metrics of one scene: ``traj [M, K, T, 2]``, ``gt [M, T, 2]``, ``world_prob [K]``.

    Returns scene values (floats) and per-actor ``missed`` / ``collided`` ``[M]`` at the best world.
    """
    check_choice("ade_of", ade_of, AdeOf)
    K = traj.shape[1]
    ade, fde = displacement_errors(traj, gt, valid)  # [M, K]
    world_ade, world_fde = ade.mean(0), fde.mean(0)  # [K]
    p = _normalise(world_prob)  # [K]
    best, top = int(np.argmin(world_fde)), int(np.argmax(p))
    return {
        f"avgMinFDE{K}": float(world_fde[best]),
        "avgMinFDE1": float(world_fde[top]),
        f"avgMinADE{K}": float(world_ade[best] if ade_of == "fde" else world_ade.min()),
        "avgMinADE1": float(world_ade[top]),
        f"avgBrierMinFDE{K}": float(world_fde[best] + (1.0 - p[best]) ** 2),
        "missed": fde[:, best] > miss_threshold,  # [M]
        "collided": collisions(traj[:, best : best + 1], collision_threshold)[:, 0],  # [M]
    }


def aggregate_world_errors(scenes: Iterable[dict], num_worlds: int, pooling: Pooling = "actor") -> dict[str, float]:
    """Dataset multi-agent metrics from per-scene `world_errors` results."""
    check_choice("pooling", pooling, Pooling)
    scenes = list(scenes)
    K = num_worlds
    if not scenes:
        raise ValueError("no scene with scored actors to evaluate")
    keys = [f"avgMinFDE{K}", "avgMinFDE1", f"avgMinADE{K}", "avgMinADE1", f"avgBrierMinFDE{K}"]
    out = {k: float(np.mean([s[k] for s in scenes])) for k in keys}
    for name, field in ((f"actorMR{K}", "missed"), (f"actorCR{K}", "collided")):
        if pooling == "actor":
            out[name] = float(np.concatenate([s[field] for s in scenes]).mean())
        else:
            out[name] = float(np.mean([s[field].mean() for s in scenes]))
    out["num_scenes"] = len(scenes)
    out["num_actors"] = int(sum(len(s["missed"]) for s in scenes))
    return out
