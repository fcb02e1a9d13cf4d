"""Properties of the model's embeddings: relative features, Fourier and pair embeddings, angle
features, initialisation (attention and softmax: `test_layers`)."""

from __future__ import annotations

import math

import pytest
import torch

from imr.model.layers import FourierEmbedding, embed_pairs, relative_features
from model_helpers import attention_layer

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_relative_features_by_hand_and_invariance():
    f = relative_features(torch.tensor([1.0, 1.0]), torch.tensor(math.pi / 2),
                          torch.tensor([0.0, 1.0]), torch.tensor(0.0))
    # j is 1 m to the left of i (which faces +y): azimuth +pi/2; j's heading is -pi/2 from i's
    torch.testing.assert_close(f, torch.tensor([1.0, math.pi / 2, -math.pi / 2]))
    same = relative_features(torch.tensor([3.0, 4.0]), torch.tensor(0.7),
                             torch.tensor([3.0, 4.0]), torch.tensor(0.7))
    assert same.tolist() == [0.0, 0.0, 0.0]  # coincident points: azimuth exactly 0
    g = torch.Generator().manual_seed(5)
    pi, pj = torch.randn(10, 2, generator=g, dtype=torch.float64), torch.randn(
        10, 2, generator=g, dtype=torch.float64)
    hi, hj = torch.randn(10, generator=g, dtype=torch.float64), torch.randn(
        10, generator=g, dtype=torch.float64)
    th, c, s = 0.9, math.cos(0.9), math.sin(0.9)
    rot = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    shift = torch.tensor([5.0, -3.0], dtype=torch.float64)
    f1 = relative_features(pi, hi, pj, hj)
    f2 = relative_features(pi @ rot.T + shift, hi + th, pj @ rot.T + shift, hj + th)
    d = (f1 - f2).abs()
    d[:, 1:] = torch.minimum(d[:, 1:], 2 * math.pi - d[:, 1:])  # angles compare mod 2 pi
    assert d.max() < 1e-9


def test_pair_embedding_of_the_valid_pairs_equals_the_embedding_of_every_slot():
    torch.manual_seed(0)
    emb = FourierEmbedding(3, 8, 4).eval()
    g = torch.Generator().manual_seed(6)
    feats = torch.randn(2, 5, 4, 3, generator=g)
    valid = torch.rand(2, 5, 4, generator=g) > 0.5
    cats = torch.randn(2, 5, 4, 8, generator=g)
    every = emb(feats, cats)  # [2, 5, 4, 8]: all slots, padded ones too
    pairs = embed_pairs(emb, feats, valid, cats)
    assert pairs.values.shape == (int(valid.sum()), 8)
    torch.testing.assert_close(pairs.dense()[valid], every[valid])
    assert torch.all(pairs.dense()[~valid] == 0)
    layer = attention_layer()
    k_r, v_r = layer.kv_relation(pairs)
    r = layer.norm_r(every)
    torch.testing.assert_close(k_r[valid], layer.to_k_r(r)[valid])
    torch.testing.assert_close(v_r[valid], layer.to_v_r(r)[valid])
    assert torch.all(k_r[~valid] == 0) and torch.all(v_r[~valid] == 0)
    keep = torch.tensor([True, False])  # select_rows keeps the pairs of the rows kept
    sub = pairs.select_rows(keep)
    torch.testing.assert_close(sub.dense(), pairs.dense()[keep])
    only_cats = FourierEmbedding(0, 8, 4)
    assert only_cats(None, cats).shape == cats.shape and only_cats.freqs is None


def test_fourier_frequencies_start_small_and_nearby_inputs_embed_nearby():
    """N(0, 0.02) cycles per unit (QCNet's): 1 m apart at 100 m is a small change of the
    embedding; with N(0, 1) it was as different as two unrelated inputs."""
    from imr.model.layers import FREQ_INIT_STD, init_weights

    torch.manual_seed(0)
    emb = FourierEmbedding(1, 32, 64)
    emb.apply(init_weights)
    assert 0.8 * FREQ_INIT_STD < float(emb.freqs.detach().std()) < 1.2 * FREQ_INIT_STD
    x = torch.tensor([[100.0], [101.0], [-37.0]])
    e = emb(x)
    near, far = (e[0] - e[1]).norm(), (e[0] - e[2]).norm()
    assert near < 0.2 * far, (float(near), float(far))


def test_lstm_init_orthogonal_recurrence_and_forget_bias_one():
    from imr.model.layers import init_weights

    lstm = torch.nn.LSTM(8, 6, batch_first=True)
    lstm.apply(init_weights)
    h = 6
    for g in range(4):
        w = lstm.weight_hh_l0[g * h:(g + 1) * h]
        torch.testing.assert_close(w @ w.T, torch.eye(h), atol=1e-5, rtol=0)
    expected = torch.zeros(4 * h)
    expected[h:2 * h] = 1.0
    torch.testing.assert_close(lstm.bias_ih_l0.detach(), expected)
    torch.testing.assert_close(lstm.bias_hh_l0.detach(), torch.zeros(4 * h))
    bound = math.sqrt(6.0 / (8 + h))  # Xavier-uniform per gate block
    assert float(lstm.weight_ih_l0.detach().abs().max()) <= bound


def test_fourier_embedding_equals_its_plain_form():
    """The split, in-place first layer = each feature's MLP on [cos 2pi f x, sin 2pi f x, x], or
    for an angle feature on the same of its unit vector (half of f on cos x, half on sin x;
    raw terms cos x, sin x), values and gradients, float64."""
    import math

    torch.manual_seed(3)
    emb = FourierEmbedding(3, 8, 4, angles=(1,)).double()
    with torch.no_grad():
        for p in emb.parameters():
            p.add_(0.1 * torch.randn_like(p))  # non-zero biases
    x = torch.randn(11, 3, dtype=torch.float64) * 20
    cats = torch.randn(11, 8, dtype=torch.float64)

    def plain():
        out = cats
        for c, mlp in enumerate(emb.mlps):
            if c == 1:
                u = torch.cat([x[:, c:c + 1].cos(), x[:, c:c + 1].sin()], dim=-1)
                ph = torch.cat([u[:, :1] * emb.freqs[c, :2], u[:, 1:] * emb.freqs[c, 2:]], dim=-1) * (2 * math.pi)
                out = out + mlp(torch.cat([ph.cos(), ph.sin(), u], dim=-1))
            else:
                ph = x[:, c:c + 1] * emb.freqs[c] * (2 * math.pi)
                out = out + mlp(torch.cat([ph.cos(), ph.sin(), x[:, c:c + 1]], dim=-1))
        return emb.to_out(out)

    ref, out = plain(), emb(x, cats)
    torch.testing.assert_close(out, ref)
    params = list(emb.parameters())
    for a, b in zip(torch.autograd.grad(ref.square().sum(), params),
                    torch.autograd.grad(out.square().sum(), params)):
        torch.testing.assert_close(a, b)


def test_angle_features_are_continuous_across_pi():
    """An angle feature embeds -pi and +pi (and -pi + e, pi - e) alike, and is 2 pi periodic;
    the same feature embedded linearly (QCNet's form) jumps there."""
    import math

    torch.manual_seed(0)
    periodic = FourierEmbedding(2, 16, 8, angles=(1,)).double()
    linear = FourierEmbedding(2, 16, 8).double()
    with torch.no_grad():
        for e in (periodic, linear):
            e.freqs.normal_(0.0, 0.3)  # a trained-like spread of frequencies
    eps = 1e-9
    x = torch.tensor([[3.0, -math.pi], [3.0, math.pi], [3.0, -math.pi + eps], [3.0, math.pi - eps],
                      [3.0, 0.4], [3.0, 0.4 + 2 * math.pi]], dtype=torch.float64)
    e = periodic(x)
    torch.testing.assert_close(e[0], e[1])
    torch.testing.assert_close(e[2], e[3], atol=1e-7, rtol=0)
    torch.testing.assert_close(e[4], e[5])
    j = linear(x)
    assert (j[0] - j[1]).abs().max() > 1e-2
    with pytest.raises(ValueError, match="angles"):
        FourierEmbedding(2, 16, 8, angles=(2,))
    with pytest.raises(ValueError, match="num_freq_bands >= 2"):
        FourierEmbedding(2, 16, 1, angles=(1,))

