"""Time one AdamW step over a config's parameters: the per-tensor loop, the multi-tensor
(foreach) form and the fused kernel `imr.training.optim.build_optimizer` picks, alternating,
in one process (docs/benchmarks.md, "AdamW"). From the repository root:

    .venv/bin/python scripts/bench_adamw.py --config configs/av2.yaml --threads 1
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from imr.model import IMR
from imr.training.optim import param_groups
from imr.training.run_config import load_run_config

FORMS = {"loop": {"foreach": False}, "foreach": {"foreach": True}, "fused": {"fused": True}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/av2.yaml")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=3, help="alternations of the three forms")
    ap.add_argument("--steps", type=int, default=5, help="timed steps per form and round")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = IMR(load_run_config(args.config).model)
    for p in model.parameters():
        p.grad = torch.randn_like(p)
    print(f"{args.config}: {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters, "
          f"{args.threads} thread(s)")
    times: dict[str, list[float]] = {name: [] for name in FORMS}
    for _ in range(args.rounds):
        for name, kw in FORMS.items():
            opt = torch.optim.AdamW(param_groups(model, 0.1), lr=1e-4, **kw)
            opt.step()  # state allocation outside the timing
            t0 = time.perf_counter()
            for _ in range(args.steps):
                opt.step()
            times[name].append((time.perf_counter() - t0) / args.steps * 1e3)
    for name, ms in times.items():
        print(f"{name:8s} median {statistics.median(ms):7.1f} ms a step  (rounds: "
              + ", ".join(f"{x:.1f}" for x in ms) + ")")


if __name__ == "__main__":
    main()
