"""``imr experiment NAME --out DIR [--budget tiny|small|medium|full|converged|plateau] [--seeds ...] [--protocol peers|sgan] [--forms paper|kinematic|fan|refine|lane] [--variants loss=mode ...]``: one results experiment
end to end (synth -> prep -> train -> predict -> eval -> tables and plots), see `imr.experiments`.

A second run into the same ``--out`` reuses every finished sub-run and only rebuilds the tables.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from imr.commands._errors import fail
from imr.data.cache import PrepError
from imr.experiments import run_experiment
from imr.experiments.budgets import BUDGETS, CURVE_FORMS, ETH_VARIANTS

NAMES = ("loss_ablation", "decoder_ablation", "ensemble", "anchor_ablation", "learning_curve", "eth_ucy",
         "eth_ablation")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", choices=NAMES, help="which experiment")
    parser.add_argument("--out", type=Path, default=Path("runs/experiments"),
                        help="output folder; sub-runs live in OUT/work/<budget>, tables in OUT/<name>, or "
                             "OUT/<name>-<options> when --seeds/--scenes/--protocol/--forms/--variants/--set narrow "
                             "the run (default runs/experiments)")
    parser.add_argument("--budget", choices=tuple(BUDGETS), default="small",
                        help="data size, steps and model size (imr.experiments.budgets; default small; "
                             "medium: the learning curve's hour per run; converged: the ETH/UCY "
                             "learning curves, hours of CPU; plateau: the ETH/UCY plan cut to "
                             "where those curves flatten)")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="training seeds (default: the budget's; for ensemble: the members)")
    parser.add_argument("--scenes", nargs="+", default=None,
                        help="eth_ucy and eth_ablation: a subset of the leave-one-out scenes (default: all five)")
    parser.add_argument("--protocol", choices=("peers", "sgan"), default=None,
                        help="eth_ucy only: test set of the main table, peers (every pedestrian, the default) "
                             "or sgan (windows of >= 2 pedestrians); both are always scored")
    parser.add_argument("--set", dest="overrides", action="append", default=None, metavar="KEY=VALUE",
                        help="eth_ucy and eth_ablation: a run-config override (repeatable), e.g. "
                             "loss.regression=mode or model.hidden_dim=64; part of every run's key, tables in "
                             "OUT/<name>-<variant>; eth_ablation's variants change it one factor at a time")
    parser.add_argument("--forms", nargs="+", choices=CURVE_FORMS, default=None,
                        help="learning_curve only: train and score these forms (default all; fan = "
                             "the paper form with world_frames fan; refine = fan with refine offset, "
                             "loss.world_from_iteration 1 and loss.w_mode 1; lane = the kinematic form with model.anchor lane); two "
                             "processes with one form each into the same --out run side by side, and a "
                             "run with all of them then reuses them")
    parser.add_argument("--variants", nargs="+", choices=ETH_VARIANTS, default=None,
                        help="eth_ablation only: train and compare these variants (default all: the loss, the "
                             "anchors, the width, the augmentation; imr.experiments.eth_ablation.VARIANTS); the "
                             "choice per ablation is read on val")
    parser.add_argument("--ledger", type=Path, default=None,
                        help="eth_ucy and eth_ablation: a run ledger folder (e.g. results/ledger in the repository): "
                             "a run recorded there is not trained again, and every run finished is recorded "
                             "(its metrics, curve, clocks, commit), so tables gather runs of several sittings")
    parser.add_argument("--recorded", dest="recorded_only", action="store_true",
                        help="eth_ucy and eth_ablation, with --ledger: train nothing; tabulate the runs the "
                             "ledger holds and show the others as not run (into OUT/<name>-recorded...)")


def run(args: argparse.Namespace) -> int:
    if args.out.exists() and not args.out.is_dir():
        return fail("experiment", f"--out {args.out}: not a folder")
    if args.seeds is not None and (bad := [s for s in args.seeds if s < 0]):
        return fail("experiment", f"--seeds {bad[0]}: seeds must be >= 0")
    try:
        report = run_experiment(args.name, args.out, args.budget, args.seeds, scenes=args.scenes,
                                protocol=args.protocol, forms=args.forms, overrides=args.overrides,
                                variants=args.variants, ledger=args.ledger, recorded_only=args.recorded_only)
    except (OSError, ValueError, PrepError) as e:  # bad options, unwritable --out, a cache in use
        return fail("experiment", e)
    print(report)
    return 0
