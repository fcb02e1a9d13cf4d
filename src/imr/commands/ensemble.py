"""``imr ensemble --pred P1 P2 ... --out PRED [--seed S] [--mode multi|single] [--num-worlds K]
[--kmeans batched|sklearn]``."""

from __future__ import annotations

import argparse
from pathlib import Path

from imr.commands._errors import USER_ERRORS, fail


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pred", type=Path, nargs="+", required=True, help="member prediction files (imr predict)")
    parser.add_argument("--out", type=Path, required=True, help="merged predictions file to write")
    parser.add_argument("--mode", choices=["multi", "single"], default="multi",
                        help="cluster joint worlds (multi, default) or each agent's modes (single)")
    parser.add_argument("--num-worlds", type=int, default=6, help="worlds in the output (default 6)")
    parser.add_argument("--seed", type=int, default=0, help="k-means seed (default 0)")
    parser.add_argument("--n-init", type=int, default=10, help="k-means restarts (default 10)")
    parser.add_argument("--kmeans", choices=["batched", "sklearn"], default="batched",
                        help="batched: every agent of a scene at once (default); sklearn: one "
                             "scikit-learn KMeans per problem, the reference, 12-15x slower")


def run(args: argparse.Namespace) -> int:
    # lazy: the library loads torch / pyarrow; `imr ensemble --help` and argument errors stay fast
    from imr.inference.ensemble import ensemble
    from imr.inference.predictions import PredictionFormatError, read_predictions, write_predictions

    try:
        if args.num_worlds < 1:
            raise ValueError(f"--num-worlds {args.num_worlds} must be >= 1")
        members = [read_predictions(p) for p in args.pred]
        try:
            merged = ensemble(members, mode=args.mode, num_clusters=args.num_worlds, seed=args.seed, n_init=args.n_init,
                              kmeans=args.kmeans)
        except PredictionFormatError as e:  # members that do not fit together
            raise PredictionFormatError(f"{e}; members {[str(p) for p in args.pred]} must predict the same scenes "
                                        "and horizon (run imr predict on the same data)") from None
        write_predictions(merged, args.out)
    except USER_ERRORS as e:
        return fail("ensemble", e)
    print(f"imr ensemble: {len(args.pred)} members, {len(merged)} scenes, K={merged.num_worlds} -> {args.out}")
    return 0
