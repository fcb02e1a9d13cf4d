"""What every decoder query may look at, with its relative embeddings, computed once per forward.

Each agent's anchor is its pose at the last observed step ``t = T_h - 1``. Relative
embeddings (history -> anchor, polygon -> anchor, other agent -> anchor) do not depend on
the world index, so they are built once here and reused by every layer, segment and
iteration of the decoder, and broadcast over the K worlds.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from imr.model.config import ModelConfig
from imr.model.layers import FourierEmbedding, embed_pairs, gather_senders, relative_features
from imr.model.neighbors import radius_neighbors


@dataclass
class DecoderContext:
    """K-independent inputs of the decoder. ``T_s`` = decoder history span."""

    x_t: torch.Tensor  # [B, A, T_s, D] encoder tokens of each agent's last T_s steps
    t_valid: torch.Tensor  # [B, A, T_s] bool (and the agent is a query)
    r_t: torch.Tensor  # [B, A, T_s, D] history token relative to the anchor
    x_pl: torch.Tensor | None  # [B, P, D] polygon tokens (None without a map)
    pl_idx: torch.Tensor | None  # [B, A, E_pl]
    pl_valid: torch.Tensor | None  # [B, A, E_pl]
    r_pl: torch.Tensor | None  # [B, A, E_pl, D]
    a_idx: torch.Tensor  # [B, A, E_a] other agents (same world) near the anchor
    a_valid: torch.Tensor  # [B, A, E_a]
    r_a: torch.Tensor  # [B, A, E_a, D]
    query_valid: torch.Tensor  # [B, A] bool, agent present at T_h - 1
    is_scored: torch.Tensor  # [B, A] int64, 1 for SCORED / FOCAL category tracks, else 0
    scorer_mask: torch.Tensor  # [B, A] bool, agents the world scorer reads


class DecoderRelations(nn.Module):
    """Builds `DecoderContext` from the batch and the encoder outputs."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d, f = cfg.hidden_dim, cfg.num_freq_bands
        self.cfg = cfg
        self.r_t_emb = FourierEmbedding(4, d, f)
        self.r_a_emb = FourierEmbedding(3, d, f)
        if cfg.use_map:
            self.r_pl_emb = FourierEmbedding(3, d, f)

    def forward(self, batch, x_a: torch.Tensor, x_pl: torch.Tensor | None) -> DecoderContext:
        """``x_a [B, A, T_h, D]``, ``x_pl [B, P, D] | None`` -> `DecoderContext`."""
        cfg = self.cfg
        compact = cfg.compact_relations
        pos, head = batch.agent_position, batch.agent_heading  # [B, A, T_h, 2], [B, A, T_h]
        valid = batch.agent_valid & batch.agent_mask.unsqueeze(-1)
        t_h = pos.shape[2]
        span = min(cfg.decoder_history_span, t_h)
        query_valid = valid[:, :, -1]  # [B, A]
        p0, h0 = pos[:, :, -1], head[:, :, -1]  # anchors [B, A, 2], [B, A]
        # own history (last `span` steps) relative to the anchor, with the time gap
        t_valid = valid[:, :, -span:] & query_valid.unsqueeze(-1)
        r_t = relative_features(p0.unsqueeze(2), h0.unsqueeze(2), pos[:, :, -span:],
                                head[:, :, -span:])  # [B, A, T_s, 3]
        gap = torch.arange(-span + 1, 1, device=pos.device, dtype=pos.dtype)
        r_t = torch.cat([r_t, gap.expand(r_t.shape[:-1]).unsqueeze(-1)], dim=-1)
        r_t = embed_pairs(self.r_t_emb, r_t, t_valid, compact=compact)
        # polygons near the anchor
        pl_idx = pl_valid = r_pl = None
        if cfg.use_map:
            assert x_pl is not None
            pl_idx, pl_valid = radius_neighbors(p0, query_valid, batch.polygon_position,
                                                batch.polygon_valid, cfg.pl2m_radius,
                                                cfg.pl2m_neighbors)
            r_pl = relative_features(
                p0.unsqueeze(2), h0.unsqueeze(2), gather_senders(batch.polygon_position, pl_idx),
                gather_senders(batch.polygon_orientation.unsqueeze(-1), pl_idx).squeeze(-1))
            r_pl = embed_pairs(self.r_pl_emb, r_pl, pl_valid, compact=compact)
        # other agents near the anchor (their features come from the same world)
        a_idx, a_valid = radius_neighbors(p0, query_valid, p0, query_valid, cfg.a2m_radius,
                                          cfg.a2m_neighbors, exclude_self=True)
        r_a = relative_features(p0.unsqueeze(2), h0.unsqueeze(2), gather_senders(p0, a_idx),
                                gather_senders(h0.unsqueeze(-1), a_idx).squeeze(-1))
        r_a = embed_pairs(self.r_a_emb, r_a, a_valid, compact=compact)
        # who the world scorer reads: scored agents, else predicted, else anyone present
        scorer_mask = batch.score_mask & query_valid
        for fallback in (batch.predict_mask & query_valid, query_valid):
            scorer_mask = torch.where(scorer_mask.any(-1, keepdim=True), scorer_mask, fallback)
        is_scored = (batch.agent_category >= 2).long() * batch.agent_mask
        return DecoderContext(
            x_t=x_a[:, :, -span:], t_valid=t_valid, r_t=r_t, x_pl=x_pl, pl_idx=pl_idx,
            pl_valid=pl_valid, r_pl=r_pl, a_idx=a_idx, a_valid=a_valid, r_a=r_a,
            query_valid=query_valid, is_scored=is_scored, scorer_mask=scorer_mask,
        )
