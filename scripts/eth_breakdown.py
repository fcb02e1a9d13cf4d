"""Where an ETH/UCY error sits: the test pedestrians binned by their last observed speed, with
each prediction set's minADE / minFDE per bin and the bin's share of the summed minFDE
(`imr.experiments.eth_metrics.speed_breakdown`). From the repository root:

    .venv/bin/python scripts/eth_breakdown.py --cache OUT/work/plateau/eth_ucy/cache/zara1/test \\
        --pred IMR=OUT/work/plateau/predictions/<key>.parquet --pred CV=<constant velocity>.parquet

``--cache`` is a test split as `imr experiment eth_ucy` caches it (or any `imr prep` cache of
ETH/UCY windows); each ``--pred NAME=FILE`` is a predictions file of those windows (the
experiment's own under ``OUT/work/<budget>/predictions/``, named by key with a
``.metrics.json`` beside it, or one written by ``imr predict --ckpt best.ckpt --data CACHE``).
Prints one markdown table; ``--json`` also writes the rows. ``--worlds LO HI`` adds, for the
pedestrians whose last observed speed is in ``[LO, HI)`` m/s, how each prediction set's K worlds
cover them (`imr.experiments.eth_metrics.best_worlds`): the share of them each world holds the
best of K for, the best world's end-point error along and across their heading, and the spread
of the K end points.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from imr.data.cache import SceneCache
from imr.data.eth_ucy import PROTOCOLS
from imr.experiments.eth_metrics import SPEED_EDGES_MPS, best_worlds, speed_breakdown
from imr.inference.predictions import read_predictions
from imr.io import atomic_output


def _fmt(x: float, digits: int = 3) -> str:
    return "—" if math.isnan(x) else f"{x:.{digits}f}"


def table(rows: dict[str, list[dict]]) -> str:
    """Markdown: one row per speed bin, the counts once, then per prediction set ADE / FDE and
    the bin's share of that set's summed FDE."""
    first = next(iter(rows.values()))
    head = "| last observed speed | pedestrians | travel (m) | " + " | ".join(
        f"{name} minADE / minFDE | {name} share of FDE" for name in rows) + " |"
    lines = [head, "|" + "---|" * (3 + 2 * len(rows))]
    for i, base in enumerate(first):
        cells = [base["label"], f"{base['num']} ({100 * base['share']:.1f} %)", _fmt(base["travel"], 2)]
        for r in rows.values():
            ade = next(v for k, v in r[i].items() if k.startswith("minADE"))
            fde = next(v for k, v in r[i].items() if k.startswith("minFDE"))
            cells += [f"{_fmt(ade)} / {_fmt(fde)}", f"{_fmt(100 * r[i]['fde_share'], 1)} %"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def worlds_table(named: dict[str, dict]) -> str:
    """Markdown: per prediction set, the share of wins of each world and the end-point errors."""
    lines = ["| predictions | pedestrians | best world's end error along / across (m) | end-point spread "
             "along / across (m) | share of wins by world (%) |", "|---|---|---|---|---|"]
    for name, b in named.items():
        wins = " ".join(f"{100 * w:.0f}" for w in b["wins"])
        lines.append(f"| {name} | {b['num']} | {b['along']:.3f} / {b['across']:.3f} | "
                     f"{b['spread_along']:.2f} / {b['spread_across']:.2f} | {wins} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, required=True, help="ETH/UCY test windows (an imr prep cache)")
    ap.add_argument("--pred", action="append", required=True, metavar="NAME=FILE", help="a predictions file, named")
    ap.add_argument("--protocol", choices=PROTOCOLS, default="peers")
    ap.add_argument("--edges", type=float, nargs="+", default=list(SPEED_EDGES_MPS), help="bin edges, m/s")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    ap.add_argument("--worlds", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                    help="also how the worlds cover the pedestrians with a last observed speed in [LO, HI) m/s")
    args = ap.parse_args()
    named = [p.split("=", 1) for p in args.pred]
    if any(len(p) != 2 or not p[0] for p in named):
        raise SystemExit("--pred takes NAME=FILE")
    scenes = list(SceneCache(args.cache))
    rows, worlds = {}, {}
    for name, path in named:
        try:
            pset = read_predictions(path)
            rows[name] = speed_breakdown(pset, scenes, args.edges, args.protocol)
            if args.worlds is not None:
                worlds[name] = best_worlds(pset, scenes, tuple(args.worlds), args.protocol)
        except (KeyError, ValueError, OSError) as e:
            raise SystemExit(f"{path}: {e}") from e
    print(f"{args.cache}: protocol {args.protocol}")
    print(table(rows))
    if worlds:
        print(f"\npedestrians at {args.worlds[0]:g}-{args.worlds[1]:g} m/s:")
        print(worlds_table(worlds))
    if args.json is not None:
        with atomic_output(args.json) as tmp:
            worlds_json = {k: {**v, "wins": v["wins"].tolist()} for k, v in worlds.items()}
            tmp.write_text(json.dumps({"speed_bins": rows, "worlds": worlds_json}, indent=2) + "\n")


if __name__ == "__main__":
    main()
