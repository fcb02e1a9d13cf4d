"""IMR's iterative, segmented decoder (the IMR paper's decoder).

```
F = F_0 = mode_embedding[K] + role_embedding[scored?]          # [M, K, D] query rows
         (+ traj_encoder(anchor) with anchor_query)
for i in range(N):
    if i > 0: F = F_prev + traj_encoder(y.detach())
    h = F
    for j in range(S):                 # block_i shared by the S segments of iteration i
        h = block_i(h); d_j, s_j = head_ij(h)   # per-step displacements, scale increments
    y = start + cumsum(cat(d_j)); F_prev = h   # agent-frame positions; every y is an output
world_logits = scorer(F_prev); mode_logits = mode_head(F_prev)
```
``start`` is ``base``: the origin (the agent at ``T_h - 1``) in the paper form, or the world's
kinematic anchor (`imr.model.anchors`); with ``refine: offset`` it is the previous iteration's
``y`` (detached) for every iteration after the first. With ``world_frames: fan`` each world's
cumsum is turned by its own angle first; with ``step_unit: speed`` the heads' outputs are in
units of the agent's last step. The re-encoder sees the whole trajectory ``y``.
K-independent keys/values are prepared once per block and reused by all its segments.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from imr.model.blocks import (
    InteractionBlock, SegmentHead, TrajectoryEncoder, WorldScorer, accumulate,
)
from imr.model.config import ModelConfig
from imr.model.context import DecoderContext
from imr.model.layers import Float32MLP, maybe_checkpoint


class QueryInit(nn.Module):
    """``F_0 [M, K, D]``: learned world embedding (N(0, 0.02)) + scored/context embedding."""

    no_weight_decay = ("mode_emb",)  # an embedding: decay would pull the K worlds together

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.hidden_dim
        self.mode_emb = nn.Parameter(torch.empty(cfg.num_modes, d).normal_(0.0, 0.02))
        self.role_emb = nn.Embedding(2, d)

    def forward(self, ctx: DecoderContext) -> torch.Tensor:
        """``[M, K, D]`` for the query rows of ``ctx``."""
        return self.mode_emb + self.role_emb(ctx.is_scored).unsqueeze(1)


class IterativeDecoder(nn.Module):
    """``forward(ctx, iterations) -> (loc, scale, world_logits, mode_logits)``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.query_init = QueryInit(cfg)
        self.blocks = nn.ModuleList(InteractionBlock(cfg) for _ in range(cfg.num_iterations))
        self.heads = nn.ModuleList(
            nn.ModuleList(SegmentHead(cfg, cfg.segment_length) for _ in range(cfg.num_segments))
            for _ in range(cfg.num_iterations)
        )
        self.traj_encoder = TrajectoryEncoder(cfg)
        self.scorer = WorldScorer(cfg)
        self.mode_head = Float32MLP(cfg.hidden_dim, cfg.hidden_dim, 1)

    def forward(self, ctx: DecoderContext, iterations: int, base: torch.Tensor | None = None,
                turn: torch.Tensor | None = None, unit: torch.Tensor | None = None):
        """``base [M, K, T_f, 2] | None``: what the positions are relative to (None: origin);
        ``turn [K] | None``: each world's frame; ``unit [M, 1, 1, 1] | None``: metres per head
        output unit (`accumulate`)."""
        cfg = self.cfg
        f = self.query_init(ctx)  # [M, K, D]
        if cfg.anchor_query and base is not None:  # each world's query sees its own anchor
            f = f + maybe_checkpoint(cfg.recompute, self.traj_encoder, base)
        locs, scales = [], []
        f_prev, y = None, None
        for i in range(iterations):
            block = self.blocks[i]
            prepared = block.prepare(ctx)
            if i > 0:
                f = f_prev + maybe_checkpoint(cfg.recompute, self.traj_encoder, y.detach())
            h = f
            deltas, incs = [], []
            for head in self.heads[i]:
                h = maybe_checkpoint(cfg.recompute_decoder_blocks,
                                     lambda h_, blk=block, p=prepared: blk(h_, ctx, p), h)
                delta, inc = head(h)  # [M, K, T_f/S, 2]
                deltas.append(delta)
                incs.append(inc)
            start = base if i == 0 or cfg.refine == "absolute" else y.detach()  # [M, K, T_f, 2] | None
            y, scale = accumulate(deltas, incs, cfg.min_scale, start, turn, unit)  # [M, K, T_f, 2]
            locs.append(y)
            scales.append(scale)
            f_prev = h
        return finish(ctx, locs, scales, f_prev, self.scorer, self.mode_head)


def finish(ctx: DecoderContext, locs: list[torch.Tensor], scales: list[torch.Tensor],
           h: torch.Tensor, scorer: WorldScorer, mode_head: nn.Module):
    """Row outputs -> dense ``(loc, scale [I, B, A, K, T_f, 2], world [B, K], mode [B, A, K])``.

    Agents that are not query rows (absent at ``T_h - 1``, never predicted) get loc 0,
    scale 1 and mode logit 0, all finite.
    """
    world_logits = scorer(ctx.to_dense(h), ctx.scorer_mask)  # [B, K]
    mode_logits = ctx.to_dense(mode_head(h).squeeze(-1))  # [B, A, K]
    loc = ctx.to_dense(torch.stack(locs), dim=1)
    scale = ctx.to_dense(torch.stack(scales), fill=1.0, dim=1)
    return loc, scale, world_logits, mode_logits
