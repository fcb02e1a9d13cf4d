"""Small ops of every attention layer, written for speed on CPU.

- `masked_softmax`: a softmax over the valid entries whose backward needs only its output
  (autograd of the composed form saves ~4 intermediates of the attention-weight size and
  runs ~8 kernels backward; this saves one tensor and runs 3), and whose exponents never
  reach the denormal range (`EXP_FLOOR`).
- `Dropout`: on CPU, keep-masks come from 15-bit integers (two per ``int32`` of
  ``Tensor.random_``), cheaper than ``bernoulli_`` (timings in docs/benchmarks.md). On other
  devices it is ``F.dropout`` (fused there).
- `softmax`: ``torch.softmax``, but over an axis shorter than one SIMD vector on CPU the same
  sums as whole-tensor ops (torch's kernel is ~4x slower there).
- `take_rows`: ``x[idx]`` by ``index_select``, whose backward is cheaper.
- `segment_softmax`: a softmax over each receiver's senders when senders are listed flat with
  their receiver's index (no padding).
"""

from __future__ import annotations

import functools

import torch
import torch.nn as nn
import torch.nn.functional as F

EXP_FLOOR = -80.0
"""Softmax exponents are clamped here: ``exp`` of a float32 below about -87 is a denormal (or
underflows), which x86 CPUs compute far slower (docs/benchmarks.md); ``exp(-80) = 1.8e-35`` is negligible against the row's largest term, 1. Masked entries are
zeroed afterwards, so they are exact zeros as before."""

MASK_BITS = 15
"""Random bits per CPU dropout decision: the drop probability is rounded to a multiple of 2^-15."""


class _Softmax(torch.autograd.Function):
    """Softmax over ``dim``, restricted to ``valid`` unless it is None; the backward needs only the output."""

    @staticmethod
    def forward(ctx, sim: torch.Tensor, valid: torch.Tensor | None, dim: int) -> torch.Tensor:
        if valid is None:
            y = sim - sim.amax(dim=dim, keepdim=True)
            y.clamp_min_(EXP_FLOOR).exp_()
        else:
            y = torch.where(valid, sim, torch.finfo(sim.dtype).min)
            y.sub_(y.amax(dim=dim, keepdim=True)).clamp_min_(EXP_FLOOR).exp_().mul_(valid)
        y.div_(y.sum(dim=dim, keepdim=True).clamp_min_(torch.finfo(sim.dtype).tiny))
        ctx.save_for_backward(y)
        ctx.dim = dim
        return y

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        (y,) = ctx.saved_tensors
        gy = g * y
        return gy.sub_(y * gy.sum(dim=ctx.dim, keepdim=True)), None, None


def masked_softmax(sim: torch.Tensor, valid: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Softmax of ``sim`` over ``dim`` restricted to ``valid`` (bool, broadcastable to
    ``sim``'s shape). Invalid entries are exactly 0; a row with no valid entry gives all
    zeros (finite, with zero gradients), not NaN."""
    return _Softmax.apply(sim, valid, dim)


@functools.cache
def cpu_vector_width() -> int:
    """float32 lanes of the SIMD kernels this torch runs on this CPU (16 with AVX-512, else 8)."""
    return 16 if "AVX512" in torch.backends.cpu.get_cpu_capability() else 8


def softmax(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """``torch.softmax(x, dim)``, except on CPU over an axis shorter than one SIMD vector
    (`cpu_vector_width`), where torch's kernel runs about 4x slower than these four
    whole-tensor ops (2 M floats in rows of 4-15: 36-45 ms against 8-11 ms on one AVX-512
    thread; from 16 on torch's is 2-3x faster; docs/benchmarks.md). Exponents are clamped at
    `EXP_FLOOR`, as in `masked_softmax`."""
    if x.device.type == "cpu" and x.shape[dim] < cpu_vector_width():
        return _Softmax.apply(x, None, dim)
    return torch.softmax(x, dim)


def keep_mask(shape: torch.Size, p: float, device: torch.device) -> tuple[torch.Tensor, float]:
    """``(keep [shape] bool, p_eff)``: each entry False with probability ``p_eff``, where
    ``p_eff = round(p * 2^15) / 2^15``, from the CPU generator (so activation checkpointing,
    which restores its state, recomputes the same mask)."""
    n = shape.numel()
    threshold = round(p * (1 << MASK_BITS))
    words = torch.empty((n + 1) // 2, dtype=torch.int32, device=device).random_()
    bits = words.view(torch.int16)[:n].view(shape).bitwise_and_((1 << MASK_BITS) - 1)
    return bits >= threshold, threshold / (1 << MASK_BITS)


def dropout(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """Inverted dropout: ``x`` zeroed where dropped, else scaled by ``1 / (1 - p)`` (the CPU
    path: see the module docstring)."""
    if not training or p == 0.0:
        return x
    if x.device.type != "cpu" or p >= 1.0:
        return F.dropout(x, p, True)
    keep, p_eff = keep_mask(x.shape, p, x.device)
    # where, not x * keep: a CPU binary op first copies a bool operand to float; autograd
    # saves only the bool mask
    return torch.where(keep, x, 0.0).mul_(1.0 / (1.0 - p_eff))


class Dropout(nn.Module):
    """`dropout` as a module (the drop-in for ``nn.Dropout``; same ``p`` attribute, no state)."""

    def __init__(self, p: float) -> None:
        super().__init__()
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"dropout probability must be in [0, 1], got {p}")
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return dropout(x, self.p, self.training)

    def extra_repr(self) -> str:
        return f"p={self.p}"


def take_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[idx]`` for an integer ``idx [*I]`` into the first axis of ``x [N, *C]`` ->
    ``[*I, *C]``, by ``index_select``: its backward is ``index_add_``, cheaper on CPU than the
    ``index_put_(accumulate=True)`` behind advanced indexing."""
    return x.index_select(0, idx.reshape(-1)).view(*idx.shape, *x.shape[1:])


def segment_softmax(sim: torch.Tensor, seg: torch.Tensor, num_segments: int) -> torch.Tensor:
    """Softmax of ``sim [N, *C]`` within each segment: entries with the same ``seg [N]`` (in
    ``0..num_segments-1``) sum to 1. Empty segments have no entries. The per-segment maximum
    is subtracted for stability (detached: a softmax does not depend on it) and exponents are
    clamped at `EXP_FLOOR`, as in `masked_softmax`."""
    idx = seg.view(-1, *([1] * (sim.dim() - 1))).expand_as(sim)
    top = sim.new_full((num_segments, *sim.shape[1:]), torch.finfo(sim.dtype).min)
    top = top.scatter_reduce(0, idx, sim.detach(), "amax", include_self=True)
    e = (sim - take_rows(top, seg)).clamp_min(EXP_FLOOR).exp()
    den = sim.new_zeros(num_segments, *sim.shape[1:]).index_add(0, seg, e)
    return e / take_rows(den, seg).clamp_min(torch.finfo(sim.dtype).tiny)
