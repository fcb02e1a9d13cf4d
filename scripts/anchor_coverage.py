"""How well an anchor set covers a split before any learning: the mean over its pedestrians of
the end-point error of the nearest of the K kinematic anchors (`imr.training.anchor_fit.
anchor_end_errors`), for the hand-set `imr.model.anchors.HYPOTHESES` and for the set fitted on a
training split (`fit_hypotheses_to_scenes`, what the ``anchor=fitted`` ablation variant trains
with). From the repository root, for zara1's leave-one-out fold:

    .venv/bin/python scripts/anchor_coverage.py --fit-on OUT/work/plateau/eth_ucy/cache/zara1/train \\
        --cache OUT/work/plateau/eth_ucy/cache/zara1/val OUT/work/plateau/eth_ucy/cache/zara1/test

``--min-step`` is the anchors' still-step floor (configs/eth_ucy.yaml: 0.2 m per step).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from imr.data.cache import SceneCache
from imr.data.dataset import scene_batches
from imr.model.anchors import HYPOTHESES
from imr.training.anchor_fit import anchor_end_errors, fit_hypotheses_to_scenes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fit-on", type=Path, required=True, help="the training split to fit a set on (an imr prep cache)")
    ap.add_argument("--cache", type=Path, nargs="+", required=True, help="splits to score both sets on")
    ap.add_argument("--num", type=int, default=20, help="anchors (default 20, ETH/UCY's K)")
    ap.add_argument("--min-step", type=float, default=0.2, help="still-step floor, metres per step (default 0.2)")
    args = ap.parse_args()
    fitted = fit_hypotheses_to_scenes(SceneCache(args.fit_on), args.num, args.min_step)
    print(f"fitted on {args.fit_on}: " + " ".join(f"({s:.2f}, {t:.2f})" for s, t in fitted))
    print(f"| split | pedestrians | hand-set anchors minFDE{args.num} | fitted anchors minFDE{args.num} |")
    print("|---|---|---|---|")
    for cache in args.cache:
        scenes = SceneCache(cache)
        err = {name: np.concatenate([anchor_end_errors(b, h, args.num, args.min_step) for b in scene_batches(scenes, 64)])
               for name, h in (("hand", HYPOTHESES), ("fitted", fitted))}
        print(f"| {cache} | {len(err['hand'])} | {err['hand'].mean():.3f} | {err['fitted'].mean():.3f} |")


if __name__ == "__main__":
    main()
