"""Training / validation metrics in torch (a `torchmetrics.Metric`, DDP-ready).

The definitions, the displacement rule (ADE over the valid steps, FDE at the last valid step)
and the names are `imr.evaluation.metrics`'s, stated once in its docstring; this module
implements them in torch (`displacement_errors`, `final_displacement`, which the loss reuses).
`tests/test_metrics_torch.py` checks them against that module and the official ``av2`` functions.

`ForecastMetrics` scores the final decoder iteration (``pred.loc[-1]``) against the targets.
Distances are computed in agent frames (they do not depend on the frame); collisions, which
compare agents with each other, in each scene's frame via `imr.geometry.to_global`. Which cases
count:

- **single-agent** cases are focal agents (``batch.focal_index``); a scene without a focal
  track (e.g. ETH/UCY) contributes every scored agent as its own single-agent case, ranking its
  K modes with ``softmax(mode_logits)``.
- **multi-agent** cases are scenes; their actors are the scored agents (``score_mask``), sharing
  the K worlds ranked by ``softmax(world_logits)``; actorMR / actorCR are pooled over all actors
  of the dataset.
- Only agents whose **final** future step is observed are scored (AV2's scored tracks always
  are, and then the last valid step is the final one); others are skipped by every metric.
- If a prediction has more than ``num_modes`` outputs, the ``num_modes`` most probable are kept
  and their probabilities renormalised.
- A metric without any case (e.g. no focal agent seen) is NaN.
"""

from __future__ import annotations

import torch
from torchmetrics import Metric

from imr import constants
from imr.batch import Batch, Prediction
from imr.evaluation.metrics import AdeOf, check_choice
from imr.geometry import to_global

_SINGLE = ("sa_cases", "sa_ade", "sa_fde", "sa_miss", "sa_brier", "sa_ade1", "sa_fde1", "sa_miss1")
_MULTI = (
    "ma_scenes", "ma_actors", "ma_ade", "ma_fde", "ma_brier", "ma_miss", "ma_collide",
    "ma_ade1", "ma_fde1", "ma_miss1",
)  # fmt: skip


def top_k_modes(
    loc: torch.Tensor, prob: torch.Tensor, k: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Keep the ``k`` most probable of K outputs and renormalise their probabilities.

    loc [..., K, T, 2], prob [..., K] -> ([..., k, T, 2], [..., k]); unchanged if K <= k.
    """
    if prob.shape[-1] <= k:
        return loc, prob
    top_p, idx = prob.topk(k, dim=-1)  # [..., k]
    top_loc = loc.gather(-3, idx[..., None, None].expand(*idx.shape, *loc.shape[-2:]))
    return top_loc, top_p / top_p.sum(-1, keepdim=True).clamp(min=1e-12)


def last_valid_index(valid: torch.Tensor) -> torch.Tensor:
    """Index of the last True along the last axis. valid [..., T] -> [...] int64 (0 if none)."""
    t = valid.shape[-1]
    steps = torch.arange(t, device=valid.device).expand_as(valid)
    return torch.where(valid, steps, torch.zeros_like(steps)).amax(-1)


def final_displacement(
    loc: torch.Tensor, target: torch.Tensor, valid: torch.Tensor
) -> torch.Tensor:
    """FDE at each agent's last valid step (step 0 where none is valid).

    loc [..., K, T, 2], target [..., T, 2], valid [..., T] -> [..., K].
    """
    idx = last_valid_index(valid)  # [...]
    k = loc.shape[-3]
    g = target.gather(-2, idx[..., None, None].expand(*idx.shape, 1, 2))[..., 0, :]  # [..., 2]
    y = loc.gather(-2, idx[..., None, None, None].expand(*idx.shape, k, 1, 2))[..., 0, :]
    return torch.linalg.vector_norm(y - g[..., None, :], dim=-1)  # [..., K]


def displacement_errors(
    loc: torch.Tensor, target: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """ADE over the valid steps (0 where none is) and FDE at the last valid step.

    loc [..., K, T, 2], target [..., T, 2], valid [..., T] -> (ade [..., K], fde [..., K]).
    """
    d = torch.linalg.vector_norm(loc - target[..., None, :, :], dim=-1)  # [..., K, T]
    v = valid[..., None, :]
    ade = torch.where(v, d, torch.zeros_like(d)).sum(-1) / v.sum(-1).clamp(min=1)
    return ade, final_displacement(loc, target, valid)


def _pick(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x [..., K] at idx [...] -> [...]."""
    return x.gather(-1, idx[..., None])[..., 0]


class ForecastMetrics(Metric):
    """AV2 single- and multi-agent metrics at K = ``num_modes`` and K = 1, accumulated as sums
    and counts (``dist_reduce_fx="sum"``) so that DDP reduction is exact."""

    full_state_update = False
    higher_is_better = False
    is_differentiable = False

    def __init__(
        self,
        num_modes: int = constants.AV2_MAX_WORLDS,
        miss_threshold: float = constants.AV2_MISS_THRESHOLD_M,
        collision_threshold: float = constants.AV2_COLLISION_THRESHOLD_M,
        ade_of: AdeOf = "fde",
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        check_choice("ForecastMetrics: ade_of", ade_of, AdeOf)
        self.num_modes = int(num_modes)
        self.miss_threshold = float(miss_threshold)
        self.collision_threshold = float(collision_threshold)
        self.ade_of = ade_of
        for name in _SINGLE + _MULTI:
            self.add_state(name, default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def _add(self, name: str, value: torch.Tensor) -> None:
        setattr(self, name, getattr(self, name) + value.detach().to(torch.float64).sum())

    @torch.no_grad()
    def update(self, pred: Prediction, batch: Batch) -> None:  # type: ignore[override]
        """pred.loc [I, B, A, K, T_f, 2] (final iteration used), pred.mode_logits [B, A, K],
        pred.world_logits [B, K]; batch.target [B, A, T_f, 2], target_valid, score_mask,
        predict_mask, focal_index, agent_origin / agent_theta / origin."""
        loc = pred.loc[-1].float()  # [B, A, K, T, 2]
        b, a, _, t, _ = loc.shape
        if tuple(batch.target.shape) != (b, a, t, 2):
            raise ValueError(
                f"ForecastMetrics.update: batch.target {tuple(batch.target.shape)} does not match "
                f"pred.loc[-1] {tuple(loc.shape)}; was the prediction made from this batch?"
            )
        valid = batch.target_valid & batch.predict_mask[..., None]  # [B, A, T]
        scorable = valid[..., -1]  # [B, A] final step observed
        target = torch.where(valid[..., None], batch.target.float(), torch.zeros_like(loc[:, :, 0]))
        self._update_single(loc, pred.mode_logits.float(), target, valid, scorable, batch)
        self._update_multi(loc, pred.world_logits.float(), target, valid, scorable, batch)

    def _update_single(self, loc, mode_logits, target, valid, scorable, batch: Batch) -> None:
        b, a = scorable.shape
        has_focal = batch.focal_index >= 0  # [B]
        focal = torch.zeros(b, a, dtype=torch.bool, device=loc.device)
        rows = torch.nonzero(has_focal).flatten()
        focal[rows, batch.focal_index[rows]] = True
        cases = torch.where(has_focal[:, None], focal, batch.score_mask) & scorable  # [B, A]
        if not cases.any():
            return
        loc_c, prob = top_k_modes(loc[cases], mode_logits[cases].softmax(-1), self.num_modes)
        ade, fde = displacement_errors(loc_c, target[cases], valid[cases])  # [C, K]
        best = fde.argmin(-1)  # [C]
        top = prob.argmax(-1)
        min_fde = _pick(fde, best)
        min_ade = _pick(ade, best) if self.ade_of == "fde" else ade.amin(-1)
        self._add("sa_cases", torch.ones_like(min_fde))
        self._add("sa_fde", min_fde)
        self._add("sa_ade", min_ade)
        self._add("sa_miss", min_fde > self.miss_threshold)
        self._add("sa_brier", min_fde + (1.0 - _pick(prob, best)) ** 2)
        self._add("sa_fde1", _pick(fde, top))
        self._add("sa_ade1", _pick(ade, top))
        self._add("sa_miss1", _pick(fde, top) > self.miss_threshold)

    def _update_multi(self, loc, world_logits, target, valid, scorable, batch: Batch) -> None:
        actors = batch.score_mask & scorable  # [B, A]
        scenes = actors.any(-1)  # [B]
        if not scenes.any():
            return
        loc, act = loc[scenes], actors[scenes]  # [S, A, K, T, 2], [S, A]
        target, valid = target[scenes], valid[scenes]
        # worlds are shared by a scene's agents: select them once per scene
        prob = world_logits[scenes].softmax(-1)  # [S, K]
        if prob.shape[-1] > self.num_modes:
            _, idx = prob.topk(self.num_modes, dim=-1)  # [S, k]
            g = idx[:, None, :, None, None].expand(-1, loc.shape[1], -1, *loc.shape[-2:])
            loc = loc.gather(2, g)
            prob = prob.gather(-1, idx)
            prob = prob / prob.sum(-1, keepdim=True).clamp(min=1e-12)
        ade, fde = displacement_errors(loc, target, valid)  # [S, A, K]
        w = act[..., None].float()
        n = act.sum(-1, keepdim=True).float()  # [S, 1]
        world_fde = (fde * w).sum(1) / n  # [S, K]
        world_ade = (ade * w).sum(1) / n
        best = world_fde.argmin(-1)  # [S]
        top = prob.argmax(-1)
        min_fde = _pick(world_fde, best)
        self._add("ma_scenes", torch.ones_like(min_fde))
        self._add("ma_actors", n)
        self._add("ma_fde", min_fde)
        by_fde = self.ade_of == "fde"
        self._add("ma_ade", _pick(world_ade, best) if by_fde else world_ade.amin(-1))
        self._add("ma_brier", min_fde + (1.0 - _pick(prob, best)) ** 2)
        self._add("ma_fde1", _pick(world_fde, top))
        self._add("ma_ade1", _pick(world_ade, top))
        per_actor = lambda x, k: _pick(x, k[:, None].expand_as(act))  # noqa: E731  [S, A]
        self._add("ma_miss", (per_actor(fde, best) > self.miss_threshold) & act)
        self._add("ma_miss1", (per_actor(fde, top) > self.miss_threshold) & act)
        # collisions in the best world, in each scene's frame (float64 for exact frame changes)
        s_idx = torch.nonzero(scenes).flatten()
        g = best[:, None, None, None, None].expand(-1, loc.shape[1], 1, *loc.shape[-2:])
        y = loc.gather(2, g)  # [S, A, 1, T, 2]
        origin = batch.agent_origin[s_idx] - batch.origin[s_idx, None]  # [S, A, 2]
        xy = to_global(y[:, :, 0].double(), origin[:, :, None], batch.agent_theta[s_idx][..., None])
        gap = torch.linalg.vector_norm(xy[:, :, None] - xy[:, None, :], dim=-1)  # [S, A, A, T]
        pair = act[:, :, None] & act[:, None, :]
        pair &= ~torch.eye(act.shape[1], dtype=torch.bool, device=act.device)
        close = ((gap < self.collision_threshold) & pair[..., None]).any(-1).any(-1)  # [S, A]
        self._add("ma_collide", close & act)

    def compute(self) -> dict[str, torch.Tensor]:
        """Averages: single-agent over cases, multi-agent over scenes (MR/CR over actors)."""
        k = self.num_modes
        nan = torch.tensor(float("nan"), dtype=torch.float64, device=self.sa_cases.device)
        div = lambda s, c: s / c if c > 0 else nan  # noqa: E731
        c, s, n = self.sa_cases, self.ma_scenes, self.ma_actors
        return {
            f"minADE{k}": div(self.sa_ade, c),
            f"minFDE{k}": div(self.sa_fde, c),
            f"MR{k}": div(self.sa_miss, c),
            f"brier-minFDE{k}": div(self.sa_brier, c),
            "minADE1": div(self.sa_ade1, c),
            "minFDE1": div(self.sa_fde1, c),
            "MR1": div(self.sa_miss1, c),
            f"avgMinADE{k}": div(self.ma_ade, s),
            f"avgMinFDE{k}": div(self.ma_fde, s),
            f"avgBrierMinFDE{k}": div(self.ma_brier, s),
            f"actorMR{k}": div(self.ma_miss, n),
            f"actorCR{k}": div(self.ma_collide, n),
            "avgMinADE1": div(self.ma_ade1, s),
            "avgMinFDE1": div(self.ma_fde1, s),
            "actorMR1": div(self.ma_miss1, n),
        }
