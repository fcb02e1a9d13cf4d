"""Where the K worlds of trained checkpoints point, for the focal agent of synthetic val scenes:
the diagnosis behind docs/results.md ("Learning curve", why the paper form covers fewer routes).

For each checkpoint: the focal agents' minFDE6, the mean distance between the K end points
(spread), the mean lateral end offset |y| of the worlds (agent frame, x = heading at T_h - 1)
against the ground truth's, and the share of turning ground truths (|y| > TURN_M) that some
world follows to the same side by at least half the offset; then which world wins (lowest
ADE, last iteration) for left-turning, right-turning and straight focal futures, with the
winner's lateral and longitudinal end errors; then minFDE6 of every decoder iteration (focal
agents, and all agents with a whole future). From the repository root:

    .venv/bin/python scripts/world_directions.py --val DIR/work/medium/cache/val \
        DIR/work/medium/train/*/checkpoints/step=1200.ckpt

Inference only, float32, one thread; the first ``--scenes`` val scenes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from imr.data import dataset
from imr.data.cache import SceneCache
from imr.inference.checkpoint import load_model

TURN_M = 2.0
"""Lateral end offset (metres, agent frame) above which a ground-truth future counts as a turn."""


def world_directions(loc: torch.Tensor, batch) -> dict[str, float]:
    """Focal-agent statistics of the last-iteration worlds ``loc [B, A, K, T_f, 2]`` (agent frame)."""
    rows = torch.arange(batch.num_scenes)
    ok = batch.target_valid[rows, batch.focal_index].all(-1)  # [B] full future
    pred = loc[rows, batch.focal_index][ok]  # [n, K, T_f, 2]
    truth = batch.target[rows, batch.focal_index][ok]  # [n, T_f, 2]
    end, end_gt = pred[:, :, -1], truth[:, -1]  # [n, K, 2], [n, 2]
    fde = (end - end_gt[:, None]).norm(dim=-1)  # [n, K]
    spread = (end[:, :, None] - end[:, None]).norm(dim=-1).mean((1, 2))  # [n]
    turn = end_gt[:, 1].abs() > TURN_M
    same_side = (end[:, :, 1] * end_gt[:, None, 1].sign() > 0.5 * end_gt[:, None, 1].abs()).any(1)  # [n]
    return {
        "focal agents": int(ok.sum()), "minFDE6": float(fde.min(1).values.mean()),
        "spread": float(spread.mean()), "|y| worlds": float(end[..., 1].abs().mean()),
        "|y| truth": float(end_gt[:, 1].abs().mean()), "turning truths": int(turn.sum()),
        "turns followed": float(same_side[turn].float().mean()) if turn.any() else float("nan"),
    }


def winners(loc: torch.Tensor, batch) -> list[str]:
    """Per focal-future class: how often each world of ``loc [B, A, K, T_f, 2]`` wins (lowest
    ADE) and the winner's errors."""
    rows = torch.arange(batch.num_scenes)
    ok = batch.target_valid[rows, batch.focal_index].all(-1)
    pred, truth = loc[rows, batch.focal_index][ok], batch.target[rows, batch.focal_index][ok]
    win = (pred - truth[:, None]).norm(dim=-1).mean(-1).argmin(1)  # [n]
    end = pred[torch.arange(len(win)), win, -1]  # [n, 2] the winner's end point
    y = truth[:, -1, 1]
    lines = []
    for name, sel in (("left", y > TURN_M), ("right", y < -TURN_M), ("straight", y.abs() <= TURN_M)):
        counts = torch.bincount(win[sel], minlength=pred.shape[1]).tolist()
        err = (end[sel] - truth[sel, -1]).abs().mean(0)
        lines.append(f"  {name} ({int(sel.sum())}): winners per world {counts}, "
                     f"winner's lateral / longitudinal end error {float(err[1]):.2f} / {float(err[0]):.2f} m")
    return lines


def iterations(loc: torch.Tensor, batch) -> str:
    """minFDE6 of every decoder iteration of ``loc [I, B, A, K, T_f, 2]``: focal agents, and all
    agents with a whole future."""
    rows = torch.arange(batch.num_scenes)
    focal = batch.target_valid[rows, batch.focal_index].all(-1)
    every = batch.target_valid.all(-1) & batch.agent_mask
    cells = []
    for i, li in enumerate(loc):
        f = (li[rows, batch.focal_index][focal][:, :, -1]
             - batch.target[rows, batch.focal_index][focal][:, None, -1]).norm(dim=-1).min(1).values.mean()
        a = (li[every][:, :, -1] - batch.target[every][:, None, -1]).norm(dim=-1).min(1).values.mean()
        cells.append(f"iteration {i}: {float(f):.2f} / {float(a):.2f}")
    return "  minFDE6 focal / all agents, " + ", ".join(cells)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoints", nargs="+", type=Path)
    ap.add_argument("--val", type=Path, required=True, help="scene cache of the val split")
    ap.add_argument("--scenes", type=int, default=200, help="first N val scenes (default 200)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cache = SceneCache(args.val)
    batch = dataset.collate([cache[i] for i in range(min(args.scenes, len(cache)))])
    for ckpt in args.checkpoints:
        model = load_model(ckpt)
        with torch.no_grad():
            loc = model(batch).loc  # [I, B, A, K, T_f, 2] agent frame
        stats = world_directions(loc[-1], batch)
        print(f"{ckpt} (anchor {model.cfg.anchor}): " + ", ".join(
            f"{k} {v:.2f}" if isinstance(v, float) else f"{k} {v}" for k, v in stats.items()))
        print("\n".join(winners(loc[-1], batch)))
        print(iterations(loc, batch))


if __name__ == "__main__":
    main()
