"""``imr predict --ckpt C | --baseline NAME --data DIR_OR_CACHE --out PRED.parquet``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from imr.commands._errors import USER_ERRORS, fail
from imr.constants import AV2_NUM_FUTURE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--ckpt", type=Path, help="model: a .ckpt (imr train) or .safetensors (imr export) file")
    src.add_argument("--baseline", choices=["constant_velocity", "cv_multi", "lane", "oracle"],
                     help="a model-free baseline instead (oracle: the synthetic route sidecar's "
                          "alternatives, the limit row; needs `imr synth` scenario folders)")
    parser.add_argument("--data", type=Path, required=True, help="an imr prep cache, a scenario folder, or a folder of them")
    parser.add_argument("--out", type=Path, required=True, help="predictions file to write (parquet)")
    parser.add_argument("--iterations", type=int, default=None,
                        help="decoder iterations to run (early exit); default: the model's")
    parser.add_argument("--all-iterations", action="store_true",
                        help="also write every iteration i to PRED.iter{i}.parquet (for imr viz --iterations)")
    parser.add_argument("--batch-size", type=int, default=8, help="scenes per batch (default 8)")
    parser.add_argument("--device", default="auto", help="cpu, cuda[:i] or auto (default)")
    parser.add_argument("--num-modes", type=int, default=6,
                        help="hypotheses of --baseline cv_multi (1..6) / worlds of the oracle (default 6)")
    parser.add_argument("--oracle", choices=["multi", "single"], default="multi",
                        help="--baseline oracle: the K most probable joint route combinations "
                             "(multi, default) or each agent's own alternatives by probability (single)")
    parser.add_argument("--num-future", type=int, default=None,
                        help="baseline horizon; default: the data's (60 on a split without futures)")
    parser.add_argument("--num-workers", type=int, default=0, help="DataLoader worker processes (default 0)")
    parser.add_argument("--limit", type=int, default=None, help="only the first N scenes")
    parser.add_argument("--mirror", action="store_true",
                        help="predict on each scene's mirror image (across the x-axis) and reflect the trajectories "
                             "back: a second view for test-time augmentation, merged with the plain predictions by "
                             "imr ensemble (the ETH/UCY experiment's mirror TTA). Not with --baseline oracle; on AV2 "
                             "the mirror image drives on the left")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    # lazy: the library loads torch / pyarrow; `imr predict --help` and argument errors stay fast
    from imr.inference.baselines import Baseline
    from imr.inference.checkpoint import UnsafeCheckpointError, load_model
    from imr.inference.oracle import MissingSidecarError, predict_oracle
    from imr.inference.predict import num_future_of, open_scenes, predict, resolve_device

    errors: tuple[type[BaseException], ...] = USER_ERRORS
    try:
        scenes = open_scenes(args.data)
        if args.baseline == "oracle":
            if args.mirror:
                return fail("predict", "--mirror: the oracle reads the scenes' own route sidecars; "
                                       "it has no mirror image (drop --mirror)")
            errors = (*USER_ERRORS, MissingSidecarError)
            pset = predict_oracle(scenes, args.out, args.num_modes, args.oracle, limit=args.limit)
            print(f"imr predict: {len(pset)} scenes, {pset.source} -> {args.out}", file=sys.stderr)
            return 0
        if args.baseline:
            t_f, dt = num_future_of(scenes, AV2_NUM_FUTURE)
            model = Baseline(args.baseline, args.num_future or t_f, args.num_modes, dt)
            source = repr(model)
        else:
            errors = (*USER_ERRORS, UnsafeCheckpointError)
            model = load_model(args.ckpt, map_location=resolve_device(args.device))
            source = f"imr:{args.ckpt}"
        pset = predict(model, scenes, args.out, batch_size=args.batch_size, iterations=args.iterations,
                       device=args.device, progress=not args.no_progress, all_iterations=args.all_iterations,
                       num_workers=args.num_workers, limit=args.limit, source=source, mirror=args.mirror)
    except Exception as e:
        if not isinstance(e, errors):
            raise
        return fail("predict", e)
    extra = " (+ one PRED.iter{i}.parquet per iteration)" if args.all_iterations else ""
    print(f"imr predict: {len(pset)} scenes, K={pset.num_worlds}, T_f={pset.num_future}, "
          f"iteration {pset.iteration} -> {args.out}{extra}", file=sys.stderr)
    return 0
