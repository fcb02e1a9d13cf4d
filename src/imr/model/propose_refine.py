"""QCNet-style propose-and-refine decoder: the baseline variant under the same encoder.

Proposal: world queries ``F_0`` run through one interaction block ``S`` times (recurrent
steps, shared weights); each step emits the next ``T_f / S`` displacements, accumulated into
positions (``cumsum``; scales accumulate too, as in QCNet). Refinement: the detached
proposal is re-embedded (`TrajectoryEncoder`) as the new query, goes through a second block,
and a head emits per-step offsets, accumulated and added to the proposal. Returns I = 2 iterations (proposal,
refinement); ``iterations = 1`` stops after the proposal.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from imr.model.blocks import (
    InteractionBlock, SegmentHead, TrajectoryEncoder, WorldScorer, accumulate,
)
from imr.model.config import ModelConfig
from imr.model.context import DecoderContext
from imr.model.decoder import QueryInit, finish
from imr.model.layers import Float32MLP, maybe_checkpoint


class ProposeRefineDecoder(nn.Module):
    """``forward(ctx, iterations in {1, 2}) -> (loc, scale, world_logits, mode_logits)``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.query_init = QueryInit(cfg)
        self.propose_block = InteractionBlock(cfg)
        self.propose_head = SegmentHead(cfg, cfg.segment_length)
        self.traj_encoder = TrajectoryEncoder(cfg)
        self.refine_block = InteractionBlock(cfg)
        self.refine_head = SegmentHead(cfg, cfg.num_future)
        self.scorer = WorldScorer(cfg)
        self.mode_head = Float32MLP(cfg.hidden_dim, cfg.hidden_dim, 1)

    def _run(self, block: InteractionBlock, h: torch.Tensor, ctx: DecoderContext,
             pre) -> torch.Tensor:
        return maybe_checkpoint(self.cfg.recompute_decoder_blocks,
                                lambda h_: block(h_, ctx, pre), h)

    def forward(self, ctx: DecoderContext, iterations: int, base: torch.Tensor | None = None,
                turn: torch.Tensor | None = None, unit: torch.Tensor | None = None):
        """``base [M, K, T_f, 2] | None``: what the proposal is relative to (None: origin);
        ``turn [K] | None``: each world's frame for the proposal (`accumulate`); the refinement
        offsets are in the agent frame; ``unit [M, 1, 1, 1] | None``: metres per head output
        unit, for both stages."""
        cfg = self.cfg
        h = self.query_init(ctx)  # [M, K, D]
        pre = self.propose_block.prepare(ctx)
        steps, incs = [], []
        for _ in range(cfg.num_segments):
            h = self._run(self.propose_block, h, ctx, pre)
            d, inc = self.propose_head(h)  # [M, K, T_f/S, 2]
            steps.append(d)
            incs.append(inc)
        loc0, scale0 = accumulate(steps, incs, cfg.min_scale, base, turn, unit)  # [M, K, T_f, 2]
        locs, out_scales = [loc0], [scale0]
        if iterations > 1:
            h = self.traj_encoder(loc0.detach())  # [M, K, D]
            h = self._run(self.refine_block, h, ctx, self.refine_block.prepare(ctx))
            off, inc = self.refine_head(h)
            off, scale1 = accumulate([off], [inc], cfg.min_scale, unit=unit)
            locs.append(loc0.detach() + off)
            out_scales.append(scale1)
        return finish(ctx, locs, out_scales, h, self.scorer, self.mode_head)
