"""Building blocks: MLP head, Fourier embedding of relative features, relation-aware attention.

Attention is dense and padded: a receiver ``[..., Q, D]`` attends to ``E`` senders already
gathered into ``[..., Q, E, H*d]`` key/value tensors with a validity mask ``[..., Q, E]``.
Keys and values are ``sender projection + relation projection``; both are computed outside
`RelationAttention.forward` (see `kv_senders`, `kv_relation`) so that callers compute them
once and broadcast them (e.g. over the K worlds of the decoder).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from imr.geometry import angle_between, wrap_angle


def init_weights(m: nn.Module) -> None:
    """QCNet-like init: Xavier-uniform linears, zero biases, unit LayerNorms."""
    if isinstance(m, nn.Linear):
        nn.init.xavier_uniform_(m.weight)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.LayerNorm):
        nn.init.ones_(m.weight)
        nn.init.zeros_(m.bias)
    elif isinstance(m, nn.Embedding):
        nn.init.normal_(m.weight, mean=0.0, std=0.02)


class MLP(nn.Module):
    """Linear -> LayerNorm -> ReLU -> Linear: ``[..., in_dim] -> [..., out_dim]``."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, out_dim),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class FourierEmbedding(nn.Module):
    """QCNet's Fourier embedding of ``C`` continuous features plus categorical embeddings.

    Each feature x_c gets learned frequencies f_c [F]; [cos(2 pi f x), sin(2 pi f x), x]
    goes through its own MLP to D; the C results and the categorical embeddings are summed,
    then LayerNorm -> ReLU -> Linear. ``forward(x [..., C], cats [..., D] | None) -> [..., D]``.
    With ``input_dim = 0`` only the categorical embeddings are used.
    """

    def __init__(self, input_dim: int, hidden_dim: int, num_freq_bands: int) -> None:
        super().__init__()
        self.input_dim = input_dim
        self.freqs = nn.Parameter(torch.randn(input_dim, num_freq_bands)) if input_dim else None
        self.mlps = nn.ModuleList(
            MLP(2 * num_freq_bands + 1, hidden_dim, hidden_dim) for _ in range(input_dim)
        )
        self.to_out = nn.Sequential(
            nn.LayerNorm(hidden_dim), nn.ReLU(inplace=True), nn.Linear(hidden_dim, hidden_dim)
        )

    def forward(self, x: torch.Tensor | None, cats: torch.Tensor | None = None) -> torch.Tensor:
        out = cats
        if self.input_dim:
            assert x is not None and x.shape[-1] == self.input_dim, "FourierEmbedding: bad input"
            phase = x.unsqueeze(-1) * self.freqs.to(x.dtype) * (2 * math.pi)  # [..., C, F]
            feats = torch.cat([phase.cos(), phase.sin(), x.unsqueeze(-1)], dim=-1)  # [..., C, 2F+1]
            for c, mlp in enumerate(self.mlps):
                e = mlp(feats[..., c, :])
                out = e if out is None else out + e
        if out is None:
            raise ValueError("FourierEmbedding: neither continuous nor categorical inputs given")
        return self.to_out(out)


def masked_softmax(sim: torch.Tensor, valid: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Softmax of ``sim`` over ``dim`` restricted to ``valid`` (broadcastable bool).

    A row with no valid entry gives all zeros (finite, with finite gradients), not NaN.
    """
    fill = torch.finfo(sim.dtype).min
    sim = sim.masked_fill(~valid, fill)
    m = sim.amax(dim=dim, keepdim=True).detach()
    e = torch.exp(sim - m) * valid
    return e / e.sum(dim=dim, keepdim=True).clamp_min(torch.finfo(sim.dtype).tiny)


def gather_senders(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather sender rows: ``x [B, S, C]``, ``idx [B, Q, E]`` -> ``[B, Q, E, C]``."""
    b, q, e = idx.shape
    flat = idx.reshape(b, q * e, 1).expand(b, q * e, x.shape[-1])
    return torch.gather(x, 1, flat).view(b, q, e, x.shape[-1])


class RelationAttention(nn.Module):
    """QCNet's attention layer (pre-norm, relation-aware keys/values, gated update, FFN).

    Usage (shapes for one relation):
        k, v = layer.kv_senders(x_src)                  # [..., S, H*d] each (pre-norm inside)
        k_r, v_r = layer.kv_relation(r)                 # [..., Q, E, H*d] each (pre-norm inside)
        x = layer(x_dst, k_gathered + k_r, v_gathered + v_r, valid)   # x_dst [..., Q, D]
    Leading dims of keys/values broadcast against those of ``x_dst`` (size-1 dims allowed).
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
        self.attn_drop = nn.Dropout(dropout)
        self.out_drop = nn.Dropout(dropout)
        self.post_norm = nn.LayerNorm(dim)
        self.ff_pre = nn.LayerNorm(dim)
        self.ff = nn.Sequential(
            nn.Linear(dim, ffn_ratio * dim), nn.ReLU(inplace=True), nn.Dropout(dropout),
            nn.Linear(ffn_ratio * dim, dim),
        )
        self.ff_post = nn.LayerNorm(dim)

    def kv_senders(self, x_src: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sender keys/values ``[..., D] -> ([..., H*d], [..., H*d])``."""
        s = self.norm_src(x_src)
        return self.to_k(s), self.to_v(s)

    def kv_relation(self, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Relation keys/values ``r [..., D] -> ([..., H*d], [..., H*d])``."""
        r = self.norm_r(r)
        return self.to_k_r(r), self.to_v_r(r)

    def forward(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                valid: torch.Tensor) -> torch.Tensor:
        """``x [..., Q, D]``, ``k, v [..., Q, E, H*d]``, ``valid [..., Q, E]`` -> ``[..., Q, D]``."""
        x = x + self.post_norm(self._attend(self.norm_dst(x), k, v, valid))
        return x + self.ff_post(self.ff(self.ff_pre(x)))

    def _attend(self, xd: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                valid: torch.Tensor) -> torch.Tensor:
        h, d = self.num_heads, self.head_dim
        q = self.to_q(xd).unflatten(-1, (h, d)).unsqueeze(-2)  # [..., Q, H, 1, d]
        kh = k.unflatten(-1, (h, d)).movedim(-3, -1)  # [..., Q, H, d, E]
        vh = v.unflatten(-1, (h, d)).movedim(-3, -2)  # [..., Q, H, E, d]
        sim = torch.matmul(q, kh) * self.scale  # [..., Q, H, 1, E]
        attn = masked_softmax(sim, valid.unsqueeze(-2).unsqueeze(-2))
        msg = torch.matmul(self.attn_drop(attn), vh).squeeze(-2).flatten(-2)  # [..., Q, H*d]
        g = torch.sigmoid(self.to_g(torch.cat([msg, xd], dim=-1)))
        msg = msg + g * (self.to_s(xd) - msg)
        return self.out_drop(self.to_out(msg))


def self_attention_kv(layer: RelationAttention, x: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Keys/values for all-to-all attention within the second-last axis.

    ``x [..., Q, D] -> k, v [..., 1, Q, H*d]`` (broadcast over the Q receivers).
    """
    k, v = layer.kv_senders(x)
    return k.unsqueeze(-3), v.unsqueeze(-3)


def self_attention(layer: RelationAttention, x: torch.Tensor,
                   valid: torch.Tensor | None = None) -> torch.Tensor:
    """Every token of ``x [..., Q, D]`` attends to all (valid ``[..., Q]``) tokens of its axis."""
    k, v = self_attention_kv(layer, x)
    mask = torch.ones(x.shape[:-1], dtype=torch.bool, device=x.device) if valid is None else valid
    return layer(x, k, v, mask.unsqueeze(-2))


def relative_features(pos_i: torch.Tensor, head_i: torch.Tensor, pos_j: torch.Tensor,
                      head_j: torch.Tensor) -> torch.Tensor:
    """``[..., 3]`` = (distance, azimuth of j in i's frame, heading of j relative to i).

    Shapes broadcast: ``pos_* [..., 2]``, ``head_* [...]``. Same numbers as
    `imr.geometry.relative_pose`, except that the azimuth is computed as the angle from i's
    heading vector to ``pos_j - pos_i`` (`imr.geometry.angle_between`), which is exactly 0
    for coincident points (e.g. a polygon and its first point vector) whatever the scene's
    rotation, where ``atan2(d) - head_i`` would be ``-head_i``.
    """
    d = pos_j - pos_i
    hv = torch.stack([head_i.cos(), head_i.sin()], dim=-1)
    hv, d = torch.broadcast_tensors(hv, d)
    dist = torch.linalg.vector_norm(d, dim=-1)
    return torch.stack([dist, angle_between(hv, d), wrap_angle(head_j - head_i).expand_as(dist)],
                       dim=-1)


def masked_zero(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``x`` with entries where ``valid`` (broadcast over trailing dims) is False set to 0."""
    while valid.dim() < x.dim():
        valid = valid.unsqueeze(-1)
    return torch.where(valid, x, torch.zeros((), dtype=x.dtype, device=x.device))


__all__ = [
    "MLP", "FourierEmbedding", "RelationAttention", "gather_senders", "init_weights",
    "masked_softmax", "masked_zero", "relative_features", "self_attention",
    "self_attention_kv",
]


def embed_pairs(emb: FourierEmbedding, feats: torch.Tensor, valid: torch.Tensor,
                cats: torch.Tensor | None = None, compact: bool = True) -> torch.Tensor:
    """Relation embeddings ``[..., D]`` of pair features ``feats [..., C]`` (zeros where invalid).

    ``valid [...]``; ``cats [..., D]`` optional categorical embeddings. With ``compact`` only
    the valid pairs go through the embedding (much less compute and memory on sparse,
    padded neighbour sets); without it every slot is embedded (static shapes throughout,
    for torch.compile / ONNX export). Both give the same values at valid slots.
    """
    if not compact:
        return masked_zero(emb(feats, cats), valid)
    sel = emb(feats[valid], None if cats is None else cats[valid])
    out = sel.new_zeros(*valid.shape, sel.shape[-1])
    return out.masked_scatter(valid.unsqueeze(-1), sel)
