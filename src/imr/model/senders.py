"""How an attention layer's senders are laid out when they are not gathered per receiver.

- `GroupedSenders`: senders held per group (the polygons of each scene); receivers sorted by
  group pick theirs by index (the encoder's polygon -> agent-step attention).
- `SceneRows`: the decoder's query rows in a dense per-scene table, for attention among the
  rows of one scene (agent -> agent within each world, `RelationAttention.forward_scene`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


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


# Fixed cost of one more tile (its extra ops, forward and backward), in table cells (K * H
# worlds-times-heads entries of one W x W score slot): about what ~45 000 cells of the dense
# matmuls, fills and picks cost on one CPU thread (measured on a 16-window ETH/UCY batch,
# K = 20, H = 4: docs/benchmarks.md).
TILE_OVERHEAD_CELLS = 45_000


@dataclass
class SceneTile:
    """``num_scenes`` consecutive scenes whose rows ``r0 .. r1-1`` share one dense table of width ``width``."""

    r0: int
    r1: int
    num_scenes: int
    width: int
    index: torch.Tensor  # [r1 - r0] each row's slot in the tile's flattened [num_scenes * width] table
    slot: torch.Tensor  # [r1 - r0, E] its senders' positions 0..width-1 in its scene


@dataclass
class SceneRows:
    """M rows (agents) of B scenes in dense per-scene tables, for attention among the rows of a scene.

    The scenes are cut into consecutive tiles (`SceneTile`), each padded to its own widest scene:
    a batch with one crowded scene pays the crowd's W x W scores on that tile only (ETH/UCY:
    3 to 53 pedestrians per window). ``slot [M, E]``: the E senders of each row as positions
    within its scene. Made by `scene_rows`. Tables are world- and head-major, ``[K, H, S, W,
    C]``, so the matmuls read and write contiguous blocks and the rows are picked from them
    without copying a whole table.
    """

    slot: torch.Tensor
    tiles: list[SceneTile]

    @staticmethod
    def _dense(t: SceneTile, x: torch.Tensor) -> torch.Tensor:
        """``x [K, H, M, C]`` -> the tile's rows in ``[K, H, S, W, C]``, zeros at slots without a row."""
        kk, h, _, c = x.shape
        out = x.new_zeros(kk, h, t.num_scenes * t.width, c)
        out.index_copy_(2, t.index, x[:, :, t.r0:t.r1])  # in place on fresh zeros: no clone
        return out.view(kk, h, t.num_scenes, t.width, c)

    def scores(self, q: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """``q, k [M, K, H, d] -> [M, K, H, E]``: q of each row . k of each of its E senders (same world and head)."""
        qh, kh = q.permute(1, 2, 0, 3), k.permute(1, 2, 0, 3)  # [K, H, M, d] views
        per = []
        for t in self.tiles:
            s = torch.matmul(self._dense(t, qh), self._dense(t, kh).transpose(-1, -2))  # [K, H, S, W, W]
            s = s.flatten(2, 3).index_select(2, t.index)  # [K, H, M_t, W]: the tile's rows only
            per.append(s.gather(-1, t.slot.expand(*s.shape[:2], -1, -1)))  # [K, H, M_t, E]
        if not per:  # no rows (M = 0)
            return q.new_zeros(*q.shape[:3], self.slot.shape[-1])
        return torch.cat(per, 2).permute(2, 0, 1, 3)

    def messages(self, attn: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """``attn [M, K, H, E]``, ``v [M, K, H, d]`` -> ``[M, K, H, d]``: sum_e attn_e v of sender e."""
        ah, vh = attn.permute(1, 2, 0, 3), v.permute(1, 2, 0, 3)  # [K, H, M, E], [K, H, M, d]
        per = []
        for t in self.tiles:
            a = ah[:, :, t.r0:t.r1]  # [K, H, M_t, E]
            # the weights in the tile's [S * W, W] receiver x sender table, summed where a sender repeats
            cell = (t.index[:, None] * t.width + t.slot).flatten().expand(*a.shape[:2], -1)
            table = a.new_zeros(*a.shape[:2], t.num_scenes * t.width * t.width)
            table = table.scatter_add(-1, cell, a.flatten(2)).view(*a.shape[:2], t.num_scenes, t.width, t.width)
            msg = torch.matmul(table, self._dense(t, vh))  # [K, H, S, W, d]
            per.append(msg.flatten(2, 3).index_select(2, t.index))  # [K, H, M_t, d]
        if not per:  # no rows (M = 0)
            return torch.zeros_like(v)
        return torch.cat(per, 2).permute(2, 0, 1, 3)


def tile_scenes(counts: list[int], cells: int, overhead: int = TILE_OVERHEAD_CELLS) -> list[tuple[int, int]]:
    """Cut scenes with ``counts`` rows into consecutive tiles ``[(s0, s1), ...]`` of least total
    ``cells * num_scenes * width**2 + overhead`` each (width = the tile's most rows; a dynamic
    programme over the B scenes, on the host). A run of scenes without rows costs nothing (no
    tile is made for it)."""
    b = len(counts)
    best = [0.0] + [float("inf")] * b  # best[j]: least cost of scenes 0..j-1
    cut = [0] * (b + 1)
    for j in range(1, b + 1):
        w = 0
        for i in range(j - 1, -1, -1):  # tile i..j-1
            w = max(w, counts[i])
            c = best[i] + (cells * (j - i) * w * w + overhead if w else 0)  # no rows: no tile
            if c < best[j]:
                best[j], cut[j] = c, i
    tiles, j = [], b
    while j > 0:
        tiles.append((cut[j], j))
        j = cut[j]
    return tiles[::-1]


def scene_rows(scene: torch.Tensor, num_scenes: int, senders: torch.Tensor, cells: int = 1,
               overhead: int = TILE_OVERHEAD_CELLS) -> SceneRows:
    """`SceneRows` of rows whose scenes ``scene [M]`` are non-decreasing, with ``senders
    [M, E]`` (row indices of the same scene; entries of invalid slots may be any row). ``cells``:
    the entries of one score slot (K worlds x H heads), which weighs a table against the
    ``overhead`` of one more tile (`tile_scenes`). One host sync (the rows per scene)."""
    m = scene.shape[0]
    counts_t = torch.bincount(scene, minlength=num_scenes)  # [B]
    start = torch.cumsum(counts_t, 0) - counts_t  # [B] first row of each scene
    pos = torch.arange(m, device=scene.device) - start[scene]  # [M] position within its scene
    slot = pos[senders]  # [M, E]
    counts = counts_t.tolist()
    first = start.tolist()
    tiles = []
    for s0, s1 in tile_scenes(counts, cells, overhead):
        r0, r1 = first[s0], first[s1 - 1] + counts[s1 - 1]
        if r1 == r0:
            continue  # no rows: nothing to attend
        w = max(counts[s0:s1])
        index = (scene[r0:r1] - s0) * w + pos[r0:r1]
        tiles.append(SceneTile(r0, r1, s1 - s0, w, index, slot[r0:r1]))
    return SceneRows(slot=slot, tiles=tiles)
