"""QCNet-style query-centric scene encoder (AV2 settings).

- `MapEncoder`: point vectors -> polygon (each polygon attends to its own points), then
  polygon -> polygon within ``pl2pl_radius``; output ``x_pl [B, P, D]``.
- `AgentEncoder`: one token per agent-timestep, ``num_agent_layers`` layers of
  [temporal attention to its own previous ``time_span`` steps, map -> agent within
  ``pl2a_radius``, social attention to other agents at the same step within ``a2a_radius``];
  output ``x_a [B, A, T_h, D]``.
Every relation is the Fourier embedding of (distance, azimuth, relative heading[, time gap])
of the sender seen from the receiver's pose, so the encoder is invariant to moving or
rotating the scene. Relations are computed once per forward and reused by every layer.
Agent tokens are rows ``(b, a, t)`` of a flat table (only the valid ones); each relation is a
neighbour set per row, trimmed to the largest count in the batch.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from imr.constants import (
    NUM_OBJECT_TYPES, NUM_POINT_SIDES, NUM_POINT_TYPES, NUM_POLYGON_RELATIONS,
    NUM_POLYGON_TYPES, IntersectionFlag,
)
from imr.geometry import angle_between
from imr.model.config import ModelConfig
from imr.model.attention import attention
from imr.model.layers import (
    MOTION_ANGLES, RELATIVE_ANGLES, FourierEmbedding, embed_pairs, fourier_embedding, gather_senders,
    maybe_checkpoint, relative_features,
)
from imr.model.neighbors import (
    active_rows, neighbors_in_table, radius_neighbors, row_positions,
)
from imr.model.ops import take_rows
from imr.model.senders import GroupedSenders


def heading_vector(heading: torch.Tensor) -> torch.Tensor:
    """``[...] -> [..., 2]`` unit vectors."""
    return torch.stack([heading.cos(), heading.sin()], dim=-1)


class MapEncoder(nn.Module):
    """Points -> polygon, polygon -> polygon. ``forward(batch) -> x_pl [B, P, D]``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d, f = cfg.hidden_dim, cfg.num_freq_bands
        self.cfg = cfg
        self.point_type = nn.Embedding(NUM_POINT_TYPES, d)
        self.point_side = nn.Embedding(NUM_POINT_SIDES, d)
        self.polygon_type = nn.Embedding(NUM_POLYGON_TYPES, d)
        self.polygon_intersection = nn.Embedding(len(IntersectionFlag), d)
        self.relation_type = nn.Embedding(NUM_POLYGON_RELATIONS, d)
        self.point_emb = FourierEmbedding(1, d, f)  # magnitude
        self.polygon_emb = FourierEmbedding(0, d, f)  # categorical only
        self.r_pt2pl_emb = fourier_embedding(cfg, 3, RELATIVE_ANGLES)
        self.r_pl2pl_emb = fourier_embedding(cfg, 3, RELATIVE_ANGLES)
        self.pt2pl = nn.ModuleList(attention(cfg) for _ in range(cfg.num_map_layers))
        self.pl2pl = nn.ModuleList(attention(cfg) for _ in range(cfg.num_map_layers))

    def forward(self, batch) -> torch.Tensor:
        cfg = self.cfg
        pl_pos, pl_ori, pl_valid = (batch.polygon_position, batch.polygon_orientation,
                                    batch.polygon_valid)
        pt_valid = batch.point_valid & pl_valid.unsqueeze(-1)  # [B, P, V]
        b, p = pl_valid.shape
        # point tokens and points -> polygon relations (point vector seen from its polygon's
        # pose), for the N valid points only, listed flat with their polygon (pt_polygon)
        x_pt = self.point_emb(batch.point_magnitude[pt_valid].unsqueeze(-1),
                              self.point_type(batch.point_type[pt_valid])
                              + self.point_side(batch.point_side[pt_valid]))  # [N, D]
        x_pl = self.polygon_emb(None, self.polygon_type(batch.polygon_type)
                                + self.polygon_intersection(batch.polygon_is_intersection))
        r_pt = relative_features(pl_pos.unsqueeze(-2), pl_ori.unsqueeze(-1),
                                 batch.point_position, batch.point_orientation)  # [B, P, V, 3]
        r_pt = embed_pairs(self.r_pt2pl_emb, r_pt, pt_valid, recompute=cfg.recompute)  # [N, D]
        nz = pt_valid.nonzero()
        pt_polygon = nz[:, 0] * p + nz[:, 1]  # [N] flat polygon (row-major, the order of r_pt)
        # polygon -> polygon within the radius, with the lane-graph relation type
        idx, nb_valid = radius_neighbors(pl_pos, pl_valid, pl_pos, pl_valid, cfg.pl2pl_radius,
                                         cfg.pl2pl_neighbors, exclude_self=True,
                                         trim=True)  # [B, P, E]
        nb_pos = gather_senders(pl_pos, idx)  # [B, P, E, 2]
        nb_ori = gather_senders(pl_ori.unsqueeze(-1), idx).squeeze(-1)  # [B, P, E]
        r_pl = relative_features(pl_pos.unsqueeze(-2), pl_ori.unsqueeze(-1), nb_pos, nb_ori)
        rel_type = torch.gather(batch.polygon_relation, 2, idx)  # [B, P, E]
        r_pl = embed_pairs(self.r_pl2pl_emb, r_pl, nb_valid, self.relation_type(rel_type),
                           recompute=cfg.recompute)
        for pt2pl, pl2pl in zip(self.pt2pl, self.pl2pl):
            k, v = pt2pl.kv_senders(x_pt)  # [N, H*d]
            x_pl = pt2pl.forward_segments(x_pl.reshape(b * p, -1), k, v, r_pt.values,
                                          pt_polygon).view(b, p, -1)
            k, v = pl2pl.kv_senders(x_pl)  # [B, P, H*d]
            x_pl = pl2pl.forward_relation(x_pl, gather_senders(k, idx), gather_senders(v, idx),
                                          r_pl, nb_valid)
        return x_pl


class AgentEncoder(nn.Module):
    """Agent-timestep tokens. ``forward(batch, x_pl | None) -> x_a [B, A, T_h, D]``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.agent_type = nn.Embedding(NUM_OBJECT_TYPES, cfg.hidden_dim)
        self.x_emb = fourier_embedding(cfg, 4, MOTION_ANGLES)
        self.r_t_emb = fourier_embedding(cfg, 4, RELATIVE_ANGLES)
        self.r_a2a_emb = fourier_embedding(cfg, 3, RELATIVE_ANGLES)
        n = cfg.num_agent_layers
        self.t_attn = nn.ModuleList(attention(cfg) for _ in range(n))
        self.a2a_attn = nn.ModuleList(attention(cfg) for _ in range(n))
        if cfg.use_map:
            self.r_pl2a_emb = fourier_embedding(cfg, 3, RELATIVE_ANGLES)
            self.pl2a_attn = nn.ModuleList(attention(cfg) for _ in range(n))

    @staticmethod
    def input_features(pos: torch.Tensor, head: torch.Tensor, vel: torch.Tensor,
                       valid: torch.Tensor) -> torch.Tensor:
        """QCNet's per-step features ``[B, A, T, 4]``: |motion|, its angle to the heading,
        |velocity|, its angle to the heading (motion = displacement from the previous step,
        zero at the first step or when either step is missing)."""
        motion = torch.zeros_like(pos)
        motion[:, :, 1:] = pos[:, :, 1:] - pos[:, :, :-1]
        both = torch.zeros_like(valid)
        both[:, :, 1:] = valid[:, :, 1:] & valid[:, :, :-1]
        motion = motion * both.unsqueeze(-1)
        hv = heading_vector(head)
        return torch.stack([
            motion.norm(dim=-1), angle_between(hv, motion),
            vel.norm(dim=-1), angle_between(hv, vel),
        ], dim=-1)

    def forward(self, batch, x_pl: torch.Tensor | None, first_step: int = 0) -> torch.Tensor:
        """``x_a [B, A, T_h, D]``, exact at steps ``t >= first_step`` (the only ones the caller
        reads); earlier steps are zero.

        Tokens are rows ``(b, a, t)`` of a flat table; only the valid agent-timesteps inside
        the receptive field of the steps asked for are computed (`receptive_steps`)."""
        cfg = self.cfg
        pos, head, vel = batch.agent_position, batch.agent_heading, batch.agent_velocity
        valid = batch.agent_valid & batch.agent_mask.unsqueeze(-1)  # [B, A, T]
        b, a, t = valid.shape
        n, dev = b * a * t, pos.device
        flat_valid = valid.reshape(n)
        step_of = torch.arange(n, device=dev) % t  # [N] step of each flat row
        first_input, first_recv = receptive_steps(first_step, cfg.num_agent_layers,
                                                  cfg.time_span)
        rows, table_pos = active_rows(flat_valid & (step_of >= first_input))  # the input table
        tok_pos, tok_head = pos.reshape(n, 2), head.reshape(n)
        feats = self.input_features(pos, head, vel, valid).reshape(n, -1)[rows]  # [M, 4]
        x = self.x_emb(feats, self.agent_type(batch.agent_type)[rows // (a * t),
                                                                (rows // t) % a])  # [M, D]
        # receivers of the first layer (every later layer's are a subset): relations once
        recv = rows[step_of[rows] >= first_recv[0]]  # [R] flat rows, sorted
        recv_scene, recv_agent, recv_step = recv // (a * t), (recv // t) % a, recv % t
        recv_pos, recv_head = tok_pos[recv], tok_head[recv]  # [R, 2], [R]
        present = torch.ones_like(recv, dtype=torch.bool)  # every receiver is a valid token
        # temporal: own previous steps (flat index - gap), relation includes the time gap
        gaps = torch.arange(1, cfg.time_span + 1, device=dev)
        t_src = recv.unsqueeze(-1) - gaps  # [R, s] flat rows of (b, a, t - gap)
        in_range = (recv_step.unsqueeze(-1) - gaps) >= 0
        t_src = torch.where(in_range, t_src, recv.unsqueeze(-1))
        t_valid = in_range & flat_valid[t_src]  # [R, s]
        r_t = relative_features(recv_pos.unsqueeze(1), recv_head.unsqueeze(1), tok_pos[t_src],
                                tok_head[t_src])
        r_t = torch.cat([r_t, (-gaps).to(pos.dtype).expand(r_t.shape[:-1]).unsqueeze(-1)], -1)
        r_t = embed_pairs(self.r_t_emb, r_t, t_valid, recompute=cfg.recompute)
        # map -> agent: polygons of the token's scene near it
        pl_idx = pl_valid = r_pl = None
        if cfg.use_map:
            assert x_pl is not None
            p = x_pl.shape[1]
            pl_idx, pl_valid = neighbors_in_table(
                recv_pos, present, batch.polygon_position[recv_scene],
                batch.polygon_valid[recv_scene], cfg.pl2a_radius, cfg.pl2a_neighbors,
                trim=True)  # [R, E] polygons of the receiver's scene
            pl_flat = recv_scene.unsqueeze(-1) * p + pl_idx  # rows of the [B*P] polygon table
            r_pl = relative_features(recv_pos.unsqueeze(1), recv_head.unsqueeze(1),
                                     batch.polygon_position.reshape(b * p, 2)[pl_flat],
                                     batch.polygon_orientation.reshape(b * p)[pl_flat])
            r_pl = embed_pairs(self.r_pl2a_emb, r_pl, pl_valid, recompute=cfg.recompute)
        # social: other agents of the scene at the same step
        agents = torch.arange(a, device=dev)
        cand = (recv_scene.unsqueeze(-1) * (a * t) + agents * t
                + recv_step.unsqueeze(-1))  # [R, A] flat rows of the candidates
        cand_valid = flat_valid[cand] & (agents != recv_agent.unsqueeze(-1))
        a_idx, a_valid = neighbors_in_table(recv_pos, present, tok_pos[cand], cand_valid,
                                            cfg.a2a_radius, cfg.a2a_neighbors,
                                            trim=True)  # [R, E]
        a_src = torch.gather(cand, 1, a_idx)  # [R, E] flat rows
        r_a = relative_features(recv_pos.unsqueeze(1), recv_head.unsqueeze(1), tok_pos[a_src],
                                tok_head[a_src])
        r_a = embed_pairs(self.r_a2a_emb, r_a, a_valid, recompute=cfg.recompute)

        for i in range(cfg.num_agent_layers):
            keep = recv_step >= first_recv[i]  # [R] this layer's receivers among the first's
            if i == 0:
                sub, pick, pairs = recv, (lambda q: q), (r_t, r_pl, r_a)
            else:
                sub, pick = recv[keep], (lambda q, keep=keep: q[keep])
                pairs = tuple(None if r is None else r.select_rows(keep) for r in (r_t, r_pl, r_a))
                table_pos = sub_pos  # the previous layer's receivers are this layer's table
            sub_pos = row_positions(sub, n)  # flat row -> position among this layer's receivers
            counts = (torch.bincount(recv_scene[keep], minlength=b).tolist()
                      if cfg.use_map else None)  # receivers are sorted by scene

            # every loop value the layer reads is bound here: checkpointing reruns it later
            def layer(x, i=i, pick=pick, pairs=pairs, counts=counts, recv_at=table_pos[sub],
                      sub_pos=sub_pos, table_pos=table_pos):
                rt, rpl, ra = pairs
                t_attn = self.t_attn[i]
                k, v = t_attn.kv_senders(x)  # [M_i, H*d]
                t_idx = table_pos[pick(t_src)]
                y = t_attn.forward_relation(take_rows(x, recv_at), take_rows(k, t_idx),
                                            take_rows(v, t_idx), rt, pick(t_valid))
                if cfg.use_map:
                    pl2a = self.pl2a_attn[i]
                    k, v = pl2a.kv_senders(x_pl)  # [B, P, H*d]: scored per scene, not gathered
                    senders = GroupedSenders(k, v, counts, pick(pl_idx))
                    y = pl2a.forward_relation(y, senders, None, rpl, pick(pl_valid))
                a2a = self.a2a_attn[i]
                k, v = a2a.kv_senders(y)
                a_pos = sub_pos[pick(a_src)]  # senders are receivers of this layer (same step)
                return a2a.forward_relation(y, take_rows(k, a_pos), take_rows(v, a_pos), ra,
                                            pick(a_valid))

            x = maybe_checkpoint(cfg.recompute, layer, x)  # [R_i, D]
        out = x.new_zeros(n, x.shape[-1]).index_copy_(0, sub, x)
        return out.view(b, a, t, -1)


def receptive_steps(first_step: int, num_layers: int, span: int) -> tuple[int, list[int]]:
    """``(lo_in, [lo_0, ..., lo_{L-1}])``: the first step whose input token, and whose output
    of layer ``i``, the encoder's outputs at steps ``>= first_step`` depend on.

    Temporal attention is the only relation across steps (a token reads its own ``span``
    previous steps; map and social attention stay at the same step), so layer ``i``'s
    receivers need to start only ``span`` steps per later layer before ``first_step``, and the
    input tokens ``span`` steps before the first layer's. With ``first_step = T_h -
    decoder_history_span`` (what the decoder reads) on the demo config (one layer, span 10,
    decoder span 30 of 50) the layer computes 30 of 50 steps from 40 input steps; on the
    paper config (two layers) 40 and 30 of 50, from all 50."""
    lo = [max(first_step - (num_layers - 1 - i) * span, 0) for i in range(num_layers)]
    return max(lo[0] - span, 0), lo
