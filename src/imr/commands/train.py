"""``imr train --config configs/X.yaml [--set key=value ...] [--resume RUN_DIR] [--run-dir DIR]``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="YAML RunConfig (default with --resume: RUN_DIR/config.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config value, e.g. --set optim.lr=1e-3 (repeatable)")
    parser.add_argument("--resume", type=Path, metavar="RUN_DIR",
                        help="continue the run in RUN_DIR from its checkpoints/last.ckpt (or a .ckpt file)")
    parser.add_argument("--run-dir", type=Path, metavar="DIR",
                        help="folder for this run (default: run_root/name/<UTC time>)")


def run(args: argparse.Namespace) -> int:
    from imr.config import ConfigError
    from imr.training.datamodule import MissingCacheError
    from imr.training.train import CONFIG_NAME, train
    from imr.training.run_config import load_run_config

    config = args.config
    if config is None and args.resume is not None:
        run_dir = args.resume if args.resume.suffix != ".ckpt" else args.resume.parent.parent
        config = run_dir / CONFIG_NAME
    if config is None:
        print("imr train: give --config configs/X.yaml (or --resume RUN_DIR)", file=sys.stderr)
        return 2
    if args.resume is not None and args.run_dir is not None:
        print("imr train: --resume and --run-dir exclude each other (a resume uses its own folder)", file=sys.stderr)
        return 2
    try:
        cfg = load_run_config(config, args.overrides)
        train(cfg, run_dir=args.run_dir, resume=args.resume)
    except (ConfigError, MissingCacheError, FileNotFoundError, FileExistsError) as e:
        print(f"imr train: {e}", file=sys.stderr)
        return 2
    return 0
