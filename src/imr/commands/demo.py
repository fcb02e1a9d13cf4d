"""``imr demo [--out DIR] [--quick]``: synth -> prep -> train -> predict -> evaluate -> gallery -> report.

A second run into the same ``--out`` reuses every finished stage (see `imr.demo.run`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from imr.commands._errors import USER_ERRORS, fail


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (default runs/demo)")
    parser.add_argument("--quick", action="store_true",
                        help="a tiny version (a few scenes, a tiny model, a few training steps) to check the pipeline")
    parser.add_argument("--config", default=None, help="training RunConfig YAML (default configs/demo.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one training config value, e.g. --set trainer.max_epochs=2 (repeatable)")
    parser.add_argument("--num-train", type=int, default=None, help="synthetic training scenarios")
    parser.add_argument("--num-val", type=int, default=None, help="synthetic validation scenarios")
    parser.add_argument("--workers", type=int, default=None, help="worker processes for synth and prep")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads (default: torch's own; --quick uses 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars (stage headers stay)")


def run(args: argparse.Namespace) -> int:
    # lazy: the demo pulls in torch, lightning and matplotlib; `imr --help` stays fast
    from imr.demo.config import DemoError, demo_config
    from imr.demo.run import run_demo, train_config

    if args.out.exists() and not args.out.is_dir():
        return fail("demo", f"--out {args.out}: not a folder")
    try:
        cfg = demo_config(args.quick, config=args.config, overrides=tuple(args.overrides),
                          num_train=args.num_train, num_val=args.num_val, workers=args.workers, threads=args.threads,
                          progress=False if args.no_progress else None)
        train_config(cfg, args.out)  # the training config and --set are checked before anything is created
    except USER_ERRORS as e:
        return fail("demo", e)
    try:
        report = run_demo(cfg, args.out)
    except DemoError as e:
        print(f"\nimr demo: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # --out cannot be created
        return fail("demo", e)
    print(report)
    return 0
