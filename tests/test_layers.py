"""Properties of the model's building blocks: masked softmax and attention (embeddings:
`test_embeddings`; neighbour sets: `test_neighbors`)."""

from __future__ import annotations

import pytest
import torch

from imr.model.attention import self_attention
from imr.model.layers import FourierEmbedding, embed_pairs, gather_senders
from imr.model.ops import masked_softmax
from imr.model.senders import scene_rows
from model_helpers import attention_layer

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_masked_softmax_matches_softmax_on_valid_and_zero_rows_are_finite():
    g = torch.Generator().manual_seed(0)
    sim = torch.randn(3, 5, generator=g, requires_grad=True)
    valid = torch.tensor([[1, 1, 0, 1, 0], [0, 0, 0, 0, 0], [1, 1, 1, 1, 1]], dtype=torch.bool)
    out = masked_softmax(sim, valid)
    ref0 = torch.softmax(sim[0, [0, 1, 3]], -1)
    torch.testing.assert_close(out[0, [0, 1, 3]], ref0)
    assert torch.all(out[0, [2, 4]] == 0)
    assert torch.all(out[1] == 0)  # a row with no neighbours: zeros, not NaN
    torch.testing.assert_close(out[2], torch.softmax(sim[2], -1))
    out.sum().backward()
    assert torch.isfinite(sim.grad).all()


def test_attention_ignores_masked_senders_and_handles_empty_rows():
    layer = attention_layer()
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 3, 8, generator=g)
    k = torch.randn(2, 3, 4, 8, generator=g)
    v = torch.randn(2, 3, 4, 8, generator=g)
    valid = torch.rand(2, 3, 4, generator=g) > 0.4
    valid[0, 1] = False  # no neighbours at all
    out = layer(x, k, v, valid)
    k2, v2 = k.clone(), v.clone()
    k2[~valid] = 1e4 * torch.randn(int((~valid).sum()), 8, generator=g)
    v2[~valid] = -1e4
    out2 = layer(x, k2, v2, valid)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, out2)
    # the empty row equals what a row with only masked senders of any value gives
    k3 = torch.zeros_like(k)
    torch.testing.assert_close(layer(x, k3, k3, valid)[0, 1], out[0, 1])


def test_attention_broadcasts_keys_over_a_size_one_axis():
    layer = attention_layer()
    g = torch.Generator().manual_seed(2)
    x = torch.randn(2, 5, 3, 8, generator=g)  # [B, A, K, D]
    k = torch.randn(2, 5, 1, 4, 8, generator=g)  # shared over K
    v = torch.randn(2, 5, 1, 4, 8, generator=g)
    valid = torch.rand(2, 5, 1, 4, generator=g) > 0.3
    out = layer(x, k, v, valid)
    ref = layer(x, k.expand(2, 5, 3, 4, 8), v.expand(2, 5, 3, 4, 8), valid.expand(2, 5, 3, 4))
    torch.testing.assert_close(out, ref)


def test_shared_attention_equals_per_receiver_attention():
    layer = attention_layer()
    g = torch.Generator().manual_seed(7)
    x = torch.randn(4, 3, 8, generator=g)  # [M, G, D]: G receivers share the senders
    k, v = torch.randn(4, 6, 8, generator=g), torch.randn(4, 6, 8, generator=g)
    valid = torch.rand(4, 6, generator=g) > 0.3
    valid[2] = False
    ref = layer(x, k.unsqueeze(1).expand(4, 3, 6, 8), v.unsqueeze(1).expand(4, 3, 6, 8),
                valid.unsqueeze(1).expand(4, 3, 6))
    torch.testing.assert_close(layer.forward_shared(x, k, v, valid), ref)


def test_attention_is_permutation_invariant_over_senders():
    layer = attention_layer()
    g = torch.Generator().manual_seed(3)
    x, k, v = torch.randn(4, 8, generator=g), torch.randn(4, 6, 8, generator=g), torch.randn(
        4, 6, 8, generator=g)
    valid = torch.rand(4, 6, generator=g) > 0.3
    perm = torch.randperm(6, generator=g)
    torch.testing.assert_close(layer(x, k, v, valid),
                               layer(x, k[:, perm], v[:, perm], valid[:, perm]))


def test_gather_senders():
    x = torch.arange(12.0).view(1, 4, 3)
    idx = torch.tensor([[[3, 0], [1, 1]]])
    out = gather_senders(x, idx)
    assert out.shape == (1, 2, 2, 3)
    assert out[0, 0, 0].tolist() == [9.0, 10.0, 11.0] and out[0, 1, 1].tolist() == [3.0, 4.0, 5.0]


@pytest.mark.parametrize("overhead", [0, 10**9, None], ids=["tile-per-scene", "one-tile", "default"])
def test_scene_attention_equals_attention_on_gathered_keys(overhead):
    """`forward_scene` (rows scored per tile of scenes on dense tables) = `forward` on keys
    gathered per row plus the K-shared part: values and parameter gradients (float64, so
    rounding does not hide a wrong term), a scene without rows, a row without senders, and
    however the scenes are cut into tiles."""
    layer = attention_layer().double()
    g = torch.Generator().manual_seed(8)
    scene = torch.tensor([0, 0, 0, 2, 2, 2, 2, 3])  # scene 1 has no rows; rows sorted by scene
    m, kk, e = scene.shape[0], 3, 3
    first = torch.tensor([0, 3, 3, 7])
    senders = first[scene, None] + torch.randint(0, 3, (m, e), generator=g)  # same scene
    senders[3:7] = 3 + torch.randint(0, 4, (4, e), generator=g)
    senders[7] = 7
    valid = torch.rand(m, e, generator=g) > 0.3
    valid[1] = False
    kw = {} if overhead is None else {"overhead": overhead}
    rows = scene_rows(scene, 4, senders, cells=kk * 2, **kw)
    widths = [(t.num_scenes, t.width) for t in rows.tiles]
    if overhead == 0:
        assert widths == [(1, 3), (1, 4), (1, 1)]  # scene 1's empty tile is dropped
    elif overhead == 10**9:
        assert widths == [(4, 4)]
    x = torch.randn(m, kk, 8, generator=g, dtype=torch.float64, requires_grad=True)  # [M, K, D]
    ks, vs = (torch.randn(m, e, 8, generator=g, dtype=torch.float64) for _ in range(2))
    k, v = layer.kv_senders(x)  # [M, K, H*d]
    k_each, v_each = k[senders].transpose(1, 2), v[senders].transpose(1, 2)  # [M, K, E, H*d]
    ref = layer(x, k_each + ks.unsqueeze(1), v_each + vs.unsqueeze(1), valid.unsqueeze(1))
    out = layer.forward_scene(x, rows, layer.split_heads(ks), layer.split_heads(vs), valid)
    torch.testing.assert_close(out, ref)
    params = [x, *layer.parameters()]
    grads = [torch.autograd.grad(o.square().sum(), params, allow_unused=True) for o in (ref, out)]
    for a, b in zip(*grads):
        if a is not None or b is not None:
            torch.testing.assert_close(a, b)


def test_tile_scenes_cuts_where_the_tables_shrink_more_than_a_tile_costs():
    """Hand-computed: one crowded scene among small ones gets its own tile once a tile costs
    less than the padding it saves; scenes without rows cost nothing."""
    from imr.model.senders import tile_scenes

    counts = [2, 2, 10, 2, 2]
    # one tile: 5 * 100 = 500 cells + 1 overhead; [2,2] [10] [2,2]: 8 + 100 + 8 + 3 overheads
    assert tile_scenes(counts, cells=1, overhead=1) == [(0, 2), (2, 3), (3, 5)]
    assert tile_scenes(counts, cells=1, overhead=1000) == [(0, 5)]  # 500 + 1000 < 116 + 3000
    assert tile_scenes([3, 0, 0, 3], cells=1, overhead=100) == [(0, 4)]  # 4 * 9 + 100 < 2 * (9 + 100)
    assert tile_scenes([3, 0, 0, 3], cells=1, overhead=10)[::3] == [(0, 1), (3, 4)]  # 38 < 46
    tiles = tile_scenes([0, 0, 3], cells=1, overhead=100)  # the empty scenes cost nothing apart
    assert tiles[-1] == (2, 3) and [t[0] for t in tiles[1:]] == [t[1] for t in tiles[:-1]] and tiles[0][0] == 0
    assert tile_scenes([], cells=1) == []


def test_dense_self_attention_equals_masked_path_with_all_valid():

    layer = attention_layer(has_relation=False)
    x = torch.randn(3, 7, 8, generator=torch.Generator().manual_seed(9))
    k, v = layer.kv_senders(x)
    ref = layer.forward_shared(x, k, v, torch.ones(3, 7, dtype=torch.bool))
    torch.testing.assert_close(self_attention(layer, x), ref)


def test_dense_self_attention_paths_agree_in_values_and_gradients():
    """Dense (no mask) attention takes the fused kernel without dropout and the explicit
    softmax path with dropout on CPU: the same numbers either way. A drop probability below 2^-16 keeps every entry (`keep_mask`) but
    takes the explicit path, so the two training paths are compared exactly."""
    fused = attention_layer(has_relation=False).double().train()
    explicit = attention_layer(has_relation=False).double().train()
    explicit.attn_drop.p = explicit.out_drop.p = 1e-9
    x = torch.randn(4, 6, 8, generator=torch.Generator().manual_seed(3), dtype=torch.float64,
                    requires_grad=True)  # rows of 6 < one vector
    outs = [self_attention(layer, x) for layer in (fused, explicit)]
    torch.testing.assert_close(outs[0], outs[1])
    grads = [torch.autograd.grad(o.square().sum(), [x, *layer.parameters()])
             for o, layer in zip(outs, (fused, explicit))]
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b)
    with torch.no_grad():
        torch.testing.assert_close(self_attention(fused.eval(), x), outs[0])


def test_relation_space_attention_equals_attention_on_projected_relations():
    layer = attention_layer()
    g = torch.Generator().manual_seed(11)
    with torch.no_grad():  # non-zero biases, so the value-bias term is exercised
        for p in layer.parameters():
            p.copy_(0.3 * torch.randn(p.shape, generator=g))
    x = torch.randn(2, 5, 8, generator=g)  # [B, Q, D]
    k, v = torch.randn(2, 5, 6, 8, generator=g), torch.randn(2, 5, 6, 8, generator=g)
    valid = torch.rand(2, 5, 6, generator=g) > 0.4
    valid[1, 2] = False  # a receiver without senders
    emb = FourierEmbedding(3, 8, 4)
    pairs = embed_pairs(emb, torch.randn(2, 5, 6, 3, generator=g), valid)
    k_r, v_r = layer.kv_relation(pairs)
    ref = layer(x, k + k_r, v + v_r, valid)
    out = layer.forward_relation(x, k, v, pairs, valid)
    torch.testing.assert_close(out, ref)
    assert torch.isfinite(out).all()
    grads = [torch.autograd.grad(o.square().sum(), list(layer.parameters()), allow_unused=True)
             for o in (ref, out)]
    for a, b in zip(*grads):
        if a is not None or b is not None:
            torch.testing.assert_close(a, b)


def test_grouped_senders_equal_gathered_senders():
    from imr.model.senders import GroupedSenders

    layer = attention_layer()
    g = torch.Generator().manual_seed(12)
    with torch.no_grad():
        for p in layer.parameters():
            p.copy_(0.3 * torch.randn(p.shape, generator=g))
    counts = [3, 0, 4]  # receivers per group (sorted by group); group 1 has none
    q_n, s_n, e_n = sum(counts), 5, 4
    x = torch.randn(q_n, 8, generator=g)
    src = torch.randn(len(counts), s_n, 8, generator=g, requires_grad=True)  # [G, S, D]
    idx = torch.randint(0, s_n, (q_n, e_n), generator=g)  # sender rows within each group
    valid = torch.rand(q_n, e_n, generator=g) > 0.3
    valid[2] = False
    pairs = embed_pairs(FourierEmbedding(3, 8, 4), torch.randn(q_n, e_n, 3, generator=g), valid)
    group = torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts))  # [Q]
    k, v = layer.kv_senders(src)  # [G, S, H*d]
    ref = layer.forward_relation(x, k[group.unsqueeze(-1), idx], v[group.unsqueeze(-1), idx], pairs, valid)
    out = layer.forward_relation(x, GroupedSenders(k, v, counts, idx), None, pairs, valid)
    torch.testing.assert_close(out, ref)
    ga, = torch.autograd.grad(ref.square().sum(), src, retain_graph=True)
    gb, = torch.autograd.grad(out.square().sum(), src)
    torch.testing.assert_close(ga, gb)


def test_segment_softmax_equals_masked_softmax_on_the_padded_layout():
    from imr.model.ops import segment_softmax

    g = torch.Generator().manual_seed(21)
    sim = torch.randn(4, 6, 3, generator=g, dtype=torch.float64) * 30  # [Q, V, H], large logits
    valid = torch.rand(4, 6, generator=g) > 0.4
    valid[2] = False  # a receiver without senders
    sim.requires_grad_(True)
    ref = masked_softmax(sim, valid.unsqueeze(-1), dim=1)  # [Q, V, H]
    nz = valid.nonzero()
    out = segment_softmax(sim[valid], nz[:, 0], 4)  # [N, H]
    torch.testing.assert_close(out, ref[valid])
    sums = torch.zeros(4, 3, dtype=out.dtype).index_add(0, nz[:, 0], out)
    torch.testing.assert_close(sums[valid.any(1)], torch.ones_like(sums[valid.any(1)]))
    w = torch.randn(out.shape, generator=g, dtype=out.dtype)
    g_ref, = torch.autograd.grad((ref[valid] * w).sum(), sim)
    g_out, = torch.autograd.grad((out * w).sum(), sim)
    torch.testing.assert_close(g_out, g_ref)


def test_segment_attention_equals_relation_attention_on_padded_senders():
    """Points -> polygon on the flat list of valid points = the padded [Q, V] form."""
    layer = attention_layer().double()
    g = torch.Generator().manual_seed(22)
    with torch.no_grad():
        for p in layer.parameters():
            p.copy_(0.3 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    x = torch.randn(5, 8, generator=g, dtype=torch.float64)  # [Q, D]
    x_src = torch.randn(5, 7, 8, generator=g, dtype=torch.float64)  # [Q, V, D]
    valid = torch.rand(5, 7, generator=g) > 0.5
    valid[3] = False
    emb = FourierEmbedding(3, 8, 4).double()
    pairs = embed_pairs(emb, torch.randn(5, 7, 3, generator=g, dtype=torch.float64), valid)
    k, v = layer.kv_senders(x_src)
    ref = layer.forward_relation(x, k, v, pairs, valid)
    ks, vs = layer.kv_senders(x_src[valid])
    out = layer.forward_segments(x, ks, vs, pairs.values, valid.nonzero()[:, 0])
    torch.testing.assert_close(out, ref)
    params = list(layer.parameters())
    g_ref = torch.autograd.grad(ref.square().sum(), params, allow_unused=True)
    g_out = torch.autograd.grad(out.square().sum(), params, allow_unused=True)
    for a, b in zip(g_ref, g_out):
        if a is not None or b is not None:
            torch.testing.assert_close(a, b)

