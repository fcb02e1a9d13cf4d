"""QCNet's relation-aware attention layer, `RelationAttention`, and its constructors.

Attention is dense and padded: a receiver ``[..., Q, D]`` attends to ``E`` senders already
gathered into ``[..., Q, E, H*d]`` key/value tensors with a validity mask ``[..., Q, E]``.
Keys and values are ``sender projection + relation projection``; both are computed outside
`RelationAttention.forward` (see `kv_senders`, `kv_relation`) so that callers compute them
once and broadcast them (e.g. over the K worlds of the decoder). The other ``forward_*``
methods take other sender layouts (`imr.model.senders`).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from imr.model.config import ModelConfig
from imr.model.layers import Pairs
from imr.model.ops import Dropout, masked_softmax, segment_softmax, softmax, take_rows
from imr.model.senders import GroupedSenders, SceneRows


def attention(cfg: ModelConfig, has_relation: bool = True) -> RelationAttention:
    """A `RelationAttention` with ``cfg``'s sizes (the one constructor encoder and decoder use)."""
    return RelationAttention(cfg.hidden_dim, cfg.num_heads, cfg.head_dim, cfg.dropout,
                             has_relation=has_relation, ffn_ratio=cfg.ffn_ratio)


class RelationAttention(nn.Module):
    """QCNet's attention layer (pre-norm, relation-aware keys/values, gated update, FFN).

    Usage (shapes for one relation):
        k, v = layer.kv_senders(x_src)                  # [..., S, H*d] each (pre-norm inside)
        k_r, v_r = layer.kv_relation(pairs)             # [..., Q, E, H*d] each (pre-norm inside)
        x = layer(x_dst, k[idx] + k_r, v[idx] + v_r, valid)      # x_dst [..., Q, D]
    `forward_relation(x_dst, k[idx], v[idx], pairs, valid)` is the same with the relation
    projections folded into the query (cheaper when the relation is used once).
    `forward`: every receiver has its own E senders. `forward_shared`: a group of G receivers
    ``[..., G, D]`` shares the same senders ``[..., E, H*d]`` (e.g. the K worlds of an agent
    attending to its history), computed with one matmul per head and no copies over G.
    `forward_scene`: rows attend to other rows of their scene in the same world (`SceneRows`).
    """

    def __init__(self, dim: int, num_heads: int, head_dim: int, dropout: float,
                 has_relation: bool = True, ffn_ratio: int = 4) -> None:
        super().__init__()
        inner = num_heads * head_dim
        self.num_heads, self.head_dim, self.scale = num_heads, head_dim, head_dim ** -0.5
        self.norm_dst = nn.LayerNorm(dim)
        self.norm_src = nn.LayerNorm(dim)
        self.to_q = nn.Linear(dim, inner)
        self.to_k = nn.Linear(dim, inner, bias=False)
        self.to_v = nn.Linear(dim, inner)
        self.has_relation = has_relation
        if has_relation:
            self.norm_r = nn.LayerNorm(dim)
            self.to_k_r = nn.Linear(dim, inner, bias=False)
            self.to_v_r = nn.Linear(dim, inner)
        self.to_s = nn.Linear(dim, inner)
        self.to_g = nn.Linear(inner + dim, inner)
        self.to_out = nn.Linear(inner, dim)
        self.attn_drop = Dropout(dropout)
        self.out_drop = Dropout(dropout)
        self.post_norm = nn.LayerNorm(dim)
        self.ff_pre = nn.LayerNorm(dim)
        self.ff = nn.Sequential(
            # not in place: selective recomputation may keep the first layer's output
            # (ModelConfig.recompute_keep_inner), which must not be overwritten
            nn.Linear(dim, ffn_ratio * dim), nn.ReLU(), Dropout(dropout),
            nn.Linear(ffn_ratio * dim, dim),
        )
        self.ff_post = nn.LayerNorm(dim)

    def kv_senders(self, x_src: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sender keys/values ``[..., D] -> ([..., H*d], [..., H*d])``."""
        s = self.norm_src(x_src)
        return self.to_k(s), self.to_v(s)

    def kv_relation(self, pairs: Pairs) -> tuple[torch.Tensor, torch.Tensor]:
        """Relation keys/values ``[..., E, H*d]`` each (projected on the valid pairs only;
        zeros at invalid slots)."""
        r = self.norm_r(pairs.values)
        return pairs.dense(self.to_k_r(r)), pairs.dense(self.to_v_r(r))

    def forward(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                valid: torch.Tensor) -> torch.Tensor:
        """``x [..., Q, D]``, ``k, v [..., Q, E, H*d]``, ``valid [..., Q, E]`` -> ``[..., Q, D]``.

        Leading dims of ``k, v, valid`` broadcast against ``x``'s."""
        xd = self.norm_dst(x)
        h, d = self.num_heads, self.head_dim
        q = self.to_q(xd).unflatten(-1, (h, d)).unsqueeze(-3)  # [..., Q, 1, H, d]
        sim = (q * k.unflatten(-1, (h, d))).sum(-1) * self.scale  # [..., Q, E, H]
        attn = self.attn_drop(masked_softmax(sim, valid.unsqueeze(-1), dim=-2))
        msg = (attn.unsqueeze(-1) * v.unflatten(-1, (h, d))).sum(-3).flatten(-2)  # [..., Q, H*d]
        return self._finish(x, xd, msg)

    def forward_relation(self, x: torch.Tensor, k: torch.Tensor | GroupedSenders,
                         v: torch.Tensor | None, pairs: Pairs,
                         valid: torch.Tensor) -> torch.Tensor:
        """`forward` with keys ``k + k_r`` and values ``v + v_r`` where ``k_r, v_r`` are this
        layer's projections of the relation embeddings ``pairs``, computed in relation space.

        ``x [..., Q, D]``, sender parts ``k, v [..., Q, E, H*d]`` (e.g. ``kv_senders(x)[idx]``;
        or ``k`` a `GroupedSenders`, ``v`` None, ``x [Q, D]``), ``pairs`` of
        ``valid [..., Q, E]`` -> ``[..., Q, D]``. The same numbers as
        ``forward(x, k + k_r, v + v_r, valid)`` up to float rounding, without materialising
        ``k_r, v_r [..., Q, E, H*d]``: per head, ``q . W_k r = (W_k^T q) . r`` and
        ``sum_e a_e (W_v r_e + b) = W_v (sum_e a_e r_e) + b sum_e a_e``, so the relation
        projections act on ``[..., Q, H, D]`` instead of ``[..., Q, E, H*d]`` (E times
        fewer rows; docs/benchmarks.md has the timings). For relations used once per layer;
        `kv_relation` +
        `forward_shared` stay better when the projected keys are reused (the decoder).
        """
        xd = self.norm_dst(x)
        h, d = self.num_heads, self.head_dim
        q = self.to_q(xd).unflatten(-1, (h, d))  # [..., Q, H, d]
        r = pairs.dense(self.norm_r(pairs.values))  # [..., Q, E, D]
        w_k = self.to_k_r.weight.view(h, d, -1)  # [H, d, D]
        w_v = self.to_v_r.weight.view(h, d, -1)
        u = torch.einsum("...hd,hdc->...hc", q, w_k)  # [..., Q, H, D]
        sim = torch.matmul(u, r.transpose(-1, -2))  # [..., Q, H, E]
        if isinstance(k, GroupedSenders):
            sim = sim + k.scores(q)
        else:
            sim = sim + (q.unsqueeze(-3) * k.unflatten(-1, (h, d))).sum(-1).transpose(-1, -2)
        attn = self.attn_drop(masked_softmax(sim * self.scale, valid.unsqueeze(-2)))  # [..., Q, H, E]
        rho = torch.matmul(attn, r)  # [..., Q, H, D]
        msg = torch.einsum("...hc,hdc->...hd", rho, w_v)
        msg = msg + self.to_v_r.bias.view(h, d) * attn.sum(-1, keepdim=True)
        if isinstance(k, GroupedSenders):
            msg = msg + k.messages(attn, h, d)
        else:
            vh = v.unflatten(-1, (h, d)).transpose(-3, -2)  # [..., Q, H, E, d]
            msg = msg + torch.matmul(attn.unsqueeze(-2), vh).squeeze(-2)  # [..., Q, H, d]
        return self._finish(x, xd, msg.flatten(-2))

    def forward_segments(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                         r: torch.Tensor, seg: torch.Tensor) -> torch.Tensor:
        """Each receiver attends to the senders that belong to it alone, listed flat (no padding).

        ``x [Q, D]`` receivers, sender parts ``k, v [N, H*d]`` (`kv_senders` of the senders),
        relation embeddings ``r [N, D]``, ``seg [N]`` the receiver of each sender (the points
        of each polygon) -> ``[Q, D]``. The same numbers as `forward_relation` on the padded
        ``[Q, V]`` layout up to float rounding, on the N real senders only (a fraction of the
        padded slots when polygon lengths vary). A receiver without senders
        gets a zero message, as a fully masked row does."""
        xd = self.norm_dst(x)
        h, d = self.num_heads, self.head_dim
        rn = self.norm_r(r)
        kh = (k + self.to_k_r(rn)).unflatten(-1, (h, d))  # [N, H, d]
        vh = (v + self.to_v_r(rn)).unflatten(-1, (h, d))
        q = self.to_q(xd).unflatten(-1, (h, d))  # [Q, H, d]
        sim = (take_rows(q, seg) * kh).sum(-1) * self.scale  # [N, H]
        attn = self.attn_drop(segment_softmax(sim, seg, x.shape[0]))
        msg = vh.new_zeros(x.shape[0], h, d).index_add(0, seg, attn.unsqueeze(-1) * vh)
        return self._finish(x, xd, msg.flatten(-2))

    def split_heads(self, t: torch.Tensor) -> torch.Tensor:
        """``[..., E, H*d] -> [..., H, E, d]`` (contiguous): the layout `forward_shared` takes
        with ``split=True`` and `forward_scene` takes for its shared part, for keys/values
        prepared once and reused."""
        return self._heads(t).contiguous()

    def _heads(self, t: torch.Tensor) -> torch.Tensor:
        return t.unflatten(-1, (self.num_heads, self.head_dim)).transpose(-3, -2)  # a view

    def forward_shared(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                       valid: torch.Tensor | None, split: bool = False) -> torch.Tensor:
        """``x [..., G, D]``, ``k, v [..., E, H*d]`` (``[..., H, E, d]`` when ``split``),
        ``valid [..., E] | None`` (all valid) -> ``[..., G, D]``."""
        xd = self.norm_dst(x)
        h, d = self.num_heads, self.head_dim
        q = self.to_q(xd).unflatten(-1, (h, d)).transpose(-3, -2)  # [..., H, G, d]
        kh, vh = (k, v) if split else (self._heads(k), self._heads(v))  # [..., H, E, d]
        drop = self.attn_drop.p if self.training else 0.0
        if valid is None and (drop == 0.0 or q.device.type != "cpu"):
            # dense attention without dropout (or off the CPU): the fused kernel
            msg = F.scaled_dot_product_attention(q, kh, vh, dropout_p=drop)
            return self._finish(x, xd, msg.transpose(-3, -2).flatten(-2))
        # On CPU, with dropout the fused kernel falls back to unfused ops (and torch's slow
        # softmax over short rows), slower than these (docs/benchmarks.md).
        sim = torch.matmul(q, kh.transpose(-1, -2)) * self.scale  # [..., H, G, E]
        if valid is None:
            attn = self.attn_drop(softmax(sim))
        else:
            attn = self.attn_drop(masked_softmax(sim, valid.unsqueeze(-2).unsqueeze(-2)))
        msg = torch.matmul(attn, vh).transpose(-3, -2).flatten(-2)  # [..., G, H*d]
        return self._finish(x, xd, msg)

    def forward_scene(self, x: torch.Tensor, rows: SceneRows, k_shared: torch.Tensor,
                      v_shared: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Each query row attends to E other rows of its scene in the same world.

        ``x [M, K, D]`` (M rows, K worlds), ``rows`` the rows' scene layout and each row's E
        senders (`SceneRows`), ``k_shared, v_shared [M, H, E, d]`` the part of the keys /
        values shared by the K worlds (relation projections, `split_heads` layout),
        ``valid [M, E]`` -> ``[M, K, D]``. Equals `forward` with keys ``kv_senders(x)[senders]
        + k_shared`` (same for values) without gathering ``[M, K, E, H*d]`` sender keys:
        every row is scored against all W rows of its scene with one batched matmul per tile of
        scenes (`SceneRows.scores`), and the E scores it uses are picked from those (less memory
        and time than the gathered form: docs/benchmarks.md).
        """
        xd = self.norm_dst(x)
        h, d = self.num_heads, self.head_dim
        q = self.to_q(xd).unflatten(-1, (h, d))  # [M, K, H, d]
        k, v = (t.unflatten(-1, (h, d)) for t in self.kv_senders(x))  # [M, K, H, d]
        sim = rows.scores(q, k)  # [M, K, H, E]
        sim = sim + torch.matmul(q.transpose(1, 2), k_shared.transpose(-1, -2)).transpose(1, 2)
        attn = self.attn_drop(masked_softmax(sim * self.scale, valid[:, None, None, :]))
        msg = torch.matmul(attn.transpose(1, 2), v_shared).transpose(1, 2)  # [M, K, H, d]
        msg = msg + rows.messages(attn, v)  # [M, K, H, d]
        return self._finish(x, xd, msg.flatten(-2))

    def _finish(self, x: torch.Tensor, xd: torch.Tensor, msg: torch.Tensor) -> torch.Tensor:
        g = torch.sigmoid(self.to_g(torch.cat([msg, xd], dim=-1)))
        msg = msg + g * (self.to_s(xd) - msg)
        x = x + self.post_norm(self.out_drop(self.to_out(msg)))
        return x + self.ff_post(self.ff(self.ff_pre(x)))


def self_attention(layer: RelationAttention, x: torch.Tensor,
                   valid: torch.Tensor | None = None) -> torch.Tensor:
    """Every token of ``x [..., G, D]`` attends to all (valid ``[..., G]``) tokens of its axis."""
    k, v = layer.kv_senders(x)
    return layer.forward_shared(x, k, v, valid)
