"""``imr submit --pred PRED --benchmark multi|single --out SUB.parquet [--data DIR]``."""

from __future__ import annotations

import argparse
from pathlib import Path

from imr.commands._errors import USER_ERRORS, fail


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pred", type=Path, required=True, help="predictions file written by imr predict")
    parser.add_argument("--benchmark", choices=["multi", "single"], required=True,
                        help="multi: all scored/focal tracks, joint worlds; single: the focal track's modes")
    parser.add_argument("--out", type=Path, required=True, help="submission parquet to write")
    parser.add_argument("--data", type=Path, default=None,
                        help="the split's scenarios (folder or cache): check that every required track and scene is there")
    parser.add_argument("--check", action="store_true", help="read the file back with the official av2 ChallengeSubmission")


def run(args: argparse.Namespace) -> int:
    # lazy: the library loads torch / pyarrow; `imr submit --help` and argument errors stay fast
    from imr.inference.predictions import read_predictions
    from imr.inference.submission import check_with_av2, required_tracks, write_submission

    try:
        pset = read_predictions(args.pred)
        required = None
        if args.data is not None:
            from imr.inference.predict import open_scenes  # lazy: torch, only with --data

            required = required_tracks(iter(open_scenes(args.data)), args.benchmark)
        out = write_submission(pset, args.benchmark, args.out, required=required)
        if args.check:
            check_with_av2(out)
    except USER_ERRORS as e:
        return fail("submit", e)
    checked = " (checked against --data)" if required is not None else ""
    print(f"imr submit: {len(pset)} scenes, {args.benchmark}-agent{checked} -> {out}")
    return 0
