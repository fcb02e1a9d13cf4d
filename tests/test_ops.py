"""The hand-written elementwise ops: masked softmax backward, CPU dropout, row gathers."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from imr.model.ops import MASK_BITS, Dropout, cpu_vector_width, dropout, keep_mask, masked_softmax, softmax, take_rows

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _composed_softmax(sim: torch.Tensor, valid: torch.Tensor, dim: int) -> torch.Tensor:
    """The reference: masked softmax from autograd-tracked primitives."""
    s = sim.masked_fill(~valid, float("-inf"))
    e = torch.exp(s - s.amax(dim, keepdim=True).clamp_min(-1e30).detach()) * valid
    return e / e.sum(dim, keepdim=True).clamp_min(1e-300)


@pytest.mark.parametrize("dim", [-1, -2])
def test_masked_softmax_gradient_equals_autograd_of_the_composed_form(dim):
    g = torch.Generator().manual_seed(0)
    sim = torch.randn(4, 3, 5, generator=g, dtype=torch.float64, requires_grad=True)
    valid = torch.rand(4, 1, 5, generator=g) > 0.4  # broadcast over the middle axis
    valid[1] = False  # a row (dim=-1) / column block (dim=-2) with nothing valid
    if dim == -2:
        valid = torch.rand(4, 3, 1, generator=g) > 0.4
        valid[2] = False
    out, ref = masked_softmax(sim, valid, dim), _composed_softmax(sim, valid, dim)
    torch.testing.assert_close(out, ref)
    w = torch.randn(out.shape, generator=g, dtype=torch.float64)
    (g_out,) = torch.autograd.grad((out * w).sum(), sim)
    (g_ref,) = torch.autograd.grad((ref * w).sum(), sim)
    torch.testing.assert_close(g_out, g_ref)
    assert torch.all(g_out[~valid.expand_as(sim)] == 0)
    assert torch.autograd.gradcheck(lambda s: masked_softmax(s, valid, dim), (sim,))


def test_cpu_dropout_drops_the_right_share_and_keeps_the_mean():
    torch.manual_seed(0)
    x = torch.ones(400_000)
    y = dropout(x, 0.1, training=True)
    kept = y != 0
    p_eff = round(0.1 * (1 << MASK_BITS)) / (1 << MASK_BITS)
    # 400k Bernoulli(0.1) draws: std of the share 4.7e-4; 5 std
    assert abs(1 - kept.float().mean().item() - 0.1) < 2.5e-3
    torch.testing.assert_close(y[kept], torch.full_like(y[kept], 1 / (1 - p_eff)))
    assert abs(y.mean().item() - 1.0) < 3e-3  # inverted dropout keeps the expectation
    # neighbouring entries (the two halves of one random int32) are not correlated
    pairs = kept.view(-1, 2).float()
    corr = torch.corrcoef(pairs.t())[0, 1].item()
    assert abs(corr) < 0.01


def test_cpu_dropout_is_seeded_identity_in_eval_and_passes_masked_gradients():
    x = torch.randn(64, 32, requires_grad=True)
    torch.manual_seed(3)
    a = dropout(x, 0.3, training=True)
    torch.manual_seed(3)
    b = dropout(x, 0.3, training=True)
    assert torch.equal(a, b)  # the same generator state -> the same mask (checkpoint replay)
    layer = Dropout(0.3).eval()
    assert layer(x) is x and dropout(x, 0.0, True) is x
    (g,) = torch.autograd.grad(a.sum(), x)
    keep = a != 0
    assert torch.all(g[~keep] == 0)
    torch.testing.assert_close(g[keep], (a / x)[keep])  # the gradient is the applied scale
    assert torch.all(dropout(x, 1.0, True) == 0)
    with pytest.raises(ValueError, match="dropout probability"):
        Dropout(1.5)


def test_keep_mask_shape_and_odd_sizes():
    torch.manual_seed(1)
    keep, p_eff = keep_mask(torch.Size([3, 5, 7]), 0.5, torch.device("cpu"))
    assert keep.shape == (3, 5, 7) and keep.dtype == torch.bool and p_eff == 0.5
    assert 0 < keep.sum() < keep.numel()


def test_dropout_module_matches_torch_statistics_in_a_layer():
    """Drop-in for nn.Dropout: the same p attribute and train/eval switch."""
    layer = Dropout(0.25)
    assert layer.p == 0.25 and "p=0.25" in repr(layer)
    x = torch.ones(10_000)
    ours = (layer.train()(x) == 0).float().mean().item()
    theirs = (F.dropout(x, 0.25, True) == 0).float().mean().item()
    assert abs(ours - theirs) < 0.03


def test_take_rows_equals_indexing_with_gradients():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(6, 3, 4, generator=g, requires_grad=True)
    idx = torch.tensor([[5, 0, 0], [2, 2, 1]])
    out = take_rows(x, idx)
    assert out.shape == (2, 3, 3, 4)
    assert torch.equal(out, x[idx])
    w = torch.randn(out.shape, generator=g)
    (g1,) = torch.autograd.grad((out * w).sum(), x)
    (g2,) = torch.autograd.grad((x[idx] * w).sum(), x)
    torch.testing.assert_close(g1, g2)  # repeated rows accumulate


def test_masked_softmax_floor_changes_nothing_on_far_apart_scores():
    """Scores 100-10^4 below the row maximum (whose exponents EXP_FLOOR clamps) still get
    weights of ~0 and the rest match torch.softmax."""
    sim = torch.tensor([[0.0, -1.0, -100.0, -1e4], [5.0, 5.0, -300.0, 2.0]])
    out = masked_softmax(sim, torch.ones_like(sim, dtype=torch.bool))
    torch.testing.assert_close(out, torch.softmax(sim, -1), atol=1e-30, rtol=1e-6)
    assert torch.all(out[:, 2:3] < 1e-34)


def test_cpu_dropout_equals_the_masked_form_and_saves_only_the_mask():
    from imr.model.ops import keep_mask

    x = torch.randn(50, 7, requires_grad=True)
    torch.manual_seed(5)
    out = dropout(x, 0.2, training=True)
    torch.manual_seed(5)
    keep, p_eff = keep_mask(x.shape, 0.2, x.device)
    torch.testing.assert_close(out, torch.where(keep, x, 0.0) / (1 - p_eff), rtol=1e-6, atol=0)
    saved = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t) or t, lambda t: t):
        torch.manual_seed(5)
        dropout(x, 0.2, training=True)
    assert [t.dtype for t in saved] == [torch.bool]  # not x, not a float copy of the mask


@pytest.mark.parametrize("n", [1, 4, 12, 15, 16, 20])
@pytest.mark.parametrize("dim", [-1, -2])
def test_softmax_equals_torch_softmax_below_and_above_the_vector_width(n, dim):
    """Values and input gradients match ``torch.softmax`` (float64) on both sides of
    `cpu_vector_width`, where the two kernels differ, along any axis; a row of large
    logits stays finite."""
    g = torch.Generator().manual_seed(n)
    shape = (3, n, 5) if dim == -2 else (3, 5, n)
    x = (torch.randn(*shape, generator=g, dtype=torch.float64) * 4).requires_grad_()
    w = torch.randn(*shape, generator=g, dtype=torch.float64)
    y, ref = softmax(x, dim), torch.softmax(x, dim)
    torch.testing.assert_close(y, ref)
    (gy,), (gr,) = (torch.autograd.grad((o * w).sum(), x) for o in (y, ref))
    torch.testing.assert_close(gy, gr)
    big = torch.full((2, n), 1e4).index_fill_(1, torch.tensor([0]), 2e4)
    assert torch.isfinite(softmax(big)).all() and torch.allclose(softmax(big)[:, 0], torch.ones(2))
    assert cpu_vector_width() in (8, 16)
