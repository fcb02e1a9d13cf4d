"""The demo's gallery and ``report.md``: metrics side by side, training time, figures, commands, machine.

Metrics table (decision): rows are the AV2 metrics at K=6 and K=1; a predictor with fewer
worlds (constant velocity has one) fills the K=6 rows with its values at its own K, which is
what the metric gives when every one of its worlds is a candidate. Lower is better except for
mode coverage. The best value of each row is bold.
"""

from __future__ import annotations

import csv
import os
import shlex
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from imr.io import write_text
from imr.demo.config import DemoConfig, describe
from imr.inference.predict import iteration_path, predict
from imr.inference.predictions import read_predictions
from imr.pipeline.gallery import pick_gallery
from imr.pipeline.machine import machine_info
from imr.pipeline.markers import done, write_marker
from imr.training.run_config import RunConfig
from imr.viz.scene import crop_box, draw_scene, iterations_figure, save_figure

# (group, metric name without K, K of the row or None, higher is better (None: neither), meaning)
ROWS: tuple[tuple[str, str, int | None, bool | None, str], ...] = (
    ("multi", "avgBrierMinFDE", 6, False, "joint worlds: best-world mean FDE + (1 - p)^2 [m]"),
    ("multi", "avgMinFDE", 6, False, "joint worlds: best-world mean FDE [m]"),
    ("multi", "avgMinADE", 6, False, "joint worlds: best-world mean ADE [m]"),
    ("multi", "actorMR", 6, False, "scored actors with FDE > 2 m in the best world"),
    ("multi", "actorCR", 6, False, "scored actors colliding in the best world"),
    ("multi", "avgMinFDE", 1, False, "most likely world: mean FDE [m]"),
    ("multi", "avgMinADE", 1, False, "most likely world: mean ADE [m]"),
    ("multi", "collision_rate", None, False, "(actor, world) pairs within 1 m of another scored actor"),
    ("single", "brier-minFDE", 6, False, "focal agent: minFDE + (1 - p)^2 [m]"),
    ("single", "minFDE", 6, False, "focal agent: best-mode FDE [m]"),
    ("single", "minADE", 6, False, "focal agent: ADE of the best-FDE mode [m]"),
    ("single", "MR", 6, False, "focal agent: best-mode FDE > 2 m"),
    ("single", "minFDE", 1, False, "focal agent: most likely mode FDE [m]"),
    ("single", "minADE", 1, False, "focal agent: most likely mode ADE [m]"),
    ("synthetic", "mode_coverage", None, True, "true route alternatives some world ends within 2 m of"),
    ("synthetic", "mode_coverage_weighted", None, True, "the same, weighted by route probability"),
    ("plausibility", "dac_weighted", None, True, "road vehicles: worlds inside the drivable area (p-weighted)"),
    ("plausibility", "offroad_end_weighted", None, False, "road vehicles: world end points off it (p-weighted)"),
    ("plausibility", "path_ratio", None, None, "path length / displacement (1 = straight; compare with the truth's below)"),
    ("plausibility", "heading_change", None, None, "change of direction per step [deg] (a wiggle is large; the truth's below)"),
)
ORACLE = "oracle (limit)"
# `imr.inference.baselines` name -> the demo's row label, in table order
BASELINE_LABELS = {"constant_velocity": "constant velocity", "cv_multi": "constant turn rate", "lane": "lane following"}
"""The route-sidecar oracle's column (`imr.inference.oracle`): the limit, never bold."""
HEADLINE = (("multi", "avgBrierMinFDE", 6), ("multi", "avgMinFDE", 6), ("single", "minFDE", 6),
            ("multi", "avgMinFDE", 1), ("single", "minFDE", 1))


def metric_value(results: dict, group: str, name: str, k: int | None) -> float | None:
    """The value of one table row in ``evaluate`` results (K capped at the predictor's K)."""
    values = results.get(group, {})
    if k is None:
        return values.get(name)
    return values.get(f"{name}{min(k, int(results.get('num_worlds', k)))}")


def row_label(name: str, k: int | None) -> str:
    return name if k is None else f"{name}{k}"


def metrics_table(metrics: dict[str, dict]) -> str:
    """Markdown table: one row per metric, one column per predictor (in ``metrics`` order)."""
    names = list(metrics)
    head = "| metric | " + " | ".join(f"{n} (K={metrics[n]['num_worlds']})" for n in names) + " | meaning |"
    lines = [head, "|" + "---|" * (len(names) + 2)]
    for group, name, k, higher, meaning in ROWS:
        vals = [metric_value(metrics[n], group, name, k) for n in names]
        finite = [v for v, n in zip(vals, names) if v is not None and np.isfinite(v) and n != ORACLE]
        best = (max(finite) if higher else min(finite)) if finite and higher is not None else None
        cells = ["—" if v is None else (f"**{v:.3f}**" if v == best and len(finite) > 1 and n != ORACLE
                                         else f"{v:.3f}") for v, n in zip(vals, names)]
        arrow = {True: "↑", False: "↓", None: "·"}[higher]
        lines.append(f"| {group} {row_label(name, k)} {arrow} | " + " | ".join(cells) + f" | {meaning} |")
    return "\n".join(lines)


def verdict(metrics: dict[str, dict], model: str = "IMR", baseline: str = "constant velocity") -> str:
    """One sentence: does ``model`` beat ``baseline`` on the headline metrics (and mode coverage,
    higher is better), with the numbers."""
    parts, wins = [], 0
    for group, name, k in HEADLINE + (("synthetic", "mode_coverage", None),):
        a, b = metric_value(metrics[model], group, name, k), metric_value(metrics[baseline], group, name, k)
        if a is None or b is None:
            continue
        wins += (a > b) if group == "synthetic" else (a < b)
        parts.append(f"{group} {row_label(name, k)} {a:.3f} vs {b:.3f}")
    if not parts:
        return f"no common metrics between {model} and {baseline}"
    word = "beats" if wins == len(parts) else ("does not beat" if wins == 0 else "partly beats")
    return f"{model} {word} {baseline} (better on {wins} of {len(parts)} headline metrics): " + "; ".join(parts) + "."


def verdicts(metrics: dict[str, dict]) -> str:
    """The verdict against each baseline present, and the oracle-gap fractions."""
    lines = [verdict(metrics, baseline=b) for b in BASELINE_LABELS.values() if "IMR" in metrics and b in metrics]
    if {"IMR", "constant turn rate", ORACLE} <= set(metrics):
        gaps = []
        for group, name in (("single", "minFDE6"), ("multi", "avgMinFDE6")):
            m, a, o = (metrics[x].get(group, {}).get(name) for x in ("IMR", "constant turn rate", ORACLE))
            if None not in (m, a, o) and a > o:
                gaps.append(f"{group} {name} {(a - m) / (a - o):.2f}")
        if gaps:
            lines.append("Share of the gap from constant turn rate to the oracle that IMR closes: "
                         + "; ".join(gaps) + ".")
    return "\n\n".join(lines)


# --- gallery ------------------------------------------------------------------------------


def draw_gallery(fig_dir: Path, truth: list, preds: dict, model, n: int, key: str) -> tuple[list[Path], bool]:
    """``n`` PNGs, panels IMR | constant velocity on the same crop, plus one decoder-refinement
    figure; reused when their marker matches ``key``. Returns (paths, reused)."""
    m = done(fig_dir, key)
    if m is not None and all(Path(fig_dir / f).is_file() for f in m["figures"]):
        return [fig_dir / f for f in m["figures"]], True
    fig_dir.mkdir(parents=True, exist_ok=True)
    chosen = pick_gallery(truth, n)
    names = [p for p in ("IMR", "constant velocity") if p in preds]
    paths = []
    for i in chosen:
        scene = truth[i][0]
        sp = {p: preds[p].scene(scene.scenario_id) for p in names}
        box = crop_box(scene, sp[names[0]])
        fig = Figure(figsize=(6.0 * len(names), 6.3), layout="constrained")
        for j, p in enumerate(names):
            ax = fig.add_subplot(1, len(names), j + 1)
            draw_scene(ax, scene, sp[p], "multi", box=box, title=f"{p} (K={preds[p].num_worlds})", legend=j == 0)
        fig.suptitle(f"scenario {scene.scenario_id}", fontsize=10)
        path = fig_dir / f"{scene.scenario_id}.png"
        save_figure(fig, path)
        paths.append(path)
    if chosen and model is not None and getattr(model, "cfg", None) is not None:
        scene = truth[chosen[0]][0]
        tmp = fig_dir / ".refine" / "pred.parquet"
        predict(model, [scene], tmp, batch_size=1, progress=False, all_iterations=True)
        sets, it = [], 0
        while iteration_path(tmp, it).is_file():
            sets.append(read_predictions(iteration_path(tmp, it)))
            it += 1
        if len(sets) > 1:
            fig = iterations_figure(scene, [s.scene(scene.scenario_id) for s in sets], [s.iteration for s in sets])
            path = fig_dir / f"refinement_{scene.scenario_id}.png"
            save_figure(fig, path)
            paths.append(path)
    write_marker(fig_dir, {"key": key, "done": True, "figures": [p.name for p in paths]})
    return paths, False


def training_curves(run_dir: Path, path: Path) -> Path | None:
    """``train/loss`` and the validation FDEs against the step, from ``run_dir/csv/metrics.csv``.

    Returns ``path`` (a PNG), or None when the run logged nothing.
    """

    file = run_dir / "csv" / "metrics.csv"
    if not file.is_file():
        return None
    series: dict[str, list[tuple[int, float]]] = {}
    with open(file, newline="") as f:
        for row in csv.DictReader(f):
            for name in ("train/loss", "val/minFDE6", "val/avgMinFDE6", "val/minFDE1"):
                if row.get(name) and row.get("step"):
                    series.setdefault(name, []).append((int(float(row["step"])), float(row[name])))
    if "train/loss" not in series:
        return None
    fig = Figure(figsize=(10.0, 3.6), layout="constrained")
    ax = fig.add_subplot(1, 2, 1)
    step, loss = np.array(series["train/loss"]).T
    ax.plot(step, loss, lw=0.8, color="#1f5fbf")
    ax.set(xlabel="optimiser step", ylabel="train/loss", title="training loss")
    ax = fig.add_subplot(1, 2, 2)
    for name in ("val/minFDE6", "val/avgMinFDE6", "val/minFDE1"):
        if name in series:
            st, v = np.array(series[name]).T
            ax.plot(st, v, "o-", ms=3, lw=1, label=name)
    ax.set(xlabel="optimiser step", ylabel="m", title="validation")
    if ax.lines:
        ax.legend(fontsize=8)
    save_figure(fig, path)
    return path


# --- machine and report -------------------------------------------------------------------


@dataclass
class DemoResult:
    """Everything the report shows."""

    cfg: DemoConfig
    out: Path
    run_dir: Path
    run_cfg: RunConfig
    train: dict  # the training stage marker
    metrics: dict[str, dict]
    figures: list[Path]
    stage_times: dict[str, tuple[float, bool]]
    total_seconds: float
    config_path: Path


def _rel(path: Path) -> str:
    """``path`` relative to the working directory when it lies inside it, else absolute."""
    path = Path(path).resolve()
    try:
        return str(path.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def commands(r: DemoResult) -> str:
    """The stage-by-stage commands that reproduce the demo."""
    c, out = r.cfg, Path(_rel(r.out))
    q = shlex.quote
    sets = ["data.source=synth", f"data.train_cache={out / 'cache/train'}", f"data.val_cache={out / 'cache/val'}",
            *c.overrides]
    run = Path(_rel(r.run_dir))
    lines = [
        f"imr synth --out {out / 'synth/train'} --num {c.num_train} --seed {c.seed} --split-offset 0 --workers {c.workers}",
        f"imr synth --out {out / 'synth/val'} --num {c.num_val} --seed {c.seed} --split-offset {c.val_offset} --workers {c.workers}",
        f"imr prep --source synth --raw {out / 'synth/train'} --out {out / 'cache/train'} --workers {c.workers}",
        f"imr prep --source synth --raw {out / 'synth/val'} --out {out / 'cache/val'} --workers {c.workers}",
        f"imr train --config {q(c.config)} " + " ".join(f"--set {q(s)}" for s in sets) + f" --run-dir {run}",
        f"imr predict --ckpt {run / 'checkpoints/last.ckpt'} --data {out / 'cache/val'} --out {out / 'predictions/imr.parquet'}",
        f"imr predict --baseline constant_velocity --data {out / 'cache/val'} --out {out / 'predictions/constant_velocity.parquet'}",
        f"imr predict --baseline cv_multi --data {out / 'cache/val'} --out {out / 'predictions/cv_multi.parquet'}",
        f"imr predict --baseline lane --data {out / 'cache/val'} --out {out / 'predictions/lane.parquet'}",
        f"imr predict --baseline oracle --oracle multi --data {out / 'synth/val'} --out {out / 'predictions/oracle_multi.parquet'}",
        f"imr predict --baseline oracle --oracle single --data {out / 'synth/val'} --out {out / 'predictions/oracle_single.parquet'}",
        f"imr eval --pred {out / 'predictions/imr.parquet'} --data {out / 'synth/val'}",
        f"imr viz --pred {out / 'predictions/imr.parquet'} --data {out / 'synth/val'} --all {c.num_gallery} --out {out / 'figures/imr'}",
    ]
    return "\n".join(lines)


def write_report(r: DemoResult) -> Path:
    """Write ``out/report.md`` atomically; returns its path."""
    m, t = machine_info(), r.train
    first = next(iter(r.metrics.values()))
    quick = " (`--quick`: a tiny model trained for a few steps; the numbers only show that the pipeline runs)" \
        if r.cfg.num_train < 50 else ""
    tm = r.run_cfg.trainer
    stage_rows = "\n".join(f"| {name} | {sec:.1f} | {'reused' if reused else 'ran'} |"
                           for name, (sec, reused) in r.stage_times.items())
    curves = training_curves(r.run_dir, r.out / "figures" / "training.png")
    curves_md = f"\n![training curves]({os.path.relpath(curves, r.out)})\n" if curves else ""
    figs = "\n\n".join(f"![{p.stem}]({os.path.relpath(p, r.out)})" for p in r.figures) or "(no figures)"
    text = f"""# IMR demo on the synthetic AV2 world

{verdicts(r.metrics)}{quick}

Validation: {r.cfg.num_val} synthetic scenarios (seed {r.cfg.seed}, indices from {r.cfg.val_offset}),
{first.get('multi', {}).get('num_actors', '?')} scored actors, {first.get('single', {}).get('num_agents', '?')} focal agents,
{first.get('synthetic', {}).get('num_alternatives', '?')} ground-truth route alternatives; training: {r.cfg.num_train} scenarios.
Every predictor goes through the same `imr predict` → predictions file → `imr.evaluation.evaluate` path.

## Metrics

{metrics_table(r.metrics)}

Constant velocity has a single world, so its K=6 rows are its single-world values. Constant
turn rate (`cv_multi`) is the hand-set 6-hypothesis baseline of `imr.inference.baselines`; lane
following (`lane`) drives each road vehicle along its lane-graph paths under hand-set speed
profiles (`imr.model.lanes`), everyone else as constant turn rate. Ground-truth
collision rate (reference): {first.get('multi', {}).get('gt_collision_rate', float('nan')):.3f}.
The oracle (`imr predict --baseline oracle`) reads the synthetic world's route sidecar: its
multi-agent rows are the 6 most probable joint route combinations (independent agents), its
single-agent rows the focal agent's own alternatives; it is the limit, not a competitor.
Drivable area of the ground truth (reference): DAC {first.get('plausibility', {}).get('gt_dac', float('nan')):.3f},
path ratio {first.get('plausibility', {}).get('gt_path_ratio', float('nan')):.3f}, heading change
{first.get('plausibility', {}).get('gt_heading_change', float('nan')):.2f} degrees per step (the synthetic tracks carry
centimetre noise, which a slow agent's direction of travel magnifies).
All numbers: `metrics.json`.

## Training

- config: `{_rel(r.config_path)}`{' + overrides ' + ', '.join(f'`{o}`' for o in r.cfg.overrides) if r.cfg.overrides else ''}
- run folder: `{_rel(r.run_dir)}` (evaluated: `checkpoints/last.ckpt`; TensorBoard / CSV logs inside)
- {t['global_step']} optimiser steps, {t['epoch'] + 1} epochs (max_epochs={tm.max_epochs}, max_steps={tm.max_steps}),
  batch {r.run_cfg.data.batch_size}, model width {r.run_cfg.model.hidden_dim}, {r.run_cfg.model.num_iterations} decoder iterations
- **training time: {t['train_seconds']:.1f} s**{' (resumed from a killed run; this is the resumed part only)' if t.get('resumed') else ''}
{curves_md}
## Gallery

Blue: predicted worlds (opacity = probability; the focal agent's endpoints carry it), orange:
ground-truth future, green: history, red box: focal agent.

{figs}

## Reproduce

```bash
make demo          # = imr demo --out runs/demo; a second run reuses every finished stage
```

Stage by stage (what the demo does):

```bash
{commands(r)}
```

## Run

| stage | seconds | |
|---|---|---|
{stage_rows}

Total this run: {r.total_seconds:.1f} s.

Machine: {m['nproc']} usable CPU cores (nproc; {m['cpu_count']} in the machine), {m['cpu']}; GPU: {m['gpu']};
{m['os']}; Python {m['python']}, torch {m['torch']} ({m['torch_threads']} threads).

Demo parameters: `{describe(r.cfg)}`
"""
    path = r.out / "report.md"
    return write_text(path, text)


__all__ = ["DemoResult", "ORACLE", "ROWS", "draw_gallery", "metric_value", "metrics_table", "verdict", "write_report"]
