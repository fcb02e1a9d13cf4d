"""Fixed-size neighbour sets in pure torch (no torch-cluster / torch-scatter).

For each receiver keep the ``E`` nearest valid senders inside a radius, nearest first:
``idx [..., Q, E]`` (int64, 0 where padded) and ``valid [..., Q, E]``. Shapes are static:
``E`` is fixed whatever the scene holds. `count_in_radius` reports how many senders each
receiver really has, to choose ``E`` (kept vs dropped vs padding) on real data.
"""

from __future__ import annotations

import torch


def pairwise_in_radius(recv_pos: torch.Tensor, recv_valid: torch.Tensor,
                       send_pos: torch.Tensor, send_valid: torch.Tensor, radius: float,
                       exclude_self: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Distances ``[..., Q, S]`` and the mask of valid pairs within ``radius``.

    ``recv_pos [..., Q, 2]``, ``recv_valid [..., Q]``, ``send_pos [..., S, 2]``,
    ``send_valid [..., S]``. ``exclude_self`` drops the pair q == s (needs Q == S).
    """
    if recv_pos.shape[-2] == 0 or send_pos.shape[-2] == 0:
        lead = torch.broadcast_shapes(recv_valid.shape[:-1], send_valid.shape[:-1])
        shape = (*lead, recv_pos.shape[-2], send_pos.shape[-2])
        return (recv_pos.new_zeros(shape),
                torch.zeros(shape, dtype=torch.bool, device=recv_pos.device))
    dist = torch.cdist(recv_pos, send_pos, compute_mode="donot_use_mm_for_euclid_dist")
    ok = recv_valid.unsqueeze(-1) & send_valid.unsqueeze(-2) & (dist <= radius)
    if exclude_self:
        q, s = ok.shape[-2], ok.shape[-1]
        if q != s:
            raise ValueError(f"pairwise_in_radius: exclude_self needs Q == S, got {q} and {s}")
        ok = ok & ~torch.eye(q, dtype=torch.bool, device=ok.device)
    return dist, ok


def radius_neighbors(recv_pos: torch.Tensor, recv_valid: torch.Tensor,
                     send_pos: torch.Tensor, send_valid: torch.Tensor, radius: float,
                     num_neighbors: int, exclude_self: bool = False, trim: bool = False
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``E = num_neighbors`` nearest valid senders within ``radius`` of each receiver.

    ``recv_pos [..., Q, 2]``, ``recv_valid [..., Q]``, ``send_pos [..., S, 2]``,
    ``send_valid [..., S]`` -> ``idx [..., Q, E]`` (indices into S, nearest first; 0 where
    padded) and ``valid [..., Q, E]``. Works for ``S = 0`` and ``S < E`` (padding).
    ``trim``: drop trailing slots that no receiver uses (``E`` becomes the largest count,
    at least 1; a data-dependent shape, nothing valid is lost since valid slots come first).
    """
    idx, valid = _radius_neighbors(recv_pos, recv_valid, send_pos, send_valid, radius,
                                   num_neighbors, exclude_self)
    if trim:
        e = max(int(valid.sum(-1).max()) if valid.numel() else 0, 1)
        idx, valid = idx[..., :e], valid[..., :e]
    return idx, valid


def _radius_neighbors(recv_pos, recv_valid, send_pos, send_valid, radius, num_neighbors,
                      exclude_self):
    dist, ok = pairwise_in_radius(recv_pos, recv_valid, send_pos, send_valid, radius,
                                  exclude_self)
    lead = ok.shape[:-1]
    s = ok.shape[-1]
    e = num_neighbors
    if s == 0:
        z = torch.zeros(*lead, e, dtype=torch.long, device=ok.device)
        return z, torch.zeros(*lead, e, dtype=torch.bool, device=ok.device)
    key = dist.masked_fill(~ok, float("inf"))
    k = min(e, s)
    d_top, idx = torch.topk(key, k, dim=-1, largest=False, sorted=True)
    valid = torch.isfinite(d_top)
    idx = idx.masked_fill(~valid, 0)
    if k < e:
        pad = torch.zeros(*lead, e - k, dtype=torch.long, device=ok.device)
        idx = torch.cat([idx, pad], dim=-1)
        valid = torch.cat([valid, pad.bool()], dim=-1)
    return idx, valid


def temporal_neighbors(valid: torch.Tensor, span: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Each step's own previous ``span`` steps (t-1 first, then t-2, ...).

    ``valid [..., T]`` -> ``idx [T, span]`` (time indices, clamped to 0; the same for every
    track) and ``valid [..., T, span]`` (both steps valid and ``t - d >= 0``).
    """
    t = valid.shape[-1]
    steps = torch.arange(t, device=valid.device)
    gaps = torch.arange(1, span + 1, device=valid.device)
    src = steps.unsqueeze(-1) - gaps  # [T, span]
    in_range = src >= 0
    idx = src.clamp_min(0)
    ok = valid.unsqueeze(-1) & valid[..., idx] & in_range
    return idx, ok


def count_in_radius(recv_pos: torch.Tensor, recv_valid: torch.Tensor,
                    send_pos: torch.Tensor, send_valid: torch.Tensor, radius: float,
                    exclude_self: bool = False) -> torch.Tensor:
    """How many valid senders lie within ``radius`` of each valid receiver: ``[..., Q]``.

    Invalid receivers count 0. Compare with ``E`` to see what a neighbour set drops
    (``(count - E).clamp_min(0)``) and how much of it is padding (``(E - count).clamp_min(0)``).
    """
    _, ok = pairwise_in_radius(recv_pos, recv_valid, send_pos, send_valid, radius, exclude_self)
    return ok.sum(-1)


def neighbor_set_stats(counts: torch.Tensor, recv_valid: torch.Tensor,
                       num_neighbors: int) -> dict[str, float]:
    """Kept / dropped / padding summary of a neighbour set of size E for ``counts [...]``.

    Returns fractions over valid receivers: ``kept`` = kept pairs / in-radius pairs,
    ``dropped`` = 1 - kept, ``padding`` = padded slots / all E slots, plus ``max`` and
    ``p99`` of the in-radius count.
    """
    c = counts[recv_valid].double()
    if c.numel() == 0:
        return {"kept": 1.0, "dropped": 0.0, "padding": 1.0, "max": 0.0, "p99": 0.0}
    kept = c.clamp_max(num_neighbors).sum() / c.sum().clamp_min(1)
    padding = (num_neighbors - c).clamp_min(0).sum() / (c.numel() * num_neighbors)
    return {
        "kept": float(kept), "dropped": float(1 - kept), "padding": float(padding),
        "max": float(c.max()), "p99": float(torch.quantile(c, 0.99)),
    }


def active_rows(valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows a layer computes, the valid ones: ``valid [N] -> rows [M], inverse [N]``
    (``M = valid.sum()``, sorted; ``inverse`` = `row_positions`). Rows left out never
    influence a valid row: they are masked as senders."""
    rows = valid.nonzero().squeeze(-1)
    return rows, row_positions(rows, valid.shape[0])


def row_positions(rows: torch.Tensor, n: int) -> torch.Tensor:
    """``[N]``: the position of each of ``rows [M]`` (distinct, in ``0..N-1``) within ``rows``;
    0 for the others (always mask those)."""
    out = torch.zeros(n, dtype=torch.long, device=rows.device)
    out[rows] = torch.arange(rows.shape[0], device=rows.device)
    return out


def neighbors_in_table(recv_pos: torch.Tensor, recv_valid: torch.Tensor,
                       cand_pos: torch.Tensor, cand_valid: torch.Tensor, radius: float,
                       num_neighbors: int, trim: bool = False
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row candidate lists: ``recv_pos [M, 2]``, ``recv_valid [M]``, ``cand_pos [M, S, 2]``,
    ``cand_valid [M, S]`` -> ``idx [M, E]`` (into each row's S candidates), ``valid [M, E]``."""
    idx, ok = radius_neighbors(recv_pos.unsqueeze(1), recv_valid.unsqueeze(1), cand_pos,
                               cand_valid, radius, num_neighbors, trim=trim)
    return idx.squeeze(1), ok.squeeze(1)
