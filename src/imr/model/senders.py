"""How an attention layer's senders are laid out when they are not gathered per receiver.

- `GroupedSenders`: senders held per group (the polygons of each scene); receivers sorted by
  group pick theirs by index (the encoder's polygon -> agent-step attention).
- `SceneRows`: the decoder's query rows in a dense per-scene table, for attention among the
  rows of one scene (agent -> agent within each world, `RelationAttention.forward_scene`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from imr.model.ops import take_rows


@dataclass
class GroupedSenders:
    """Sender keys/values held per group instead of gathered per receiver.

    ``k, v [G, S, H*d]``: the S senders of each of G groups (e.g. the polygons of each
    scene); the receivers are sorted by group, ``counts[g]`` of them in group g, and receiver
    q picks senders ``idx [Q, E]`` (rows within its group's S). `RelationAttention.
    forward_relation` then scores every receiver against its group's S senders with one
    matmul per group and gathers the E it uses, instead of gathering ``[Q, E, H*d]`` keys and
    values (E / S x fewer bytes through memory when S ~ E, as for polygons near an agent).
    """

    k: torch.Tensor
    v: torch.Tensor
    counts: list[int]
    idx: torch.Tensor

    def scores(self, q: torch.Tensor) -> torch.Tensor:
        """``q [Q, H, d] -> [Q, H, E]``: q . k of each receiver's E senders."""
        h, d = q.shape[-2:]
        per = [torch.einsum("qhd,shd->qhs", qg, self.k[g].unflatten(-1, (h, d)))
               for g, qg in enumerate(q.split(self.counts))]  # [Q_g, H, S] each
        s = torch.cat(per) if per else q.new_zeros(0, h, self.k.shape[1])
        return s.gather(-1, self.idx.unsqueeze(1).expand(-1, h, -1))

    def messages(self, attn: torch.Tensor, h: int, d: int) -> torch.Tensor:
        """``attn [Q, H, E] -> [Q, H, d]``: sum_e attn_e v_e over each receiver's senders."""
        a = attn.new_zeros(*attn.shape[:2], self.k.shape[1]).scatter_add(
            -1, self.idx.unsqueeze(1).expand_as(attn), attn)  # [Q, H, S]
        per = [torch.einsum("qhs,shd->qhd", ag, self.v[g].unflatten(-1, (h, d)))
               for g, ag in enumerate(a.split(self.counts))]
        return torch.cat(per) if per else attn.new_zeros(0, h, d)


@dataclass
class SceneRows:
    """M rows (agents) of B scenes in a dense ``[B, W]`` table, W = the most rows of a scene.

    ``index [M]``: each row's slot in the flattened ``[B * W]`` table; ``slot [M, E]``: the
    E senders of each row as positions ``0..W-1`` within its scene. Made by `scene_rows`.
    """

    index: torch.Tensor
    num_scenes: int
    width: int
    slot: torch.Tensor

    def to_dense(self, x: torch.Tensor) -> torch.Tensor:
        """``[M, *C] -> [B, W, *C]``, zeros at slots without a row."""
        out = x.new_zeros(self.num_scenes * self.width, *x.shape[1:])
        out.index_copy_(0, self.index, x)  # in place on fresh zeros: no clone
        return out.view(self.num_scenes, self.width, *x.shape[1:])

    def from_dense(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, W, *C] -> [M, *C]``, the inverse of `to_dense` on the rows."""
        return take_rows(x.reshape(self.num_scenes * self.width, *x.shape[2:]), self.index)


def scene_rows(scene: torch.Tensor, num_scenes: int, senders: torch.Tensor) -> SceneRows:
    """`SceneRows` of rows whose scenes ``scene [M]`` are non-decreasing, with ``senders
    [M, E]`` (row indices of the same scene; entries of invalid slots may be any row).
    W = the most rows of any scene (one host sync)."""
    m = scene.shape[0]
    rank = torch.arange(m, device=scene.device)
    counts = torch.bincount(scene, minlength=num_scenes)  # [B]
    w = max(int(counts.max()) if m else 0, 1)
    pos = rank - (torch.cumsum(counts, 0) - counts)[scene]  # [M] position within its scene
    return SceneRows(index=scene * w + pos, num_scenes=num_scenes, width=w, slot=pos[senders])
