"""Tiny IMR configs, layers and output comparisons shared by the model tests (`test_model`,
`test_output_forms`, `test_layers`, `test_embeddings`)."""

from __future__ import annotations

import torch

from imr.model import IMR, ModelConfig
from imr.model.attention import RelationAttention
from imr.training.model_size import TINY_MODEL

T_H, T_F = 8, 6  # observed and predicted steps of the tiny batches


def tiny(**kw) -> ModelConfig:
    """The tiny model of every model test, with ``kw`` changed."""
    base = TINY_MODEL.fields() | dict(
        num_history=T_H, num_future=T_F, num_modes=3, num_iterations=3, num_segments=2, time_span=3,
        decoder_history_span=4, pl2pl_neighbors=4, pl2a_neighbors=4, a2a_neighbors=3, pl2m_neighbors=5,
        a2m_neighbors=3, dropout=0.0)
    base.update(kw)
    return ModelConfig(**base)


def model(cfg: ModelConfig, dtype=torch.float32, seed: int = 0) -> IMR:
    """``IMR(cfg)`` seeded, in ``dtype``, in eval mode."""
    torch.manual_seed(seed)
    return IMR(cfg).to(dtype).eval()


def attention_layer(dim: int = 8, has_relation: bool = True) -> RelationAttention:
    """A seeded two-head `RelationAttention` without dropout, in eval mode."""
    torch.manual_seed(0)
    return RelationAttention(dim, num_heads=2, head_dim=4, dropout=0.0, has_relation=has_relation).eval()


def close(p, q, atol, agents=None, unit: float = 10.0):
    """Outputs equal to ``atol``; positions and scales in units of ``unit`` metres."""
    a = slice(None) if agents is None else slice(0, agents)
    for name in ("loc", "scale", "mode_logits"):
        x, y = getattr(p, name), getattr(q, name)
        if name != "mode_logits":
            x, y = x / unit, y / unit
        x = x[:, :, a] if name != "mode_logits" else x[:, a]
        y = y[:, :, a] if name != "mode_logits" else y[:, a]
        torch.testing.assert_close(x, y, atol=atol, rtol=0, msg=name)
    torch.testing.assert_close(p.world_logits, q.world_logits, atol=atol, rtol=0)


def dummy_loss(p) -> torch.Tensor:
    """A scalar that reads every output of prediction ``p`` (for gradient tests)."""
    return (p.loc.square().mean() + p.scale.mean() + p.world_logits.square().mean()
            + p.mode_logits.square().mean())
