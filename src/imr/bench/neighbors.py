"""``imr bench neighbors``: how well the fixed-size neighbour sets fit real scenes.

For every relation of the model, on the receivers the model uses (valid tokens only):
the in-radius neighbour count (median / p90 / p99 / max), the share of in-radius pairs the
set of size ``E`` drops (truncation), the share of receivers that lose at least one pair,
and the share of the gathered ``E`` slots that are empty (padding waste). ``E`` comes from
the model config; the bench also prints the smallest ``E`` (a multiple of 8) that drops
< 1 % of the pairs, with its padding.

Relations (receivers <- senders):
- encoder: ``pt2pl`` polygon <- its point vectors (E = the batch's padded V);
  ``pl2pl`` polygon <- polygons within ``pl2pl_radius``; ``temporal`` agent-step <- its own
  previous ``time_span`` steps; ``pl2a`` agent-step <- polygons within ``pl2a_radius``;
  ``a2a`` agent-step <- other agents at the same step within ``a2a_radius``;
- decoder (anchors = pose at T_h - 1): ``t2m`` query <- its last ``decoder_history_span``
  steps; ``pl2m`` query <- polygons within ``pl2m_radius``; ``a2m`` query <- other agents
  within ``a2m_radius``.
Span relations (pt2pl, temporal, t2m) never drop anything; only their padding is informative.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from imr.batch import Batch
from imr.bench.common import add_config_arguments, model_config, read_scenes, synth_scenes
from imr.data.dataset import collate
from imr.data.scene import Scene
from imr.model.config import ModelConfig
from imr.model.neighbors import count_in_radius, temporal_neighbors
from imr.io import write_json
from imr.paths import shared_data_dir

MAX_DROPPED = 0.01  # recommended E keeps >= 99 % of in-radius pairs
E_MULTIPLE = 8  # recommended E rounded up to this (vector-friendly sizes)


@dataclass(frozen=True)
class RelationCounts:
    """In-radius counts of one relation: ``counts [N]`` over the N valid receivers."""

    name: str
    radius: str  # "150 m", "span 10", "points"
    counts: torch.Tensor  # [N] int64
    num_neighbors: int  # E used by the model
    bounded: bool  # a span relation: E is the span, nothing can be dropped


def relation_counts(batch: Batch, cfg: ModelConfig) -> list[RelationCounts]:
    """In-radius neighbour counts of every relation, as the model builds them."""
    valid = batch.agent_valid & batch.agent_mask.unsqueeze(-1)  # [B, A, T]
    pos = batch.agent_position  # [B, A, T, 2]
    b, a, t = valid.shape
    pl_pos, pl_valid = batch.polygon_position, batch.polygon_valid  # [B, P, 2], [B, P]
    out: list[RelationCounts] = []
    # --- encoder
    if cfg.use_map:
        pt_valid = batch.point_valid & pl_valid.unsqueeze(-1)  # [B, P, V]
        out.append(RelationCounts("pt2pl", "points", pt_valid.sum(-1)[pl_valid],
                                  pt_valid.shape[-1], True))
        c = count_in_radius(pl_pos, pl_valid, pl_pos, pl_valid, cfg.pl2pl_radius,
                            exclude_self=True)  # [B, P]
        out.append(RelationCounts("pl2pl", f"{cfg.pl2pl_radius:g} m", c[pl_valid],
                                  cfg.pl2pl_neighbors, False))
    _, t_ok = temporal_neighbors(valid, cfg.time_span)  # [B, A, T, span]
    out.append(RelationCounts("temporal", f"span {cfg.time_span}", t_ok.sum(-1)[valid],
                              cfg.time_span, True))
    if cfg.use_map:
        c = count_in_radius(pos.reshape(b, a * t, 2), valid.reshape(b, a * t), pl_pos,
                            pl_valid, cfg.pl2a_radius)  # [B, A*T]
        out.append(RelationCounts("pl2a", f"{cfg.pl2a_radius:g} m", c[valid.reshape(b, a * t)],
                                  cfg.pl2a_neighbors, False))
    s_pos = pos.transpose(1, 2).reshape(b * t, a, 2)
    s_valid = valid.transpose(1, 2).reshape(b * t, a)
    c = count_in_radius(s_pos, s_valid, s_pos, s_valid, cfg.a2a_radius, exclude_self=True)
    out.append(RelationCounts("a2a", f"{cfg.a2a_radius:g} m", c[s_valid], cfg.a2a_neighbors,
                              False))
    # --- decoder: anchors at T_h - 1
    span = min(cfg.decoder_history_span, t)
    q_valid = valid[:, :, -1]  # [B, A]
    p0 = pos[:, :, -1]  # [B, A, 2]
    h_valid = valid[:, :, -span:] & q_valid.unsqueeze(-1)  # [B, A, span]
    out.append(RelationCounts("t2m", f"span {span}", h_valid.sum(-1)[q_valid], span, True))
    if cfg.use_map:
        c = count_in_radius(p0, q_valid, pl_pos, pl_valid, cfg.pl2m_radius)
        out.append(RelationCounts("pl2m", f"{cfg.pl2m_radius:g} m", c[q_valid],
                                  cfg.pl2m_neighbors, False))
    c = count_in_radius(p0, q_valid, p0, q_valid, cfg.a2m_radius, exclude_self=True)
    out.append(RelationCounts("a2m", f"{cfg.a2m_radius:g} m", c[q_valid], cfg.a2m_neighbors,
                              False))
    return out


def set_fit(counts: torch.Tensor, e: int) -> dict[str, float]:
    """Dropped pairs, truncated receivers and padding of a set of size ``e``: ``counts [N]``."""
    c = counts.double()
    total = float(c.sum())
    if c.numel() == 0 or e <= 0:
        return {"dropped": 0.0, "truncated": 0.0, "padding": 1.0 if e > 0 else 0.0}
    kept = float(c.clamp_max(e).sum())
    return {
        "dropped": 1.0 - kept / total if total > 0 else 0.0,
        "truncated": float((c > e).double().mean()),
        "padding": float((e - c).clamp_min(0).sum()) / (c.numel() * e),
    }


def recommend(counts: torch.Tensor, max_dropped: float = MAX_DROPPED,
              multiple: int = E_MULTIPLE) -> int:
    """Smallest multiple of ``multiple`` whose set drops < ``max_dropped`` of the pairs."""
    top = int(counts.max()) if counts.numel() else 0
    e = multiple
    while e < top and set_fit(counts, e)["dropped"] >= max_dropped:
        e += multiple
    return e


def summarize(rel: RelationCounts) -> dict:
    """One row of the table: count quantiles, fit at the config's E and at the recommended E."""
    c = rel.counts.double()
    q = (lambda p: float(torch.quantile(c, p))) if c.numel() else (lambda p: 0.0)
    row = {
        "relation": rel.name, "radius": rel.radius, "receivers": int(c.numel()),
        "median": q(0.5), "p90": q(0.9), "p99": q(0.99), "max": float(c.max()) if c.numel() else 0.0,
        "E": rel.num_neighbors, **set_fit(rel.counts, rel.num_neighbors),
    }
    if not rel.bounded:
        e = recommend(rel.counts)
        fit = set_fit(rel.counts, e)
        row.update(E_rec=e, dropped_rec=fit["dropped"], padding_rec=fit["padding"])
    return row


def neighbor_report(scenes: Sequence[Scene], cfg: ModelConfig) -> list[dict]:
    """Rows for ``scenes`` collated as one batch (counts do not depend on the padding)."""
    return [summarize(r) for r in relation_counts(collate(list(scenes)), cfg)]


def format_rows(rows: list[dict]) -> str:
    head = (f"{'relation':<9}{'radius':>9}{'recv':>8}{'med':>6}{'p90':>6}{'p99':>6}{'max':>6}"
            f"{'E':>5}{'dropped':>9}{'trunc':>8}{'padding':>9} | {'E_rec':>5}{'dropped':>9}"
            f"{'padding':>9}")
    lines = [head, "-" * len(head)]
    for r in rows:
        line = (f"{r['relation']:<9}{r['radius']:>9}{r['receivers']:>8}{r['median']:>6.0f}"
                f"{r['p90']:>6.0f}{r['p99']:>6.0f}{r['max']:>6.0f}{r['E']:>5}"
                f"{r['dropped']:>9.2%}{r['truncated']:>8.2%}{r['padding']:>9.1%} | ")
        if "E_rec" in r:
            line += f"{r['E_rec']:>5}{r['dropped_rec']:>9.2%}{r['padding_rec']:>9.1%}"
        else:
            line += f"{'(span)':>5}"
        lines.append(line)
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--raw", type=Path, default=None,
                        help="folder of AV2 scenario folders, searched recursively "
                             "(default: shared data av2/)")
    add_config_arguments(parser)
    parser.add_argument("--synth", type=int, default=0, metavar="N",
                        help="also report on N synthetic scenes (imr.data.synth), default 0")
    parser.add_argument("--seed", type=int, default=0, help="synthetic dataset seed")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows as JSON")


def run(args: argparse.Namespace) -> int:
    raw = Path(args.raw) if args.raw is not None else shared_data_dir() / "av2"
    cfg, where = model_config(args.config, args.overrides)
    real = read_scenes(raw)  # FileNotFoundError: one line (imr.commands.bench)
    print(f"imr bench neighbors: model config from {where}")
    print(f"dropped = in-radius pairs beyond E; trunc = receivers losing >= 1 pair; padding = "
          f"empty slots / all E slots; E_rec = smallest multiple of {E_MULTIPLE} dropping "
          f"< {MAX_DROPPED:.0%}")
    report = {"config": where, "real": {"scenes": len(real), "source": str(raw)}}
    print(f"\n{len(real)} real AV2 scenes under {raw}")
    report["real"]["rows"] = neighbor_report(real, cfg)
    print(format_rows(report["real"]["rows"]))
    if args.synth > 0:
        fake = synth_scenes(args.synth, args.seed)
        print(f"\n{len(fake)} synthetic scenes (imr.data.synth, seed {args.seed})")
        report["synth"] = {"scenes": len(fake), "rows": neighbor_report(fake, cfg)}
        print(format_rows(report["synth"]["rows"]))
    if args.json is not None:
        write_json(args.json, report)
    return 0

