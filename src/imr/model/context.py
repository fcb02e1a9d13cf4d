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

from imr.constants import TrackCategory
from imr.model.config import ModelConfig
from imr.model.layers import RELATIVE_ANGLES, Pairs, embed_pairs, fourier_embedding, relative_features
from imr.model.neighbors import active_rows, neighbors_in_table
from imr.model.senders import SceneRows, scene_rows


@dataclass
class DecoderContext:
    """K-independent inputs of the decoder, for the ``M`` query rows (agents present at
    ``T_h - 1``). ``T_s`` = history span."""

    rows: torch.Tensor  # [M] flat (b * A + a) index of each query row
    num_scenes: int  # B
    num_agents: int  # A
    x_t: torch.Tensor  # [M, T_s, D] encoder tokens of the agent's last T_s steps
    t_valid: torch.Tensor  # [M, T_s] bool
    r_t: Pairs  # [M, T_s] history token relative to the anchor (+ time gap)
    x_pl: torch.Tensor | None  # [B * P, D] polygon tokens (None without a map)
    pl_idx: torch.Tensor | None  # [M, E_pl] rows of the polygon table
    pl_valid: torch.Tensor | None  # [M, E_pl]
    r_pl: Pairs | None  # [M, E_pl]
    a_rows: SceneRows  # the rows per scene, each with its E_a other agents near the anchor
    a_valid: torch.Tensor  # [M, E_a]
    r_a: Pairs  # [M, E_a]
    is_scored: torch.Tensor  # [M] int64, 1 for SCORED / FOCAL category tracks, else 0
    scorer_mask: torch.Tensor  # [B, A] bool, agents the world scorer reads

    def to_dense(self, x: torch.Tensor, fill: float = 0.0, dim: int = 0) -> torch.Tensor:
        """Scatter ``x`` with M query rows on ``dim`` into ``B, A`` there (``fill`` elsewhere)."""
        shape = list(x.shape)
        shape[dim] = self.num_scenes * self.num_agents
        out = x.new_full(shape, fill).index_copy_(dim, self.rows, x)  # in place: no clone
        return out.unflatten(dim, (self.num_scenes, self.num_agents))


class DecoderRelations(nn.Module):
    """Builds `DecoderContext` from the batch and the encoder outputs."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.r_t_emb = fourier_embedding(cfg, 4, RELATIVE_ANGLES)
        self.r_a_emb = fourier_embedding(cfg, 3, RELATIVE_ANGLES)
        if cfg.use_map:
            self.r_pl_emb = fourier_embedding(cfg, 3, RELATIVE_ANGLES)

    def forward(self, batch, x_a: torch.Tensor, x_pl: torch.Tensor | None) -> DecoderContext:
        """``x_a [B, A, T_h, D]``, ``x_pl [B, P, D] | None`` -> `DecoderContext`."""
        cfg = self.cfg
        pos, head = batch.agent_position, batch.agent_heading  # [B, A, T_h, 2], [B, A, T_h]
        valid = batch.agent_valid & batch.agent_mask.unsqueeze(-1)
        b, a, t_h = valid.shape
        dev = pos.device
        span = min(cfg.decoder_history_span, t_h)
        now = valid[:, :, -1].reshape(b * a)  # present at T_h - 1
        rows, row_of = active_rows(now)  # [M] flat (b * A + a) agents, [B * A] their row
        scene = rows // a  # [M]
        present = torch.ones_like(rows, dtype=torch.bool)  # every query row is present now
        pos_now = pos[:, :, -1].reshape(b * a, 2)
        head_now = head[:, :, -1].reshape(b * a)
        anchor_pos, anchor_head = pos_now[rows], head_now[rows]  # [M, 2], [M]
        # own history (last `span` steps) relative to the anchor, with the time gap
        hist_pos = pos.reshape(b * a, t_h, 2)[rows, -span:]
        hist_head = head.reshape(b * a, t_h)[rows, -span:]
        t_valid = valid.reshape(b * a, t_h)[rows, -span:]  # [M, T_s]
        r_t = relative_features(anchor_pos.unsqueeze(1), anchor_head.unsqueeze(1), hist_pos,
                                hist_head)
        gap = torch.arange(-span + 1, 1, device=dev, dtype=pos.dtype)
        r_t = torch.cat([r_t, gap.expand(r_t.shape[:-1]).unsqueeze(-1)], dim=-1)
        r_t = embed_pairs(self.r_t_emb, r_t, t_valid, recompute=cfg.recompute)
        x_t = x_a.reshape(b * a, t_h, -1)[rows, -span:]
        # polygons of the scene near the anchor
        x_pl_flat = pl_idx = pl_valid = r_pl = None
        if cfg.use_map:
            assert x_pl is not None
            p = x_pl.shape[1]
            idx, pl_valid = neighbors_in_table(anchor_pos, present, batch.polygon_position[scene],
                                               batch.polygon_valid[scene], cfg.pl2m_radius,
                                               cfg.pl2m_neighbors, trim=True)  # [M, E]
            pl_idx = scene.unsqueeze(-1) * p + idx
            r_pl = relative_features(anchor_pos.unsqueeze(1), anchor_head.unsqueeze(1),
                                     batch.polygon_position.reshape(b * p, 2)[pl_idx],
                                     batch.polygon_orientation.reshape(b * p)[pl_idx])
            r_pl = embed_pairs(self.r_pl_emb, r_pl, pl_valid, recompute=cfg.recompute)
            x_pl_flat = x_pl.reshape(b * p, -1)
        # other agents of the scene near the anchor (their features come from the same world)
        agents = torch.arange(a, device=dev)
        cand = scene.unsqueeze(-1) * a + agents  # [M, A] flat agent index
        cand_valid = now[cand] & (cand != rows.unsqueeze(-1))
        idx, a_valid = neighbors_in_table(anchor_pos, present, pos_now[cand], cand_valid,
                                          cfg.a2m_radius, cfg.a2m_neighbors, trim=True)
        a_src = torch.gather(cand, 1, idx)  # [M, E] flat agents
        r_a = relative_features(anchor_pos.unsqueeze(1), anchor_head.unsqueeze(1),
                                pos_now[a_src], head_now[a_src])
        r_a = embed_pairs(self.r_a_emb, r_a, a_valid, recompute=cfg.recompute)
        # who the world scorer reads: scored agents, else predicted, else anyone present
        now_ba = now.view(b, a)
        scorer_mask = batch.score_mask & now_ba
        for fallback in (batch.predict_mask & now_ba, now_ba):
            scorer_mask = torch.where(scorer_mask.any(-1, keepdim=True), scorer_mask, fallback)
        scored = (batch.agent_category >= int(TrackCategory.SCORED_TRACK)) & batch.agent_mask
        return DecoderContext(
            rows=rows, num_scenes=b, num_agents=a, x_t=x_t, t_valid=t_valid, r_t=r_t,
            x_pl=x_pl_flat, pl_idx=pl_idx, pl_valid=pl_valid, r_pl=r_pl,
            a_rows=scene_rows(scene, b, row_of[a_src], cells=cfg.num_modes * cfg.num_heads),
            a_valid=a_valid, r_a=r_a, is_scored=scored.reshape(b * a)[rows].long(),
            scorer_mask=scorer_mask,
        )
