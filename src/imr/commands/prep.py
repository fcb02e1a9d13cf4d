"""``imr prep``: raw scenarios -> scene cache (or ``--merge`` the parts of a sharded run)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from imr.commands._errors import fail
from imr.data.cache_prep import DEFAULT_SHARD_SIZE

MAX_LISTED_FAILURES = 20


def _shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard {text!r}: expected I/N, e.g. 0/4") from None
    if not (n >= 1 and 0 <= i < n):
        raise argparse.ArgumentTypeError(f"--shard {text!r}: need 0 <= I < N")
    return i, n


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--source", choices=["av2", "synth", "eth_ucy"], help="raw data format")
    parser.add_argument("--raw", type=Path, help="folder of scenario folders (av2, synth) or *.txt files (eth_ucy)")
    parser.add_argument("--out", type=Path, required=True, help="cache folder (created; reused to resume)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--strict", action="store_true", help="exit non-zero if any input fails")
    parser.add_argument("--shard", type=_shard, default=None, metavar="I/N",
                        help="build only part I of N (chunk-level split, for several machines)")
    parser.add_argument("--shard-size", type=int, default=DEFAULT_SHARD_SIZE,
                        help=f"inputs per shard file (default {DEFAULT_SHARD_SIZE}); keep it when resuming or sharding")
    parser.add_argument("--merge", type=Path, nargs="+", metavar="PART",
                        help="instead of reading raw data, merge these --shard part caches into --out")
    parser.add_argument("--overwrite", action="store_true",
                        help="write into an --out that holds other files or another cache (only cache files "
                             "are ever replaced or deleted)")
    parser.add_argument("--verify", action="store_true",
                        help="hash every input of the existing cache to find changes (default: only inputs whose "
                             "size, mtime or ctime changed)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    # lazy: the library loads torch / pyarrow; `imr prep --help` and argument errors stay fast
    from imr.data.cache import CacheError, PrepError, merge_caches, prep

    try:
        if args.merge:
            given = [opt for opt, value in (("--source", args.source), ("--raw", args.raw), ("--shard", args.shard))
                     if value is not None]
            if given:
                return fail("prep", f"{given[0]}: not used with --merge (the parts already name their inputs)")
            summary = merge_caches(args.merge, args.out, overwrite=args.overwrite)
            if args.strict and summary.num_failed:
                raise PrepError(f"{summary.num_failed} inputs failed (--strict)", summary)
        else:
            if args.source is None or args.raw is None:
                return fail("prep", "--source and --raw are required (or use --merge PART...)")
            summary = prep(args.source, args.raw, args.out, workers=args.workers, strict=args.strict,
                           shard=args.shard, shard_size=args.shard_size, progress=not args.no_progress,
                           overwrite=args.overwrite, verify=args.verify)
        code = 0
    except PrepError as e:
        if e.summary is None:
            return fail("prep", e)
        summary, code = e.summary, 1
    except CacheError as e:
        return fail("prep", e)
    except OSError as e:  # disk full, permissions: finished shards stay valid
        return fail("prep", f"{e}; finished shards are kept, rerun the same command to resume")
    for path, reason in summary.failures[:MAX_LISTED_FAILURES]:
        print(f"imr prep: skipped {path}: {reason}", file=sys.stderr)
    if summary.num_failed > MAX_LISTED_FAILURES:
        print(f"imr prep: ... and {summary.num_failed - MAX_LISTED_FAILURES} more (all in {args.out}/index.json)",
              file=sys.stderr)
    print(f"imr prep: {summary.line()} -> {args.out}")
    if code:
        print("imr prep: --strict: failing because some inputs were skipped", file=sys.stderr)
    return code
