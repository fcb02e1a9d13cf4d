"""``learning_curve``: val metrics against training steps and wall-clock, for the paper form, the
paper form with its worlds in turned frames (``world_frames: fan``), that form with QCNet-style
offset refinement, the world term on the refining iterations only and equal mode / world
weights (``refine``: the best paper form measured, docs/results.md), the kinematic-anchor form
of IMR and that form with lane anchors (``lane``: road vehicles' worlds start on their
lane-graph paths, `imr.model.lanes`), and the refine form with smooth displacements
(``smooth``: `imr.model.config.ModelConfig.displacement_basis`), with the oracle and the two
baselines as horizontal lines (and lane following in the reference table).

Each form trains once (``budget.max_steps``, cosine schedule over all of them) and keeps a
checkpoint every ``budget.curve_every`` steps (``trainer.keep_step_checkpoints``), each carrying
the training seconds spent so far; every checkpoint is scored on the synthetic val split like
any other model (predictions file + `imr.evaluation.evaluate`), all reused by key on a rerun.

The oracle-gap fraction of a metric is ``(constant turn rate - IMR) / (constant turn rate -
oracle)``: 0 = no better than the hand-set anchors, 1 = the limit of the synthetic world.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from imr.evaluation.evaluate import evaluate
from imr.experiments.budgets import CURVE_FORMS
from imr.experiments.plots import curve_plot
from imr.experiments.runner import TrainedRun, Workspace
from imr.io import write_json
from imr.experiments.specs import BEST_PAPER_FORM, IMR_DEFAULT, LANE_FORM, PAPER_FORM, ExperimentResult
from imr.experiments.tables import flatten
from imr.inference.checkpoint import model_from_checkpoint, safe_torch_load
from imr.inference.predict import open_scenes
from imr.pipeline.markers import stage_key

FORMS: dict[str, tuple[str, tuple[str, ...]]] = {  # --forms name -> (label, overrides)
    "paper": ("paper form (anchor none)", PAPER_FORM),
    "kinematic": ("kinematic anchors", IMR_DEFAULT),  # configs/experiments/synth.yaml's default
    "fan": ("paper form, worlds in turned frames (world_frames fan)",
            PAPER_FORM + ("model.world_frames=fan",)),
    "refine": ("paper form, turned worlds, offset refinement, world term from iteration 1, w_mode 1",
               BEST_PAPER_FORM),
    "lane": ("lane anchors (kinematic, road vehicles on their lane-graph paths)", LANE_FORM),
    "smooth": ("the refine form with each segment's displacements on 6 polynomials",
               BEST_PAPER_FORM + ("model.displacement_basis=6",)),
}
CURVE_COLUMNS = (
    ("multi/avgBrierMinFDE6", "avgBrierMinFDE6"), ("multi/avgMinFDE6", "avgMinFDE6"),
    ("multi/avgMinFDE1", "avgMinFDE1"), ("single/minFDE6", "minFDE6"),
    ("single/brier-minFDE6", "brier-minFDE6"), ("synthetic/mode_coverage", "coverage"),
    ("plausibility/dac_weighted", "DAC (p)"), ("plausibility/path_ratio", "path ratio"),
)
assert tuple(FORMS) == CURVE_FORMS, "imr.experiments.budgets.CURVE_FORMS lists FORMS' keys"
GAP_METRICS = ("single/minFDE6", "multi/avgMinFDE6")


def gap_fraction(model: float, anchors: float, oracle: float) -> float:
    """Share of the constant-turn-rate -> oracle gap that ``model`` closes (NaN if no gap)."""
    gap = anchors - oracle
    return (anchors - model) / gap if gap > 0 else float("nan")


def step_checkpoints(run: TrainedRun) -> list[tuple[int, Path]]:
    """``[(step, checkpoints/step=N.ckpt)]`` of ``run``, by step."""
    found = []
    for p in (run.run_dir / "checkpoints").glob("step=*.ckpt"):
        m = re.fullmatch(r"step=(\d+)\.ckpt", p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


def _cached_seconds(path: Path, key: str) -> float | None:
    """The ``train_seconds`` that `curve_points` wrote for ``key`` at ``path``, else None."""
    try:
        cached = json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    if cached.get("key") != key:
        return None
    seconds = cached.get("train_seconds")
    return float("nan") if seconds is None else float(seconds)  # NaN is written as null


def curve_points(ws: Workspace, run: TrainedRun) -> list[dict]:
    """One flattened metric dict per kept checkpoint of ``run`` (+ ``step``, ``train_seconds``)."""
    d = ws.synth()
    points = []
    for step, ckpt in step_checkpoints(run):
        key = stage_key("predict", run.marker, d["marker"]["val"], ckpt.name)
        clock = ws.prediction_path(key).with_suffix(".clock.json")  # its training seconds, read once
        seconds, model = _cached_seconds(clock, key), ckpt  # a path: loaded only if not reused
        if seconds is None:
            state = safe_torch_load(ckpt)  # once, for its clock and (unless reused) its predictions
            seconds = float(state.get("train_seconds", float("nan")))
            model = model_from_checkpoint(state, ckpt)
            write_json(clock, {"key": key, "train_seconds": seconds})
        pset, path = ws.predict(model, open_scenes(d["cache"]["val"]), key, f"imr:{ckpt}")
        metrics = ws.metrics(path, lambda p=pset: evaluate(p, ws.truth(), "both"))
        points.append(flatten(metrics) | {"step": step, "train_seconds": seconds})
    return points


def _row(point: dict, refs: dict[str, dict]) -> str:
    cells = [f"{point['step']}", f"{point['train_seconds'] / 60:.1f}"]
    cells += [f"{point.get(c, float('nan')):.3f}" for c, _ in CURVE_COLUMNS]
    for m in GAP_METRICS:
        cells.append(f"{gap_fraction(point[m], refs['anchors'][m], refs['oracle'][m]):.2f}")
    return "| " + " | ".join(cells) + " |"


def curve_table(points: list[dict], refs: dict[str, dict]) -> str:
    """Markdown table of `curve_points` ``points``, one row per checkpoint, with the gap closed
    between ``refs["anchors"]`` (constant turn rate) and ``refs["oracle"]``."""
    header = (["step", "train min"] + [h for _, h in CURVE_COLUMNS]
              + [f"gap closed, {m.split('/')[1]}" for m in GAP_METRICS])
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    return "\n".join(lines + [_row(p, refs) for p in points])


def train_form(ws: Workspace, form: str, seed: int) -> TrainedRun:
    """Train (or reuse) the learning-curve run of ``form`` (a key of `FORMS`). Separate
    processes may train the forms side by side (``imr experiment learning_curve --forms paper``
    and ``--forms kinematic``); a run with all the forms then reuses them."""
    b = ws.budget
    every = b.curve_every or max(1, b.max_steps // 4)
    label, overrides = FORMS[form]
    cfg = ws.synth_config(overrides + ("trainer.keep_step_checkpoints=true", "trainer.keep_epoch_checkpoints=false",
                                       f"trainer.checkpoint_every_n_steps={every}"), seed)  # scored: step=N only
    d = ws.synth()
    return ws.train(cfg, d["marker"]["train"], d["marker"]["val"], f"{label} seed={seed}")


def learning_curve(ws: Workspace, out: Path, seeds: tuple[int, ...]) -> ExperimentResult:
    """The budget's forms (``Budget.curve_forms``, ``--forms``), ``seeds[0]``, scored at every
    kept checkpoint; tables and one figure. Tables and curves are keyed by the forms' labels."""
    res = ExperimentResult("learning_curve")
    b = ws.budget
    every = b.curve_every or max(1, b.max_steps // 4)
    refs = {"oracle": flatten(ws.oracle_metrics()),
            "anchors": flatten(ws.baseline_metrics("cv_multi")[0]),
            "cv": flatten(ws.baseline_metrics("constant_velocity")[0])}
    base = {"oracle (sidecar routes, the limit)": refs["oracle"],
            "constant turn rate (K=6)": refs["anchors"], "constant velocity (K=1)": refs["cv"],
            "lane following (K=6)": flatten(ws.baseline_metrics("lane")[0])}
    curves = {}
    for form in b.curve_forms:
        label = FORMS[form][0]
        run = train_form(ws, form, seeds[0])
        curves[label] = curve_points(ws, run)
        res.sections.append(f"IMR, {label}, seed {seeds[0]} ({b.max_steps} steps of {b.batch_size} "
                            f"scenes on {b.num_train} scenes, val {b.num_val} scenes):\n\n"
                            + curve_table(curves[label], refs))
    ref_lines = ["| | " + " | ".join(h for _, h in CURVE_COLUMNS) + " |", "|---" * (len(CURVE_COLUMNS) + 1) + "|"]
    for name, flat in base.items():
        ref_lines.append(f"| {name} | " + " | ".join(f"{flat.get(c, float('nan')):.3f}" for c, _ in CURVE_COLUMNS) + " |")
    res.sections.append("References on the same val split:\n\n" + "\n".join(ref_lines))
    fig = curve_plot(out / "learning_curve.png", curves, refs,
                     [c for c, _ in CURVE_COLUMNS[:4]] + ["synthetic/mode_coverage", "plausibility/dac_weighted"])
    res.figures.append(fig)
    res.data = {"curves": curves, "references": base, "every": every, "seed": seeds[0]}
    return res
