"""Selective recomputation (`ModelConfig.recompute_keep_inner`, `imr.model.layers.maybe_checkpoint`):
the gradients are bit-identical to plain checkpointing, and backward really replays less."""

from __future__ import annotations

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from batch_factory import random_batch
from model_helpers import T_F, T_H, dummy_loss, model, tiny

aten = torch.ops.aten


class _Matmuls(TorchDispatchMode):
    """Records the inner dimension of every ``addmm`` and counts LSTM forwards while active."""

    def __init__(self) -> None:
        super().__init__()
        self.addmm: list[int] = []
        self.rnn = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is aten.addmm.default:
            self.addmm.append(args[1].shape[-1])
        elif func is aten.mkldnn_rnn_layer.default:
            self.rnn += 1
        return func(*args, **(kwargs or {}))


def _step(what: str, keep: int, batch, record: bool = False):
    """Gradients of one training-mode step (dropout on: its masks must replay), and what
    backward dispatched (`_Matmuls`) when ``record``."""
    m = model(tiny(activation_checkpointing=what, recompute_keep_inner=keep, dropout=0.1,
                   time_span=2, decoder_history_span=3)).train()  # model() seeds: the same masks
    loss = dummy_loss(m(batch))
    seen = _Matmuls()
    if record:
        with seen:
            loss.backward()
    else:
        loss.backward()
    return {n: q.grad.clone() for n, q in m.named_parameters()}, seen


@pytest.mark.parametrize("what", ["except_decoder_blocks", "all"])
@pytest.mark.parametrize("keep", [1, 32, 10**6])  # every product; those of inner dim >= 2 x 16 (the FFN's
def test_selective_recomputation_gives_bit_identical_gradients(what, keep):  # second layer); the LSTM only
    batch = random_batch(t_h=T_H, t_f=T_F)
    plain, _ = _step(what, 0, batch)
    kept, _ = _step(what, keep, batch)
    assert plain.keys() == kept.keys()
    for name in plain:
        assert torch.equal(plain[name], kept[name]), name


def test_selective_recomputation_replays_only_what_it_does_not_keep():
    """With everything recomputed (``all``), plain checkpointing replays the forward's products
    and LSTM in backward; keeping those of inner dim >= k replays only the narrower ones; keeping
    every product and the LSTM replays none of them. Without checkpointing none are replayed."""
    batch = random_batch(t_h=T_H, t_f=T_F)
    _, none = _step("none", 0, batch, record=True)
    _, plain = _step("all", 0, batch, record=True)
    _, wide = _step("all", 32, batch, record=True)
    _, every = _step("all", 1, batch, record=True)
    assert none.addmm == [] and none.rnn == 0  # backward's own products are mm, not addmm
    assert len(plain.addmm) > 0 and 32 in plain.addmm
    assert all(k < 32 for k in wide.addmm) and 0 < len(wide.addmm) < len(plain.addmm)
    assert every.addmm == [] and every.rnn == 0
    assert plain.rnn > 0 and wide.rnn == 0  # the LSTM is kept at any keep_inner


def test_negative_keep_inner_is_refused():
    with pytest.raises(ValueError, match="recompute_keep_inner"):
        tiny(recompute_keep_inner=-1)


def test_under_autocast_regions_are_recomputed_in_full():
    """Autocast's cast cache makes a region's forward and its recompute dispatch different casts,
    which selective checkpointing cannot replay: under autocast the setting is ignored, and the
    step runs (bf16 on CPU) with the gradients of plain checkpointing."""
    batch = random_batch(t_h=T_H, t_f=T_F)
    grads = []
    for keep in (0, 1):
        m = model(tiny(activation_checkpointing="all", recompute_keep_inner=keep, dropout=0.1)).train()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            loss = dummy_loss(m(batch))
        loss.float().backward()
        grads.append({n: q.grad.clone() for n, q in m.named_parameters() if q.grad is not None})
    assert grads[0].keys() == grads[1].keys()
    assert all(torch.equal(grads[0][n], grads[1][n]) for n in grads[0])
