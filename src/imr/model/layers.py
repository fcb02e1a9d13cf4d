"""Building blocks: MLP heads, the Fourier embedding of relative features, relation
embeddings of neighbour sets (`Pairs`), init and checkpointing helpers. The attention layer
that consumes them is `imr.model.attention.RelationAttention`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Callable

import torch
import torch.nn as nn
from torch.utils.checkpoint import CheckpointPolicy, checkpoint, create_selective_checkpoint_contexts

from imr.geometry import angle_between, wrap_angle
from imr.model.config import ModelConfig, Recompute


FREQ_INIT_STD = 0.02
"""Standard deviation of the initial Fourier frequencies, in cycles per unit (QCNet's)."""


def init_lstm(m: nn.LSTM) -> None:
    """Xavier-uniform input weights and orthogonal recurrent weights per gate block, zero
    biases except the forget gate's ``bias_ih``, which starts at 1 (Jozefowicz et al., 2015):
    the cell keeps its state at the start of training instead of forgetting half of it each
    step, and orthogonal recurrences keep the state's norm over the T_f / p tokens."""
    h = m.hidden_size
    for name, p in m.named_parameters():
        if name.startswith("weight_ih"):
            for g in range(4):  # gates i, f, g, o, each [H, in]
                nn.init.xavier_uniform_(p.data[g * h:(g + 1) * h])
        elif name.startswith("weight_hh"):
            for g in range(4):
                nn.init.orthogonal_(p.data[g * h:(g + 1) * h])
        elif name.startswith("bias"):
            nn.init.zeros_(p)
            if name.startswith("bias_ih"):
                nn.init.ones_(p.data[h:2 * h])  # forget gate


def init_weights(m: nn.Module) -> None:
    """QCNet-like init: Xavier-uniform linears, zero biases, unit LayerNorms, N(0, 0.02)
    embedding tables; LSTMs by `init_lstm`."""
    if isinstance(m, nn.LSTM):
        init_lstm(m)
    elif isinstance(m, nn.Linear):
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


class Float32MLP(MLP):
    """`MLP` that always computes in float32, autocast or not: output heads whose values are
    metres or logits (bf16 keeps 8 significant bits: 0.1-0.3 m of rounding at 30-80 m)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with torch.autocast(device_type=x.device.type, enabled=False):
            return self.net(x.to(self.net[0].weight.dtype))  # fp32 weights: fp32 maths


RELATIVE_ANGLES = (1, 2)
"""Angle features of `relative_features` (azimuth, relative heading) and of the temporal
relations that append a time gap to them."""
MOTION_ANGLES = (1, 3)
"""Angle features of the agent encoder's per-step input (motion and velocity to the heading)."""


class FourierEmbedding(nn.Module):
    """QCNet's Fourier embedding of ``C`` continuous features plus categorical embeddings.

    Each feature x_c gets learned frequencies f_c [F]; [cos(2 pi f x), sin(2 pi f x), x]
    goes through its own MLP to D; the C results and the categorical embeddings are summed,
    then LayerNorm -> ReLU -> Linear. ``forward(x [..., C], cats [..., D] | None) -> [..., D]``.
    With ``input_dim = 0`` only the categorical embeddings are used.

    The frequencies start at N(0, 0.02) cycles per unit of the feature, as QCNet's: over the
    50-150 m of a relation that is a few cycles, so nearby inputs get nearby features at the
    start of training (N(0, 1) gives hundreds of radians of phase, a hash of the position);
    training raises them where finer resolution pays. They are not weight-decayed.

    ``angles``: indices of features that are angles in radians. An angle a is embedded through
    its unit vector instead: the first half of its frequencies multiply cos a, the second half
    sin a, and [cos(phase), sin(phase), cos a, sin a] goes through its MLP. That is a function
    of (cos a, sin a), so it is continuous across +-pi, with QCNet's learned frequencies and
    initialisation (near-linear in cos a and sin a at the start). QCNet embeds the raw wrapped
    angle, which jumps by 2 pi there: an angle of exactly +-pi, common in data quantised to
    1 cm, then lands on either side after a rotation of the scene, and the model is no longer
    rotation invariant (docs/results.md, section 5). Same cost: 2F + 2 inputs instead of 2F + 1.
    """

    no_weight_decay = ("freqs",)

    def __init__(self, input_dim: int, hidden_dim: int, num_freq_bands: int,
                 angles: tuple[int, ...] = ()) -> None:
        super().__init__()
        if any(not 0 <= c < input_dim for c in angles) or len(set(angles)) != len(angles):
            raise ValueError(f"FourierEmbedding: angles {angles} must be distinct feature indices < {input_dim}")
        if angles and num_freq_bands < 2:
            raise ValueError("FourierEmbedding: an angle feature needs num_freq_bands >= 2 (half on cos, half on sin)")
        self.input_dim = input_dim
        self.angles = tuple(sorted(angles))
        self.freqs = (nn.Parameter(torch.empty(input_dim, num_freq_bands).normal_(0.0, FREQ_INIT_STD))
                      if input_dim else None)
        self.mlps = nn.ModuleList(
            MLP(2 * num_freq_bands + (2 if c in self.angles else 1), hidden_dim, hidden_dim) for c in range(input_dim)
        )
        self.to_out = nn.Sequential(
            nn.LayerNorm(hidden_dim), nn.ReLU(inplace=True), nn.Linear(hidden_dim, hidden_dim)
        )

    def forward(self, x: torch.Tensor | None, cats: torch.Tensor | None = None) -> torch.Tensor:
        out = cats
        if self.input_dim:
            assert x is not None and x.shape[-1] == self.input_dim, "FourierEmbedding: bad input"
            lead, f = x.shape[:-1], self.freqs.shape[1]
            x2 = x.reshape(-1, self.input_dim)  # [N, C]
            for c, mlp in enumerate(self.mlps):
                # the first Linear of [cos, sin, raw] split by input block: no concatenation
                # and contiguous [N, F] operands
                lin, norm, lin2 = mlp.net[0], mlp.net[1], mlp.net[3]
                w = lin.weight.to(x.dtype)  # [D, 2F + 1] or, for an angle, [D, 2F + 2]
                freq = self.freqs[c].to(x.dtype) * (2 * math.pi)  # [F]
                xc = x2[:, c:c + 1]  # [N, 1]
                if c in self.angles:
                    u = torch.cat([xc.cos(), xc.sin()], dim=1)  # [N, 2] unit vector
                    h = f // 2  # frequencies on cos a; the other f - h on sin a
                    phase = torch.cat([u[:, :1] * freq[:h], u[:, 1:] * freq[h:]], dim=1)  # [N, F]
                    hid = torch.addmm(lin.bias.to(x.dtype), u, w[:, 2 * f:].t())  # [N, D]
                else:
                    phase = xc * freq  # [N, F]
                    hid = torch.addcmul(lin.bias.to(x.dtype), xc, w[:, 2 * f])  # [N, D]
                hid = torch.addmm(torch.addmm(hid, phase.cos(), w[:, :f].t()), phase.sin(),
                                  w[:, f:2 * f].t())
                e = lin2(torch.relu(norm(hid))).view(*lead, hid.shape[-1])
                out = e if out is None else out + e
        if out is None:
            raise ValueError("FourierEmbedding: neither continuous nor categorical inputs given")
        return self.to_out(out)


def fourier_embedding(cfg: ModelConfig, input_dim: int, angles: tuple[int, ...] = ()) -> FourierEmbedding:
    """`FourierEmbedding` of ``input_dim`` features at the config's width and bands; the
    features ``angles`` are embedded periodically unless ``cfg.angle_embedding`` is "linear"."""
    return FourierEmbedding(input_dim, cfg.hidden_dim, cfg.num_freq_bands,
                            angles if cfg.angle_embedding == "periodic" else ())


def gather_senders(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather sender rows: ``x [B, S, C]``, ``idx [B, Q, E]`` -> ``[B, Q, E, C]``."""
    b, q, e = idx.shape
    flat = idx.reshape(b, q * e, 1).expand(b, q * e, x.shape[-1])
    return torch.gather(x, 1, flat).view(b, q, e, x.shape[-1])


@dataclass
class Pairs:
    """Relation embeddings of a neighbour set ``valid [..., E]``.

    ``values [M, D]``: the M valid pairs only, in row-major order of ``valid``. Made by
    `embed_pairs`; `dense` scatters them (or their projections) to ``[..., E, D]``.
    """

    values: torch.Tensor
    valid: torch.Tensor
    _slots: torch.Tensor | None = field(default=None, repr=False)

    def select_rows(self, keep: torch.Tensor) -> Pairs:
        """The pairs of the receivers ``keep [Q]`` (bool over the first axis of ``valid [Q, ...]``)."""
        lead = keep.view(-1, *([1] * (self.valid.dim() - 1)))
        pair_keep = lead.expand_as(self.valid)[self.valid]  # [pairs] bool
        return Pairs(self.values[pair_keep], self.valid[keep])

    def dense(self, values: torch.Tensor | None = None) -> torch.Tensor:
        """``[..., E, C]``: ``values`` (default ``self.values``) at valid slots, zeros elsewhere."""
        x = self.values if values is None else values
        if self._slots is None:  # flat slot of each valid pair, found once per forward
            self._slots = self.valid.reshape(-1).nonzero().squeeze(1)
        # index_copy_, not masked_scatter: same values, and its backward is a gather (cheaper
        # than masked_scatter's masked_select); in place on fresh zeros, so no clone
        out = x.new_zeros(self.valid.numel(), x.shape[-1]).index_copy_(0, self._slots, x)
        return out.view(*self.valid.shape, x.shape[-1])


def relative_features(pos_i: torch.Tensor, head_i: torch.Tensor, pos_j: torch.Tensor,
                      head_j: torch.Tensor) -> torch.Tensor:
    """``[..., 3]`` = (distance, azimuth of j in i's frame, heading of j relative to i).

    Shapes broadcast: ``pos_* [..., 2]``, ``head_* [...]``. The azimuth is the angle from i's
    heading vector to ``pos_j - pos_i`` (`imr.geometry.angle_between`), exactly 0 for
    coincident points (e.g. a polygon and its first point vector) whatever the scene's
    rotation, where ``atan2(d) - head_i`` would be ``-head_i``; the relative heading is
    ``head_j - head_i`` wrapped. All three are invariant to moving or rotating the scene.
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
    "MLP", "MOTION_ANGLES", "RELATIVE_ANGLES", "Float32MLP", "FourierEmbedding", "Pairs", "embed_pairs",
    "fourier_embedding", "gather_senders", "init_weights", "masked_zero", "maybe_checkpoint",
    "relative_features",
]


_MATMULS = (torch.ops.aten.mm.default, torch.ops.aten.addmm.default)
_RNN = torch.ops.aten.mkldnn_rnn_layer.default


def _inner_dim(op, args) -> int:
    """Inner dimension ``k`` of ``mm(a [M, k], b)`` or ``addmm(bias, a [M, k], b)``."""
    return args[1 if op is torch.ops.aten.addmm.default else 0].shape[-1]


def _keep_context(keep_inner: int) -> Callable:
    """``context_fn`` of `torch.utils.checkpoint.checkpoint` that keeps the outputs of the LSTM
    and of matrix products with an inner dimension >= ``keep_inner`` (`Recompute`)."""

    def policy(ctx, op, *args, **kwargs) -> CheckpointPolicy:
        keep = op is _RNN or (op in _MATMULS and _inner_dim(op, args) >= keep_inner)
        return CheckpointPolicy.MUST_SAVE if keep else CheckpointPolicy.PREFER_RECOMPUTE

    return functools.partial(create_selective_checkpoint_contexts, policy)


def maybe_checkpoint(how: Recompute | bool, fn: Callable[..., torch.Tensor], *args) -> torch.Tensor:
    """``fn(*args)``, recomputed in backward when ``how`` is on and gradients are on; a
    `Recompute` with ``keep_inner`` keeps the outputs it names instead of recomputing them
    (selective checkpointing; ``ModelConfig.recompute_keep_inner``), except under autocast:
    autocast caches its casts of the weights, so a region whose weights were already cast
    (a decoder block's later segments, the re-encoder's later iterations) dispatches fewer
    casts in the forward than in its recompute, which PyTorch's selective checkpointing
    cannot match; such regions are recomputed in full."""
    if not (how and torch.is_grad_enabled()):
        return fn(*args)
    keep_inner = how.keep_inner if isinstance(how, Recompute) else 0
    device = next((a.device.type for a in args if isinstance(a, torch.Tensor)), "cpu")
    if keep_inner and not torch.is_autocast_enabled(device):
        return checkpoint(fn, *args, use_reentrant=False, context_fn=_keep_context(keep_inner))
    return checkpoint(fn, *args, use_reentrant=False)


def embed_pairs(emb: FourierEmbedding, feats: torch.Tensor, valid: torch.Tensor,
                cats: torch.Tensor | None = None, recompute: Recompute | bool = False) -> Pairs:
    """Relation embeddings of pair features ``feats [..., C]`` on the neighbour set ``valid [...]``.

    ``cats [..., D]`` optional categorical embeddings. Only the valid pairs are embedded (and
    later projected, see `RelationAttention.kv_relation`): padded slots cost no compute.
    ``recompute``: activation checkpointing of the embedding.
    """
    sel = maybe_checkpoint(recompute, emb, feats[valid], None if cats is None else cats[valid])
    return Pairs(sel, valid)
