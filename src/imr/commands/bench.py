"""``imr bench prep|neighbors|model|fit``: benchmarks that print figures (not timed tests)."""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

from imr.commands._errors import fail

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


def check_paths(args: argparse.Namespace) -> str:
    """Why a path option cannot work ("" if all can), before a benchmark starts: a ``--raw``
    that is not a folder, a ``--json`` whose folder does not exist (a missing ``--config`` is
    refused by `imr.bench.common.model_config`)."""
    raw, out = getattr(args, "raw", None), getattr(args, "json", None)
    if raw is not None and not Path(raw).is_dir():
        return f"--raw {raw}: not a folder"
    if out is not None and (Path(out).is_dir() or not Path(out).parent.is_dir()):
        return f"--json {out}: {'is a folder' if Path(out).is_dir() else 'its folder does not exist'}"
    return ""


def run(args: argparse.Namespace) -> int:
    if problem := check_paths(args):
        return fail(f"bench {args.bench}", problem)
    try:
        return int(importlib.import_module(f"imr.bench.{args.bench}").run(args) or 0)
    except (OSError, ValueError) as e:  # a missing or bad --config / --raw / --json
        return fail(f"bench {args.bench}", e)
