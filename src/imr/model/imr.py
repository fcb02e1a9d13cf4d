"""`IMR`: the whole model as a pure ``nn.Module`` mapping a `Batch` to a `Prediction`.

encoder (QCNet-style, `imr.model.encoder`) -> decoder context (relative embeddings, once per
forward, `imr.model.context`) -> iterative segmented decoder (`imr.model.decoder`) or the
QCNet-style propose-and-refine baseline (`imr.model.propose_refine`).

Compute layout: agent-timestep tokens and world queries are rows of flat tables; only valid
tokens (inside the receptive field of what the decoder reads), agents present at ``T_h - 1``
and valid (receiver, sender) pairs are computed, and neighbour sets are trimmed to the
largest count in the batch, so shapes depend on the data. Agents absent at ``T_h - 1`` are
never predicted (see `imr.batch`): their outputs are finite placeholders (loc 0, scale 1,
mode logit 0).

Input hygiene: every masked-out entry (padding agents, steps, polygons, points) is set to
zero before use, so garbage (even NaN) in padding never reaches a real agent's output. A
batch without a map (``P = 0`` or ``V = 0``) gets one invalid dummy polygon / point, so a
map-less scene behaves exactly like a scene whose polygons are all masked.
"""

from __future__ import annotations

from dataclasses import replace

import torch
import torch.nn as nn

from imr.batch import Batch, Prediction
from imr.model.anchors import anchor_trajectories, last_step_local, world_turns
from imr.model.blocks import SegmentHead
from imr.model.config import ModelConfig
from imr.model.context import DecoderRelations
from imr.model.decoder import IterativeDecoder
from imr.model.encoder import AgentEncoder, MapEncoder
from imr.model.lanes import LaneCache
from imr.model.layers import init_weights, masked_zero
from imr.model.propose_refine import ProposeRefineDecoder


def _pad_axis(x: torch.Tensor, dim: int, size: int) -> torch.Tensor:
    if x.shape[dim] >= size:
        return x
    shape = list(x.shape)
    shape[dim] = size - x.shape[dim]
    return torch.cat([x, x.new_zeros(shape)], dim=dim)


def sanitize_batch(batch: Batch) -> Batch:
    """Zero every masked-out input and give map-less batches one invalid polygon / point."""
    b = batch
    if b.polygon_valid.shape[1] == 0 or b.point_valid.shape[2] == 0:
        p = max(b.polygon_valid.shape[1], 1)
        v = max(b.point_valid.shape[2], 1)
        pad = {}
        for name in ("polygon_position", "polygon_orientation", "polygon_type",
                     "polygon_is_intersection", "polygon_valid"):
            pad[name] = _pad_axis(getattr(b, name), 1, p)
        pad["polygon_relation"] = _pad_axis(_pad_axis(b.polygon_relation, 1, p), 2, p)
        for name in ("point_position", "point_orientation", "point_magnitude", "point_type",
                     "point_side", "point_valid"):
            pad[name] = _pad_axis(_pad_axis(getattr(b, name), 1, p), 2, v)
        b = replace(b, **pad)
    a_valid = b.agent_valid & b.agent_mask.unsqueeze(-1)
    pl_valid = b.polygon_valid
    pt_valid = b.point_valid & pl_valid.unsqueeze(-1)
    rel_valid = pl_valid.unsqueeze(-1) & pl_valid.unsqueeze(-2)
    return replace(
        b,
        agent_position=masked_zero(b.agent_position, a_valid),
        agent_heading=masked_zero(b.agent_heading, a_valid),
        agent_velocity=masked_zero(b.agent_velocity, a_valid),
        agent_type=masked_zero(b.agent_type, b.agent_mask),
        agent_category=masked_zero(b.agent_category, b.agent_mask),
        polygon_position=masked_zero(b.polygon_position, pl_valid),
        polygon_orientation=masked_zero(b.polygon_orientation, pl_valid),
        polygon_type=masked_zero(b.polygon_type, pl_valid),
        polygon_is_intersection=masked_zero(b.polygon_is_intersection, pl_valid),
        polygon_relation=masked_zero(b.polygon_relation, rel_valid),
        point_position=masked_zero(b.point_position, pt_valid),
        point_orientation=masked_zero(b.point_orientation, pt_valid),
        point_magnitude=masked_zero(b.point_magnitude, pt_valid),
        point_type=masked_zero(b.point_type, pt_valid),
        point_side=masked_zero(b.point_side, pt_valid),
        agent_mask=b.agent_mask,
    )


class IMR(nn.Module):
    """``IMR(cfg)(batch, iterations=None) -> Prediction`` (shapes in `imr.batch`).

    ``iterations``: how many decoder iterations to run and return (early exit, e.g.
    ``imr predict --iterations``); default all ``cfg.num_iterations``.
    The propose-and-refine decoder always has two (proposal, refinement).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.map_encoder = MapEncoder(cfg) if cfg.use_map else None
        self.agent_encoder = AgentEncoder(cfg)
        self.relations = DecoderRelations(cfg)
        if cfg.decoder == "iterative":
            self.decoder = IterativeDecoder(cfg)
        elif cfg.decoder == "propose_refine":
            self.decoder = ProposeRefineDecoder(cfg)
        else:
            raise ValueError(f"ModelConfig.decoder={cfg.decoder!r}: use 'iterative' or "
                             "'propose_refine'")
        # a memo of the lane searches of scenes seen before (the same anchors, no search), not state
        self.lane_cache = LaneCache() if cfg.anchor == "lane" else None
        self.apply(init_weights)
        if cfg.anchor != "none":  # start exactly at the anchors; training learns the offsets
            for m in self.modules():
                if isinstance(m, SegmentHead):
                    m.zero_offsets()
        if cfg.refine == "offset":  # an untrained later iteration repeats the one before
            for heads in self.decoder.heads[1:]:
                for head in heads:
                    head.zero_offsets()

    @property
    def max_iterations(self) -> int:
        return 2 if self.cfg.decoder == "propose_refine" else self.cfg.num_iterations

    def resolve_iterations(self, iterations: int | None) -> int:
        """The number of decoder iterations a forward call runs."""
        n = self.max_iterations if iterations is None else iterations
        if not 1 <= n <= self.max_iterations:
            raise ValueError(f"IMR: iterations={n} must be in [1, {self.max_iterations}]")
        return n

    def forward(self, batch: Batch, iterations: int | None = None) -> Prediction:
        cfg = self.cfg
        if batch.num_history != cfg.num_history:
            raise ValueError(
                f"IMR: the batch has T_h={batch.num_history} history steps but the model "
                f"config says num_history={cfg.num_history}; use the config for this dataset"
            )
        n = self.resolve_iterations(iterations)
        batch = sanitize_batch(batch)
        x_pl = self.map_encoder(batch) if self.map_encoder is not None else None
        # the decoder reads only the last decoder_history_span steps of x_a
        first = batch.num_history - min(cfg.decoder_history_span, batch.num_history)
        x_a = self.agent_encoder(batch, x_pl, first)  # [B, A, T_h, D]
        ctx = self.relations(batch, x_a, x_pl)
        base = None
        if cfg.anchor != "none":  # heads emit offsets from kinematic anchors (imr.model.anchors)
            anchors = anchor_trajectories(batch, cfg.anchor, cfg.num_modes, cfg.num_future,
                                          cfg.anchor_min_step, cfg.anchor_hypotheses, self.lane_cache)
            base = anchors.flatten(0, 1)[ctx.rows]  # [M, K, T_f, 2]
        turn = None
        if cfg.world_frames == "fan":  # each world decodes in its own turned frame
            turn = torch.tensor(world_turns(cfg.num_modes), dtype=batch.agent_position.dtype,
                                device=batch.agent_position.device)  # [K]
        unit = None
        if cfg.step_unit == "speed":  # heads emit in units of the agent's own last step
            speed = last_step_local(batch).norm(dim=-1).clamp_min(cfg.step_unit_floor)  # [B, A]
            unit = speed.flatten()[ctx.rows].view(-1, 1, 1, 1).to(batch.agent_position.dtype)  # [M, 1, 1, 1]
        loc, scale, world_logits, mode_logits = self.decoder(ctx, n, base, turn, unit)  # [I, B, A, K, T_f, 2]
        dt = batch.agent_position.dtype  # float32 outputs even under bf16/fp16 autocast
        return Prediction(loc=loc.to(dt), scale=scale.to(dt), world_logits=world_logits.to(dt),
                          mode_logits=mode_logits.to(dt))
