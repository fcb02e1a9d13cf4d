"""``imr bench prep|neighbors|model|fit``: benchmarks that print figures (not timed tests)."""

from __future__ import annotations

import argparse
import importlib

# name -> (module in imr.bench, purpose); each module defines add_arguments and run.
BENCHES = {
    "prep": "preprocessing speed: read floor vs full Scene vs imr prep end to end",
    "neighbors": "neighbour-set statistics per relation on real scenes",
    "model": "parameters, GFLOPs, inference/train-step time and peak memory",
    "fit": "memorise a few synthetic training scenes: training minFDE6 and world spread by step",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for name, purpose in BENCHES.items():
        p = sub.add_parser(name, help=purpose, description=purpose)
        importlib.import_module(f"imr.bench.{name}").add_arguments(p)


def run(args: argparse.Namespace) -> int:
    return int(importlib.import_module(f"imr.bench.{args.bench}").run(args) or 0)
