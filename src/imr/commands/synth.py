"""``imr synth``: write synthetic AV2 scenarios, or report statistics of a synthetic folder."""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from imr.commands._errors import USER_ERRORS, fail
from imr.pipeline.markers import MARKER

SCENARIO_DIR_RE = re.compile(r"[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}")
TEMP_DIR_RE = re.compile(r"\." + SCENARIO_DIR_RE.pattern + r"\.\w+")  # a scenario being written (killed run)
MAX_LISTED = 5


def foreign_entries(out: Path) -> list[str]:
    """Names in ``out`` that no `imr synth` run wrote (scenario folders, their temp folders, the
    demo's stage marker are ours)."""
    ours = lambda p: (p.is_dir() and (SCENARIO_DIR_RE.fullmatch(p.name) or TEMP_DIR_RE.fullmatch(p.name))) \
        or p.name == MARKER  # noqa: E731
    return sorted(p.name for p in out.iterdir() if not ours(p))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, help="output folder (one sub-folder per scenario)")
    parser.add_argument("--num", type=int, default=0, help="number of scenarios to write")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (same seed, same bytes)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes")
    parser.add_argument("--split-offset", type=int, default=0,
                        help="index of the first scenario (use disjoint ranges for train / val)")
    parser.add_argument("--stats", nargs="?", const="", default=None, metavar="DIR",
                        help="print dataset statistics of DIR (or of --out after generating)")


def _check_out(out: Path | None) -> str:
    """Why ``--out`` cannot take scenarios ("" if it can): a file, or a folder of other files."""
    if out is None:
        return "--out DIR is required to write scenarios"
    if out.exists() and not out.is_dir():
        return f"--out {out}: not a folder"
    foreign = foreign_entries(out) if out.is_dir() else []
    if foreign:
        shown = ", ".join(foreign[:MAX_LISTED]) + (" ..." if len(foreign) > MAX_LISTED else "")
        return (f"--out {out}: holds files that are not synthetic scenarios ({shown}); give an empty or new "
                "folder (one that holds scenarios of an earlier run is continued)")
    return ""


def run(args: argparse.Namespace) -> int:
    # lazy: the library loads torch / pyarrow; `imr synth --help` and argument errors stay fast
    from imr.data.synth import dataset_stats, generate_dataset

    for option, value, low in (("--num", args.num, 0), ("--split-offset", args.split_offset, 0),
                               ("--workers", args.workers, 1)):
        if value < low:
            return fail("synth", f"{option} {value}: must be >= {low}")
    if args.num == 0 and args.stats is None:
        return fail("synth", "nothing to do: give --num N --out DIR, and/or --stats DIR")
    if args.num > 0 and (problem := _check_out(args.out)):
        return fail("synth", problem)
    root = (Path(args.stats) if args.stats else args.out) if args.stats is not None else None
    if args.stats is not None and args.num == 0 and (root is None or not any(root.glob("*/scenario_*.parquet"))):
        return fail("synth", f"--stats {root}: no synthetic scenarios (scenario folders) in it")
    try:
        if args.num > 0:
            generate_dataset(args.out, args.num, args.seed, workers=args.workers, index_offset=args.split_offset)
            print(f"imr synth: wrote {args.num} scenarios to {args.out}", file=sys.stderr)
        if root is not None:
            print(json.dumps(dataset_stats(root), indent=2))
    except USER_ERRORS as e:
        return fail("synth", e)
    return 0
