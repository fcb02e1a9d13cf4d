"""The heads' displacement basis (`ModelConfig.displacement_basis`,
`imr.model.blocks.polynomial_projection`): what it keeps, what it removes, float32 under
autocast, and the model with it (invariance is in tests/test_model.py)."""

from __future__ import annotations

import pytest
import torch

from batch_factory import random_batch
from test_model import T_F, T_H, model, tiny  # the tiny model and scene sizes of the model tests

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_polynomial_projection_keeps_low_degrees_and_sums_and_drops_wiggles():
    from imr.model.blocks import polynomial_projection

    P = polynomial_projection(20, 4).double()  # [20, 20]
    torch.testing.assert_close(P, P.T)
    torch.testing.assert_close(P @ P, P, atol=1e-6, rtol=0)
    t = torch.arange(20, dtype=torch.float64)
    cubic = 0.3 - 0.2 * t + 0.01 * t**2 - 0.001 * t**3
    torch.testing.assert_close(P @ cubic, cubic, atol=1e-5, rtol=0)
    x = torch.randn(20, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    assert float((P @ x).sum()) == pytest.approx(float(x.sum()), abs=1e-5)  # the block's end point
    wiggle = torch.tensor([(-1.0) ** i for i in range(20)], dtype=torch.float64)
    assert float((P @ wiggle).norm()) < 0.25 * float(wiggle.norm())
    torch.testing.assert_close(polynomial_projection(5, 5), torch.eye(5), atol=1e-6, rtol=0)


@torch.no_grad()
def test_displacement_basis_keeps_segment_end_points_and_straightens_each_segment():
    """Same weights with and without the basis: the first iteration's positions agree at every
    segment's end (the projection keeps each block's summed displacement), and with two
    polynomials every segment's displacements are linear in the step (second difference 0)."""
    plain = model(tiny(), torch.float64)
    smooth = model(tiny(displacement_basis=2), torch.float64)
    smooth.load_state_dict(plain.state_dict())  # the projection is not in the state dict
    batch = random_batch(dtype=torch.float64, t_h=T_H, t_f=T_F)
    p, q = plain(batch), smooth(batch)
    L = T_F // 2
    torch.testing.assert_close(q.loc[0, ..., L - 1::L, :], p.loc[0, ..., L - 1::L, :])
    assert not torch.allclose(q.loc[0], p.loc[0])
    path = torch.cat([torch.zeros_like(q.loc[0, ..., :1, :]), q.loc[0]], -2)  # the origin first
    step = path.diff(dim=-2).unflatten(-2, (2, L))  # [B, A, K, S, L, 2]
    torch.testing.assert_close(step.diff(n=2, dim=-2), torch.zeros_like(step.diff(n=2, dim=-2)), atol=1e-6, rtol=0)  # P in float32


def test_displacement_basis_under_bf16_autocast_stays_float32():
    from imr.model.blocks import SegmentHead

    torch.manual_seed(0)
    head = SegmentHead(tiny(displacement_basis=2), T_F)
    with torch.no_grad():
        head.loc.net[-1].bias.fill_(5.0)
    h = torch.randn(7, 3, head.loc.net[0].in_features)
    ref, _ = head(h)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        delta, _ = head(h)
    assert delta.dtype == torch.float32
    assert float((delta - ref).abs().max()) < 1e-4


def test_displacement_basis_must_not_be_negative():
    with pytest.raises(ValueError, match="displacement_basis"):
        tiny(displacement_basis=-1)
