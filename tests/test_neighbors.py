"""Neighbour sets of the model (`imr.model.neighbors`): radius sets against brute force, empty
and short sets, temporal sets, their statistics, trimmed sets."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from imr.model.neighbors import count_in_radius, neighbor_set_stats, radius_neighbors, temporal_neighbors

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _brute_neighbors(rp, rv, sp, sv, radius, e, exclude_self):
    out = []
    for q in range(rp.shape[0]):
        d = np.linalg.norm(sp - rp[q], axis=-1)
        ok = sv & rv[q] & (d <= radius)
        if exclude_self:
            ok[q] = False
        cand = np.nonzero(ok)[0]
        out.append(list(cand[np.argsort(d[cand], kind="stable")][:e]))
    return out


@pytest.mark.parametrize("exclude_self", [False, True])
@pytest.mark.parametrize("e", [3, 12])
def test_radius_neighbors_matches_brute_force(exclude_self, e):
    g = torch.Generator().manual_seed(4)
    pos = torch.rand(2, 9, 2, generator=g, dtype=torch.float64) * 20
    valid = torch.rand(2, 9, generator=g) > 0.2
    idx, ok = radius_neighbors(pos, valid, pos, valid, 8.0, e, exclude_self=exclude_self)
    assert idx.shape == (2, 9, e) and ok.shape == (2, 9, e)
    counts = count_in_radius(pos, valid, pos, valid, 8.0, exclude_self=exclude_self)
    for b in range(2):
        ref = _brute_neighbors(pos[b].numpy(), valid[b].numpy(), pos[b].numpy(),
                               valid[b].numpy(), 8.0, e, exclude_self)
        for q in range(9):
            got = idx[b, q][ok[b, q]].tolist()
            assert got == ref[q]
            assert ok[b, q].sum() == min(int(counts[b, q]), e)
            assert not ok[b, q, len(got):].any()  # valid slots come first


def test_radius_neighbors_with_no_senders_and_fewer_than_e():
    recv = torch.zeros(1, 3, 2)
    rv = torch.ones(1, 3, dtype=torch.bool)
    idx, ok = radius_neighbors(recv, rv, torch.zeros(1, 0, 2), torch.zeros(1, 0, dtype=torch.bool),
                               10.0, 4)
    assert idx.shape == (1, 3, 4) and not ok.any()
    send = torch.tensor([[[1.0, 0.0], [50.0, 0.0]]])
    idx, ok = radius_neighbors(recv, rv, send, torch.ones(1, 2, dtype=torch.bool), 10.0, 4)
    assert ok.sum(-1).tolist() == [[1, 1, 1]] and idx[..., 0].tolist() == [[0, 0, 0]]


def test_temporal_neighbors_are_own_previous_steps():
    valid = torch.tensor([[True, True, False, True, True]])
    idx, ok = temporal_neighbors(valid, 2)
    assert idx.tolist() == [[0, 0], [0, 0], [1, 0], [2, 1], [3, 2]]
    assert ok.tolist() == [[[False, False], [True, False], [False, False], [False, True],
                            [True, False]]]


def test_neighbor_set_stats_counts_kept_dropped_padding():
    counts = torch.tensor([0, 2, 6])
    s = neighbor_set_stats(counts, torch.tensor([True, True, True]), 4)
    assert s["kept"] == pytest.approx(6 / 8) and s["dropped"] == pytest.approx(2 / 8)
    assert s["padding"] == pytest.approx((4 + 2 + 0) / 12) and s["max"] == 6


def test_trimmed_neighbor_sets_keep_every_valid_pair():
    g = torch.Generator().manual_seed(10)
    pos = torch.rand(2, 30, 2, generator=g) * 100
    valid = torch.rand(2, 30, generator=g) > 0.2
    idx, ok = radius_neighbors(pos, valid, pos, valid, 20.0, 25, exclude_self=True)
    tidx, tok = radius_neighbors(pos, valid, pos, valid, 20.0, 25, exclude_self=True, trim=True)
    e = tok.shape[-1]
    assert e == int(ok.sum(-1).max()) < 25
    assert not ok[..., e:].any()
    assert torch.equal(tidx[tok], idx[..., :e][ok[..., :e]])
