"""Decoder building blocks: interaction layer / block, trajectory re-encoder, world scorer.

World queries are ``h [M, K, D]`` (M query rows, see `DecoderContext`). Every key/value
that does not depend on the world index (history tokens, polygons, all relation embeddings)
is projected once per layer module by `InteractionLayer.prepare` and shared by the K
worlds (`RelationAttention.forward_shared`, or a size-1 broadcast axis).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from imr.geometry import rotate
from imr.model.config import ModelConfig
from imr.model.context import DecoderContext
from imr.model.attention import attention, self_attention
from imr.model.layers import MLP, Float32MLP
from imr.model.ops import take_rows


Prepared = dict[str, torch.Tensor]

TRAJ_UNIT = 10.0
"""Metres per unit of the trajectory re-encoder's inputs (futures of tens of metres -> O(1))."""


class InteractionLayer(nn.Module):
    """History -> query, map -> query, other agents of the same world -> query."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.t2m = attention(cfg)
        self.pl2m = attention(cfg) if cfg.use_map else None
        self.a2m = attention(cfg)

    def prepare(self, ctx: DecoderContext) -> Prepared:
        """K-independent keys/values for this layer's weights, in head layout ``[M, H, E, d]``
        (`RelationAttention.split_heads`), computed once and reused by every segment."""
        out: Prepared = {}
        k, v = self.t2m.kv_senders(ctx.x_t)  # [M, T_s, H*d]
        k_r, v_r = self.t2m.kv_relation(ctx.r_t)
        out["t_k"], out["t_v"] = self.t2m.split_heads(k + k_r), self.t2m.split_heads(v + v_r)
        if self.pl2m is not None and ctx.x_pl is not None:
            k, v = self.pl2m.kv_senders(ctx.x_pl)  # [B*P, H*d]
            k_r, v_r = self.pl2m.kv_relation(ctx.r_pl)  # [M, E, H*d]
            out["pl_k"] = self.pl2m.split_heads(take_rows(k, ctx.pl_idx) + k_r)
            out["pl_v"] = self.pl2m.split_heads(take_rows(v, ctx.pl_idx) + v_r)
        k_r, v_r = self.a2m.kv_relation(ctx.r_a)  # [M, E, H*d], shared by the K worlds
        out["a_kr"], out["a_vr"] = self.a2m.split_heads(k_r), self.a2m.split_heads(v_r)
        return out

    def forward(self, h: torch.Tensor, ctx: DecoderContext, pre: Prepared) -> torch.Tensor:
        """``h [M, K, D] -> [M, K, D]``."""
        h = self.t2m.forward_shared(h, pre["t_k"], pre["t_v"], ctx.t_valid, split=True)
        if "pl_k" in pre:
            h = self.pl2m.forward_shared(h, pre["pl_k"], pre["pl_v"], ctx.pl_valid, split=True)
        # the other agents of the same scene, in the same world
        return self.a2m.forward_scene(h, ctx.a_rows, pre["a_kr"], pre["a_vr"], ctx.a_valid)


class InteractionBlock(nn.Module):
    """L interaction layers, then one attention across the K worlds of each agent."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList(InteractionLayer(cfg) for _ in range(cfg.num_layers_per_block))
        self.m2m = attention(cfg, has_relation=False)

    def prepare(self, ctx: DecoderContext) -> list[Prepared]:
        return [layer.prepare(ctx) for layer in self.layers]

    def forward(self, h: torch.Tensor, ctx: DecoderContext, pre: list[Prepared]) -> torch.Tensor:
        """``h [M, K, D] -> [M, K, D]``."""
        for layer, p in zip(self.layers, pre):
            h = layer(h, ctx, p)
        return self_attention(self.m2m, h)


def polynomial_projection(steps: int, degree: int) -> torch.Tensor:
    """``[steps, steps]`` orthogonal projection onto the polynomials of degree < ``degree`` in
    the step index (an orthonormal basis by QR of the Vandermonde matrix, in float64). It is
    symmetric, keeps constants (so the sum over the steps), and is the identity when
    ``degree >= steps``."""
    t = torch.linspace(-1.0, 1.0, steps, dtype=torch.float64)
    basis, _ = torch.linalg.qr(torch.vander(t, min(degree, steps), increasing=True))  # [steps, M]
    return (basis @ basis.T).float()


class SegmentHead(nn.Module):
    """Per-step displacements and Laplace-scale increments of one segment, in metres:
    ``h [..., D] -> (delta, inc)``, each ``[..., T, 2]`` (``inc > 0``), in float32 under any
    autocast. The decoder turns a whole horizon of them into positions and scales with
    `accumulate`.

    Why displacements (QCNet's head form) rather than one MLP output per absolute position:
    a step's position is the sum of the steps before it, so one unit of output moves the
    far future by up to T_f metres while the near future keeps centimetre resolution, and a
    trajectory cannot zig-zag unless its displacements do (the per-position form failed to
    fit even 16 scenes: docs/results.md, "Fitting 16 scenes"). The positions are still
    absolute agent-frame positions of this iteration, not offsets from the previous
    iteration's guess.
    """

    def __init__(self, cfg: ModelConfig, steps: int) -> None:
        super().__init__()
        d = cfg.hidden_dim
        self.steps = steps
        self.loc = Float32MLP(d, d, steps * 2)
        self.scale = Float32MLP(d, d, steps * 2)
        block, degree = cfg.segment_length, cfg.displacement_basis
        self.block = block if 0 < degree < block and steps % block == 0 else 0
        # [block, block] projection of each block of displacements (ModelConfig.displacement_basis);
        # not in the state dict, so checkpoints load with it on or off
        self.register_buffer("smooth", polynomial_projection(block, degree) if self.block else None,
                             persistent=False)

    def zero_offsets(self) -> None:
        """Zero the last displacement layer: with an anchor, an untrained head emits the anchor."""
        nn.init.zeros_(self.loc.net[-1].weight)
        nn.init.zeros_(self.loc.net[-1].bias)

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        delta = self.loc(h).unflatten(-1, (self.steps, 2))  # [..., T, 2] metres per step
        if self.block:  # each block of displacements onto its low-degree polynomials
            blocks = delta.unflatten(-2, (self.steps // self.block, self.block))  # [..., T/L, L, 2]
            with torch.autocast(device_type=delta.device.type, enabled=False):  # metres: float32
                delta = (self.smooth @ blocks).flatten(-3, -2)
        inc = nn.functional.elu(self.scale(h).unflatten(-1, (self.steps, 2))) + 1.0
        return delta, inc


def accumulate(deltas: list[torch.Tensor], incs: list[torch.Tensor], min_scale: float,
               base: torch.Tensor | None = None, turn: torch.Tensor | None = None,
               unit: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Segments of `SegmentHead` outputs ``[..., K, T_j, 2]`` -> positions and Laplace scales
    ``[..., K, sum T_j, 2]``: ``loc = base + unit R(turn_k) cumsum(delta)``, ``scale = unit
    cumsum(inc) + min_scale`` (uncertainty grows along the horizon, as in QCNet). ``base`` (an
    anchor trajectory, broadcastable) defaults to the agent's position at ``T_h - 1``, the
    origin; ``turn [K]`` (radians, ``world_frames: fan``) turns world k's displacements, default
    none; ``unit`` (metres per output unit, broadcastable, e.g. ``[M, 1, 1, 1]``;
    ``step_unit: speed``) defaults to 1."""
    loc = torch.cumsum(torch.cat(deltas, dim=-2), dim=-2)
    if turn is not None:
        loc = rotate(loc, turn.to(loc.dtype)[:, None])  # [K, 1] against [..., K, T]
    scale = torch.cumsum(torch.cat(incs, dim=-2), dim=-2)
    if unit is not None:
        loc, scale = loc * unit, scale * unit
    scale = scale + min_scale
    return (loc if base is None else loc + base), scale


class TrajectoryEncoder(nn.Module):
    """Re-embeds a whole trajectory: positions grouped into tokens of ``traj_patch`` steps,
    per-token MLP + token embedding, temporal self-attention over the T_f / p tokens, then
    an LSTM over them whose final state is the output. ``y [..., T_f, 2] -> [..., D]``."""

    no_weight_decay = ("step_emb",)  # a learned position embedding per token

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.hidden_dim
        self.patch = cfg.traj_patch
        self.step_mlp = MLP(2 * self.patch, d, d)
        self.step_emb = nn.Parameter(torch.empty(cfg.num_future // self.patch, d).normal_(0.0, 0.02))
        self.attn = attention(cfg, has_relation=False)
        self.lstm = nn.LSTM(d, d, batch_first=True)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        lead, (t, _) = y.shape[:-2], y.shape[-2:]
        tokens = y.reshape(-1, t // self.patch, 2 * self.patch) / TRAJ_UNIT  # [N, T_f/p, 2p], O(1)
        x = self.step_mlp(tokens) + self.step_emb  # [N, T_f/p, D]
        x = self_attention(self.attn, x)
        if x.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
            # oneDNN has no reduced-precision LSTM on CPUs without AVX-512 (it raises "could not
            # create a primitive descriptor"): under CPU autocast the LSTM runs in float32, on
            # every CPU alike. Other devices keep autocast's choice.
            with torch.autocast(device_type="cpu", enabled=False):
                _, (h_n, _) = self.lstm(x.float())  # h_n [1, N, D]
        else:
            _, (h_n, _) = self.lstm(x)  # h_n [1, N, D]
        return h_n[0].view(*lead, h_n.shape[-1])


class WorldScorer(nn.Module):
    """One virtual token per world attends over that world's agents: ``[B, A, K, D] -> [B, K]``."""

    no_weight_decay = ("token",)  # the learned query token

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.hidden_dim
        self.token = nn.Parameter(torch.empty(d).normal_(0.0, 0.02))
        self.attn = attention(cfg, has_relation=False)
        self.out = Float32MLP(d, d, 1)

    def forward(self, h: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``h [B, A, K, D]``, ``mask [B, A]`` (agents the score reads) -> ``[B, K]``."""
        b, _, kk, d = h.shape
        k, v = self.attn.kv_senders(h.transpose(1, 2))  # [B, K, A, H*d]
        x = self.token.expand(b, kk, d)  # [B, K, D]
        x = self.attn(x, k, v, mask.unsqueeze(1))  # each world reads its own agents
        return self.out(x).squeeze(-1)
