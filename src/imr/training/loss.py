"""IMR's mode-world weighted regression loss and the confidence (focal) losses.

Per decoder iteration ``i``, with ``d[a,k,t] = ||y - g||`` on valid
future steps:

- ``ADE[a,k]`` = masked mean of ``d``, ``MDE[a,k]`` = masked max of ``d``,
  ``c = 0.5 * ADE + 0.5 * MDE`` (detached: winners are a selection, not a gradient path);
- mode winner of each agent: ``argmin_k c[a, k]``;
- world winner of each scene: ``argmin_k sum_a c[a, k]`` over its scored agents, or over all
  its predicted agents when it has no scored one;
- ``L_mode`` / ``L_world``: Laplace NLL ``log(2b) + |y - g| / b`` summed over (x, y), of every
  predicted agent at its mode winner / at its scene's world winner, averaged over all valid
  (agent, step) pairs of the batch (pairs are pooled, so a scene's weight is its number of
  valid agent-steps);
- ``L_reg(i) = w_mode * L_mode(i) + w_world * L_world(i)`` (``w_world`` ramped up from 0 over
  ``world_warmup_steps``, 0 by default; the world term only for iterations
  ``i >= world_from_iteration``, 0 by default); total regression =
  ``sum_i iteration_weights[i] * L_reg(i)`` (all weights 1 by default).

The ablation switch ``regression`` keeps the weights: ``"mode"`` trains on ``w_mode * L_mode``
only, ``"world"`` on ``w_world * L_world`` only; both terms are always returned for logging.

Classification (final iteration only, as the logits come from it): softmax focal loss on
``world_logits [B, K]`` with target = the world of lowest mean FDE over the scene's scored
agents (AV2's multi-agent criterion; all predicted agents if none is scored), averaged over
scenes that have a predicted agent; and on ``mode_logits [B, A, K]`` with each predicted
agent's lowest-FDE mode, averaged over predicted agents. FDE is the metrics' rule
(`imr.evaluation.metrics_torch.final_displacement`: at the last valid step, the final one when
observed). The regression winners differ on purpose: they use the paper's whole-path cost ``c``
above, so that every step of a path, not only its end, decides which mode is trained.

Everything numerical runs in float32 with autocast disabled, whatever the caller's precision.
Padded / missing values in the target are never read (they are replaced before use), so they
cannot leak NaN into the loss or its gradient.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

from imr.batch import Batch, Prediction
from imr.evaluation.metrics_torch import final_displacement


@dataclass(frozen=True)
class LossConfig:
    """Weights of the loss terms. Defaults are the paper's values; configs/av2.yaml mirrors them."""

    regression: Literal["mode", "world", "mode_world"] = "mode_world"
    """which winner-takes-all terms train the trajectories: mode-wise, world-wise, or both"""
    w_mode: float = 0.5
    """weight of the mode-wise (per-agent winner) Laplace NLL"""
    w_world: float = 1.0
    """weight of the world-wise (per-scene winner) Laplace NLL"""
    w_cls_world: float = 1.0
    """weight of the focal loss on world_logits"""
    w_cls_mode: float = 1.0
    """weight of the focal loss on mode_logits (marginal, single-agent confidences)"""
    focal_gamma: float = 2.0
    """focusing parameter of the softmax focal losses (0 = cross-entropy)"""
    iteration_weights: tuple[float, ...] | None = None
    """one weight per decoder iteration for the regression sum; None = 1 for every iteration"""
    world_warmup_steps: int = 0
    """optimiser steps over which the world term's weight grows linearly from 0 to ``w_world``
    (`world_weight`; 0 = full weight from the first step, the paper). A deviation to measure
    for the paper form with ``world_frames: fan``: a straight world wins almost every scene's
    world term and starves the turned worlds (docs/results.md, "Turned world frames"), so the
    mode term may need to spread the worlds first. Measured: it does not; a world term at a
    quarter of its weight already collapses them (docs/results.md, "Offset refinement")."""

    world_from_iteration: int = 0
    """the world term trains decoder iterations ``i >= world_from_iteration`` only (0 = every
    iteration, the paper). A deviation to measure for the paper form with ``world_frames: fan``
    and ``refine: offset``: the first iteration's worlds are spread by the mode term alone (the
    world term starves the turned worlds, docs/results.md), and the later iterations, which
    refine offsets from it, are also trained jointly per scene, for consistent worlds. Measured
    with the fan and ``refine: offset`` at the medium budget: the joint avgMinFDE6 from 7.51
    (mode loss only) to 5.64 m, the focal minFDE6 from 4.79 to 5.57 m; with ``w_mode: 1.0`` as
    well, 5.17 and 3.57 m, both gap goals of issue 10 met (docs/results.md, "The best paper
    form")."""

    def __post_init__(self) -> None:
        if self.world_from_iteration < 0:
            raise ValueError(f"LossConfig: world_from_iteration must be >= 0, got {self.world_from_iteration}")
        if self.world_warmup_steps < 0:
            raise ValueError(f"LossConfig: world_warmup_steps must be >= 0, got {self.world_warmup_steps}")


def world_weight(cfg: LossConfig, step: int | None) -> float:
    """``w_world`` at optimiser step ``step`` under ``cfg.world_warmup_steps`` (None: full)."""
    if cfg.world_warmup_steps == 0 or step is None:
        return cfg.w_world
    return cfg.w_world * min(1.0, step / cfg.world_warmup_steps)


def softmax_focal_loss(
    logits: torch.Tensor, target: torch.Tensor, gamma: float, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean of ``-(1 - p_t)^gamma * log p_t`` with ``p = softmax(logits)``.

    logits [..., K], target [...] int64 in [0, K), mask [...] bool (None = all).
    Returns a scalar: the mean over masked-in entries, 0 (with graph) if there are none.
    """
    with torch.autocast(device_type=logits.device.type, enabled=False):
        logp = F.log_softmax(logits.float(), dim=-1)  # [..., K]
        logp_t = logp.gather(-1, target.clamp(0, logits.shape[-1] - 1)[..., None])[..., 0]
        loss = -((1.0 - logp_t.exp()).clamp(min=0.0) ** gamma) * logp_t  # [...]
        if mask is None:
            return loss.mean() if loss.numel() > 0 else logits.sum() * 0.0
        loss = torch.where(mask, loss, torch.zeros_like(loss))
        return loss.sum() / mask.sum().clamp(min=1)


def laplace_nll(
    loc: torch.Tensor, scale: torch.Tensor, target: torch.Tensor
) -> torch.Tensor:
    """Laplace negative log-likelihood ``log(2b) + |y - g| / b`` summed over the last axis.

    loc, scale, target [..., 2] -> [...].
    """
    return (torch.log(2.0 * scale) + (loc - target).abs() / scale).sum(-1)


def displacement_cost(
    loc: torch.Tensor, target: torch.Tensor, valid: torch.Tensor
) -> torch.Tensor:
    """Winner-selection cost ``0.5 * ADE + 0.5 * MDE`` over valid steps.

    loc [..., K, T, 2], target [..., T, 2], valid [..., T] -> [..., K] (0 where no step is valid).
    """
    d = torch.linalg.vector_norm(loc - target[..., None, :, :], dim=-1)  # [..., K, T]
    v = valid[..., None, :]  # [..., 1, T]
    d = torch.where(v, d, torch.zeros_like(d))
    ade = d.sum(-1) / v.sum(-1).clamp(min=1)
    mde = d.amax(-1) if d.shape[-1] > 0 else d.sum(-1)  # d >= 0, so 0-filled max is the masked max
    return 0.5 * ade + 0.5 * mde


def scene_agent_weights(batch: Batch) -> torch.Tensor:
    """Agents that decide a scene's world: scored ones, or all predicted if none is scored.

    Returns [B, A] bool.
    """
    scored = batch.score_mask & batch.predict_mask
    has_scored = scored.any(-1, keepdim=True)  # [B, 1]
    return torch.where(has_scored, scored, batch.predict_mask)


def _check(pred: Prediction, batch: Batch, cfg: LossConfig) -> None:
    where = "imr.training.loss.compute_loss"
    if pred.loc.dim() != 6 or pred.loc.shape[-1] != 2:
        raise ValueError(
            f"{where}: pred.loc must be [I, B, A, K, T_f, 2], got {tuple(pred.loc.shape)}"
        )
    if pred.scale.shape != pred.loc.shape:
        raise ValueError(
            f"{where}: pred.scale {tuple(pred.scale.shape)} must match "
            f"pred.loc {tuple(pred.loc.shape)}"
        )
    _, b, a, k, t, _ = pred.loc.shape
    if tuple(batch.target.shape) != (b, a, t, 2):
        raise ValueError(
            f"{where}: batch.target {tuple(batch.target.shape)} does not match pred.loc "
            f"{tuple(pred.loc.shape)} (expected [B, A, T_f, 2] = {(b, a, t, 2)}); was the "
            "prediction made from this batch?"
        )
    if tuple(pred.world_logits.shape) != (b, k) or tuple(pred.mode_logits.shape) != (b, a, k):
        raise ValueError(
            f"{where}: world_logits {tuple(pred.world_logits.shape)} / mode_logits "
            f"{tuple(pred.mode_logits.shape)} must be [B, K] = {(b, k)} / [B, A, K] = {(b, a, k)}"
        )
    if cfg.regression != "mode" and cfg.world_from_iteration >= pred.loc.shape[0]:
        raise ValueError(
            f"{where}: LossConfig.world_from_iteration={cfg.world_from_iteration} but the prediction "
            f"has {pred.loc.shape[0]} iterations: no iteration would get the world term"
        )
    if cfg.iteration_weights is not None and len(cfg.iteration_weights) != pred.loc.shape[0]:
        raise ValueError(
            f"{where}: LossConfig.iteration_weights has {len(cfg.iteration_weights)} values but "
            f"the prediction has {pred.loc.shape[0]} iterations; give one weight per iteration"
        )


def compute_loss(pred: Prediction, batch: Batch, cfg: LossConfig,
                 step: int | None = None) -> dict[str, torch.Tensor]:
    """IMR training loss of one batch at optimiser step ``step`` (only read by
    ``cfg.world_warmup_steps``; None = after any warm-up).

    pred.loc / pred.scale [I, B, A, K, T_f, 2], pred.world_logits [B, K],
    pred.mode_logits [B, A, K]; batch.target [B, A, T_f, 2], batch.target_valid [B, A, T_f],
    batch.predict_mask / batch.score_mask [B, A].

    Returns scalars: ``loss`` (total), ``reg`` (weighted regression sum), ``reg_mode`` /
    ``reg_world`` (sum over iterations of L_mode / L_world, unweighted by w_*, weighted by
    iteration_weights), ``reg_{i}`` (L_reg of iteration i as used in the total),
    ``cls_world``, ``cls_mode``.
    """
    _check(pred, batch, cfg)
    n_iter = pred.loc.shape[0]
    iw = cfg.iteration_weights if cfg.iteration_weights is not None else (1.0,) * n_iter
    with torch.autocast(device_type=pred.loc.device.type, enabled=False):
        loc = pred.loc.float()  # [I, B, A, K, T, 2]
        scale = pred.scale.float()
        valid = batch.target_valid & batch.predict_mask[..., None]  # [B, A, T]
        g = batch.target.float()  # [B, A, T, 2]
        target = torch.where(valid[..., None], g, torch.zeros_like(g))
        deciders = scene_agent_weights(batch)  # [B, A]
        n_valid = valid.sum().clamp(min=1)

        with torch.no_grad():
            cost = displacement_cost(loc, target, valid)  # [I, B, A, K]
            mode_best = cost.argmin(-1)  # [I, B, A]
            world_cost = (cost * deciders[..., None].float()).sum(-2)  # [I, B, K]
            world_best = world_cost.argmin(-1)  # [I, B]

        def nll_at(best: torch.Tensor) -> torch.Tensor:  # best [I, B, A] -> [I] masked means
            idx = best[..., None, None, None].expand(*best.shape, 1, *loc.shape[-2:])
            y = loc.gather(3, idx)[:, :, :, 0]  # [I, B, A, T, 2]
            s = scale.gather(3, idx)[:, :, :, 0]
            # padded entries never enter the formula (a zero scale there would give 0 * inf)
            y = torch.where(valid[..., None], y, target)
            s = torch.where(valid[..., None], s, torch.ones_like(s))
            nll = laplace_nll(y, s, target)  # [I, B, A, T]
            nll = torch.where(valid, nll, torch.zeros_like(nll))
            return nll.sum((1, 2, 3)) / n_valid

        l_mode = nll_at(mode_best)  # [I]
        l_world = nll_at(world_best[..., None].expand_as(mode_best))  # [I]
        use_mode = cfg.regression in ("mode", "mode_world")
        use_world = cfg.regression in ("world", "mode_world")
        world_on = torch.arange(n_iter, device=loc.device) >= cfg.world_from_iteration  # [I]
        l_reg = cfg.w_mode * l_mode * use_mode + world_weight(cfg, step) * l_world * use_world * world_on  # [I]
        w = torch.tensor(iw, dtype=torch.float32, device=loc.device)  # [I]

        # classification targets from the final iteration's FDE
        with torch.no_grad():
            fde = final_displacement(loc[-1], target, valid)  # [B, A, K]
            mode_target = fde.argmin(-1)  # [B, A]
            n_dec = deciders.sum(-1, keepdim=True).clamp(min=1)  # [B, 1]
            world_fde = (fde * deciders[..., None].float()).sum(-2) / n_dec  # [B, K]
            world_target = world_fde.argmin(-1)  # [B]
        has_agent = batch.predict_mask.any(-1)  # [B]
        cls_world = softmax_focal_loss(pred.world_logits, world_target, cfg.focal_gamma, has_agent)
        cls_mode = softmax_focal_loss(
            pred.mode_logits, mode_target, cfg.focal_gamma, batch.predict_mask
        )

        reg = (w * l_reg).sum()
        total = reg + cfg.w_cls_world * cls_world + cfg.w_cls_mode * cls_mode
        out = {
            "loss": total,
            "reg": reg,
            "reg_mode": (w * l_mode).sum(),
            "reg_world": (w * l_world).sum(),
            "cls_world": cls_world,
            "cls_mode": cls_mode,
        }
        for i in range(n_iter):
            out[f"reg_{i}"] = l_reg[i]
    return out
