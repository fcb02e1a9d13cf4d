"""``imr train --config configs/X.yaml [--set key=value ...] [--resume RUN_DIR] [--run-dir DIR]``."""

from __future__ import annotations

import argparse
from pathlib import Path

from imr.commands._errors import fail
from imr.config import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="YAML RunConfig (default with --resume: RUN_DIR/config.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config value, e.g. --set optim.lr=1e-3 (repeatable)")
    parser.add_argument("--resume", type=Path, metavar="RUN_DIR",
                        help="continue the run in RUN_DIR from its checkpoints/last.ckpt (or a .ckpt file)")
    parser.add_argument("--run-dir", type=Path, metavar="DIR",
                        help="folder for this run (default: run_root/name/<UTC time>)")


def run(args: argparse.Namespace) -> int:
    # lazy: the library loads torch / pyarrow; `imr train --help` and argument errors stay fast
    from imr.inference.checkpoint import CheckpointError, UnsafeCheckpointError
    from imr.data.cache_format import CacheError
    from imr.training.datamodule import EmptyCacheError, MissingCacheError
    from imr.training.run_config import load_run_config
    from imr.training.train import CONFIG_NAME, ResumeError, train

    # input errors, all raised before training starts (anything later is a bug or a real fault)
    errors = (ConfigError, CacheError, MissingCacheError, EmptyCacheError, CheckpointError, UnsafeCheckpointError,
              ResumeError, FileNotFoundError, FileExistsError)

    config = args.config
    if config is None and args.resume is not None:
        run_dir = args.resume if args.resume.suffix != ".ckpt" else args.resume.parent.parent
        config = run_dir / CONFIG_NAME
    if config is None:
        return fail("train", "give --config configs/X.yaml (or --resume RUN_DIR)")
    if args.resume is not None and args.run_dir is not None:
        return fail("train", "--resume and --run-dir exclude each other (a resume uses its own folder)")
    try:
        cfg = load_run_config(config, args.overrides)
        train(cfg, run_dir=args.run_dir, resume=args.resume)
    except errors as e:
        return fail("train", e)
    return 0
