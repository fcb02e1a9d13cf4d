"""``imr eval --pred PRED --data DIR [--benchmark multi|single|both] [--json OUT]``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from imr.commands._errors import USER_ERRORS, fail
from imr.io import write_json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pred", type=Path, required=True, help="predictions file written by imr predict")
    parser.add_argument("--data", type=Path, required=True, help="ground truth: an imr prep cache, a scenario folder, or a folder of them")
    parser.add_argument("--benchmark", choices=["multi", "single", "both"], default="both", help="which AV2 benchmark (default both)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results as JSON here")
    parser.add_argument("--partial", action="store_true", help="score only the predicted scenes (default: all must be predicted)")
    parser.add_argument("--ade-of", choices=["fde", "own"], default="fde",
                        help="minADE at the minFDE mode (fde, AV2 convention) or its own argmin (own)")
    parser.add_argument("--pooling", choices=["actor", "scene"], default="actor",
                        help="actorMR/actorCR pooled over all actors (default) or averaged per scene")


def run(args: argparse.Namespace) -> int:
    # lazy: the library loads torch / pyarrow; `imr eval --help` and argument errors stay fast
    from imr.evaluation.evaluate import evaluate_paths, format_results

    try:
        results = evaluate_paths(args.pred, args.data, args.benchmark, ade_of=args.ade_of,
                                 pooling=args.pooling, partial=args.partial)
    except USER_ERRORS as e:
        return fail("eval", e)
    results = {"predictions": str(args.pred), "data": str(args.data), "benchmark": args.benchmark} | results
    print(f"imr eval: {args.pred} on {args.data}: {results['num_scenes']} scenes, "
          f"K={results['num_worlds']}, T_f={results['num_future']}")
    print(format_results(results))
    if args.json is not None:
        try:
            write_json(args.json, results)
        except OSError as e:
            return fail("eval", e)
        print(f"imr eval: wrote {args.json}", file=sys.stderr)
    return 0
