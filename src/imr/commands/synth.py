"""``imr synth``: write synthetic AV2 scenarios, or report statistics of a synthetic folder."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, help="output folder (one sub-folder per scenario)")
    parser.add_argument("--num", type=int, default=0, help="number of scenarios to write")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (same seed, same bytes)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes")
    parser.add_argument("--split-offset", type=int, default=0,
                        help="index of the first scenario (use disjoint ranges for train / val)")
    parser.add_argument("--stats", nargs="?", const="", default=None, metavar="DIR",
                        help="print dataset statistics of DIR (or of --out after generating)")


def run(args: argparse.Namespace) -> int:
    from imr.data.synth import dataset_stats, generate_dataset

    if args.num < 0 or args.workers < 1 or args.split_offset < 0:
        print("imr synth: --num and --split-offset must be >= 0 and --workers >= 1", file=sys.stderr)
        return 2
    if args.num > 0:
        if args.out is None:
            print("imr synth: --out DIR is required to write scenarios", file=sys.stderr)
            return 2
        generate_dataset(args.out, args.num, args.seed, workers=args.workers,
                         index_offset=args.split_offset)
        print(f"imr synth: wrote {args.num} scenarios to {args.out}", file=sys.stderr)
    if args.stats is not None:
        root = Path(args.stats) if args.stats else args.out
        if root is None or not root.is_dir():
            print(f"imr synth: --stats needs a folder of synthetic scenarios (got {root})", file=sys.stderr)
            return 2
        print(json.dumps(dataset_stats(root), indent=2))
    elif args.num == 0:
        print("imr synth: nothing to do (give --num N --out DIR, and/or --stats DIR)", file=sys.stderr)
        return 2
    return 0
