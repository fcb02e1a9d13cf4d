"""``imr bench fit``: can the model memorise a handful of training scenes? (a diagnosis, not a
timed test).

Trains a fresh model on ``--scenes`` synthetic scenes (dataset seed 0) with the run config's
loss and AdamW (constant learning rate, no schedule, no validation), and every ``--every``
steps prints, on those same scenes in eval mode:

- ``minFDE6``: mean over the predicted agents of the best world's final displacement;
- ``spread``: mean pairwise distance between the K worlds' end points of an agent, the
  symptom of collapse (K worlds on top of each other) when it shrinks.

A model that learns must drive ``minFDE6`` towards the sensor noise (~0.03 m) on scenes it has
seen; a model that stalls metres above it, or whose spread shrinks to zero, has an output form
or optimisation problem that more data will not fix (docs/results.md, "Fitting 16 scenes").
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from imr.bench.common import add_config_arguments, synth_scenes
from imr.io import write_json
from imr.data.dataset import collate
from imr.model.imr import IMR
from imr.evaluation.metrics_torch import final_displacement
from imr.training.loss import compute_loss
from imr.training.optim import build_optimizer
from imr.training.run_config import load_run_config

DEFAULT_CONFIG = Path("configs/demo.yaml")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.set_defaults(config=DEFAULT_CONFIG)
    parser.add_argument("--scenes", type=int, default=16, help="training scenes (default 16)")
    parser.add_argument("--batch-size", type=int, default=8, help="scenes per step (default 8)")
    parser.add_argument("--steps", type=int, default=300, help="optimiser steps (default 300)")
    parser.add_argument("--every", type=int, default=25, help="report every N steps (default 25)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="model seed (default 0)")
    parser.add_argument("--json", type=Path, default=None, help="also write the curve as JSON")


@torch.no_grad()
def fit_metrics(model: IMR, batches) -> tuple[float, float]:
    """``(minFDE6, spread)`` of ``model`` on ``batches`` (eval mode, last iteration)."""
    was = model.training
    model.eval()
    fde, spread = [], []
    for b in batches:
        p = model(b)
        valid = b.target_valid & b.predict_mask[..., None]
        f = final_displacement(p.loc[-1], b.target, valid)  # [B, A, K]
        scored = b.predict_mask & b.target_valid[..., -1]
        end = p.loc[-1][..., -1, :]  # [B, A, K, 2]
        fde.append(f.min(-1).values[scored])
        spread.append(torch.cdist(end, end).mean((-1, -2))[scored])
    model.train(was)
    return float(torch.cat(fde).mean()), float(torch.cat(spread).mean())


def run(args: argparse.Namespace) -> int:
    if min(args.scenes, args.batch_size, args.steps, args.every) < 1:
        raise ValueError("--scenes, --batch-size, --steps and --every must be >= 1")
    torch.set_num_threads(args.threads)
    cfg = load_run_config(args.config, args.overrides)
    scenes = synth_scenes(args.scenes)
    batches = [collate(scenes[i:i + args.batch_size]) for i in range(0, len(scenes), args.batch_size)]
    torch.manual_seed(args.seed)
    model = IMR(cfg.model)
    o = cfg.optim
    opt = build_optimizer(model, o.lr, o.weight_decay, tuple(o.betas), o.eps)
    print(f"imr bench fit: {args.config} {' '.join(args.overrides)}; {len(scenes)} scenes, "
          f"batch {args.batch_size}, lr {o.lr} constant, {args.threads} thread(s)")
    curve, t0 = [], time.perf_counter()
    for step in range(args.steps + 1):
        if step % args.every == 0:
            fde, spread = fit_metrics(model, batches)
            curve.append({"step": step, "minFDE6": fde, "spread": spread,
                          "seconds": time.perf_counter() - t0})
            print(f"step {step:5d}  minFDE6 {fde:7.3f} m  spread {spread:6.2f} m  "
                  f"{time.perf_counter() - t0:6.0f} s", flush=True)
        if step == args.steps:
            break
        b = batches[step % len(batches)]
        loss = compute_loss(model(b), b, cfg.loss)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if o.grad_clip_norm:
            torch.nn.utils.clip_grad_norm_(model.parameters(), o.grad_clip_norm)
        opt.step()
    if args.json is not None:
        write_json(args.json, {"config": str(args.config), "overrides": args.overrides, "curve": curve})
    return 0
