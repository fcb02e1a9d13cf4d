"""Score every kept step checkpoint of hand-started training runs the way `imr experiment
learning_curve` scores its own: the budget's synthetic val split, the same predict -> file ->
evaluate path, predictions and metrics reused by key, and the same table (with the gap closed
to the oracle against constant turn rate). For runs started with ``imr train --config ...``
beside an experiment (docs/results.md, "Turned world frames"). From the repository root:

    .venv/bin/python scripts/score_checkpoints.py --out /work/runs/exp2 --budget medium \\
        /work/runs/modeRM/run [--model-set world_frames=fan]

``--out`` is the experiment folder whose ``work/<budget>`` holds the val split (built if
missing, as the experiment would). ``--model-set NAME=VALUE`` writes a model field into a copy
of each checkpoint's stored config (under ``RUN/scored/checkpoints``) before scoring: for
weights trained by a patched worktree whose maths main now names by a config field; check
that the outputs agree first.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import yaml

from imr.experiments.budgets import get_budget
from imr.experiments.curve import curve_points, curve_table
from imr.experiments.runner import TrainedRun, Workspace
from imr.experiments.tables import flatten
from imr.inference.checkpoint import CONFIG_KEY, atomic_torch_save, safe_torch_load
from imr.model.config import ModelConfig


def patched_checkpoints(run_dir: Path, model_set: dict[str, object]) -> Path:
    """The run folder to score: ``run_dir`` itself, or ``run_dir/scored`` holding copies of its
    step checkpoints with ``model_set`` written into their stored model config."""
    if not model_set:
        return run_dir
    fields = ModelConfig.__dataclass_fields__
    unknown = sorted(set(model_set) - set(fields))
    if unknown:
        raise SystemExit(f"--model-set: {unknown} are not ModelConfig fields")
    dst = run_dir / "scored" / "checkpoints"
    dst.mkdir(parents=True, exist_ok=True)
    for ckpt in sorted((run_dir / "checkpoints").glob("step=*.ckpt")):
        if not (dst / ckpt.name).exists():
            c = safe_torch_load(ckpt)
            c[CONFIG_KEY]["model"].update(model_set)
            atomic_torch_save(c, dst / ckpt.name)
    return dst.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders (imr train --run-dir) with checkpoints/step=N.ckpt")
    ap.add_argument("--out", type=Path, required=True, help="experiment folder (imr experiment --out)")
    ap.add_argument("--budget", default="medium")
    ap.add_argument("--model-set", action="append", default=[], metavar="NAME=VALUE")
    args = ap.parse_args()
    if any("=" not in kv for kv in args.model_set):
        raise SystemExit("--model-set takes NAME=VALUE")
    model_set = {k: yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in args.model_set)}  # YAML scalars
    budget = get_budget(args.budget)
    ws = Workspace(args.out / "work" / budget.name, budget)
    refs = {"oracle": flatten(ws.oracle_metrics()), "anchors": flatten(ws.baseline_metrics("cv_multi")[0])}
    for run_dir in args.runs:
        scored = patched_checkpoints(run_dir.resolve(), model_set)
        # the predictions' key: the run folder and the fields written, like a run's marker key
        marker = {"key": f"hand:{run_dir.resolve()}:{sorted(model_set.items())}"}
        points = curve_points(ws, TrainedRun(scored, marker, None, str(run_dir)))
        print(f"\n{run_dir}" + (f" (model fields set: {model_set})" if model_set else "") + ":\n")
        print(curve_table(points, refs))


if __name__ == "__main__":
    main()
