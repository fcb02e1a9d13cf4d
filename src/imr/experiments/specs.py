"""The synthetic-world experiments: ``loss_ablation``, ``decoder_ablation``, ``ensemble``,
``anchor_ablation``.

Each one trains (or reuses) its runs in a `Workspace`, scores them on the synthetic val split
with `imr.evaluation.evaluate.evaluate` and returns an `ExperimentResult` (markdown sections, the JSON of
every number, and the figures it drew). Shared choices:

- every run of one budget sees the same data, steps and model size; only the switch under
  study (``loss.regression``, ``model.decoder``) and the seed change;
- the IMR default (``loss.regression=mode_world``, iterative decoder) is spelled the same way
  everywhere, so its seeds are trained once and shared by all three experiments;
- baselines: constant velocity (K = 1) and the 6-hypothesis constant turn rate (K = 6) of
  `imr.inference.baselines`, through the same predict / evaluate path.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
from threadpoolctl import threadpool_limits

from imr.data.dataset import scene_batches
from imr.evaluation.evaluate import evaluate
from imr.experiments.plots import iterations_plot, loss_figure
from imr.experiments.runner import Workspace
from imr.experiments.tables import (
    EXTRA_COLUMNS, EXTRA_HEADERS, MULTI_COLUMNS, SINGLE_COLUMNS, aggregate, flatten, markdown_table,
    single,
)
from imr.inference.checkpoint import load_model
from imr.inference.ensemble import ensemble
from imr.inference.predict import open_scenes
from imr.inference.predictions import read_predictions, write_predictions
from imr.pipeline.gallery import pick_gallery
from imr.pipeline.markers import done, read_marker, stage_key, write_marker

LOSSES = ("mode", "world", "mode_world")
IMR_DEFAULT = ("loss.regression=mode_world",)  # the shared spelling of the default run
PROPOSE_REFINE = IMR_DEFAULT + ("model.decoder=propose_refine",)
TRAJ_PATCH = IMR_DEFAULT + ("model.traj_patch=3",)  # configs/av2.yaml's re-encoder tokens
# The output forms compared by the anchor ablation and the learning curve (one spelling each):
PAPER_FORM = IMR_DEFAULT + ("model.anchor=none",)  # the heads emit agent-frame displacements, no anchors
BEST_PAPER_FORM = PAPER_FORM + ("model.world_frames=fan", "model.refine=offset", "loss.world_from_iteration=1",
                                "loss.w_mode=1.0")  # the best paper form measured (docs/results.md)
LANE_FORM = IMR_DEFAULT + ("model.anchor=lane",)  # road vehicles' worlds start on their lane-graph paths
RUN_COLUMNS = ("run/train_seconds", "run/steps")


@dataclass
class ExperimentResult:
    """What an experiment writes: markdown ``sections``, JSON ``data``, ``figures`` (paths)."""

    name: str
    sections: list[str] = field(default_factory=list)
    data: dict = field(default_factory=dict)
    figures: list[Path] = field(default_factory=list)


def with_run_info(metrics: dict, run) -> dict:
    """``metrics`` plus ``{"run": {"train_seconds", "steps"}}`` of the training run."""
    return metrics | {"run": {"train_seconds": float(run.marker["train_seconds"]),
                              "steps": float(run.marker["global_step"])}}


def baseline_rows(ws: Workspace) -> dict[str, dict]:
    """Table rows of the route-sidecar oracle (the limit) and the three hand-set baselines."""
    cv, _ = ws.baseline_metrics("constant_velocity")
    ctr, _ = ws.baseline_metrics("cv_multi")
    lane, _ = ws.baseline_metrics("lane")
    return {"oracle (sidecar routes, the limit)": single(ws.oracle_metrics()),
            "constant velocity (K=1)": single(cv), "constant turn rate (K=6)": single(ctr),
            "lane following (K=6)": single(lane)}


def metric_tables(rows: dict[str, dict], with_run: bool = True) -> list[str]:
    """The three standard tables (multi-agent, single-agent, coverage/collisions) of ``rows``."""
    extra = EXTRA_COLUMNS + (RUN_COLUMNS if with_run else ())
    return [
        "Multi-agent (scored + focal actors, K = 6 shared worlds):\n\n" + markdown_table(rows, MULTI_COLUMNS),
        "Single-agent (focal track, its own K = 6 modes):\n\n" + markdown_table(rows, SINGLE_COLUMNS),
        "Mode coverage of the synthetic route alternatives (end point within 2 m), share of "
        "(actor, world) pairs in a collision over all K worlds, drivable-area compliance of the "
        "scored road vehicles' worlds (p-weighted; ground truth in the last row's reference "
        "column), path length over displacement (1 = straight), change of direction per step (a "
        "wiggle is large), training time and steps:\n\n"
        + markdown_table(rows, extra, list(EXTRA_HEADERS + ("train s", "steps"))[: len(extra)]),
    ]


# --- 1. loss ablation ---------------------------------------------------------------------


def loss_ablation(ws: Workspace, out: Path, seeds: tuple[int, ...]) -> ExperimentResult:
    """loss.regression in {mode, world, mode_world}, iterative decoder, ``seeds`` each."""
    res = ExperimentResult("loss_ablation")
    per_loss, first_pset = {}, {}
    for loss in LOSSES:
        per_loss[loss] = []
        for s in seeds:
            run = ws.train_synth(_loss_overrides(loss), s, f"loss={loss} seed={s}")
            m, pset, _ = ws.model_metrics(run)
            per_loss[loss].append(with_run_info(m, run))
            first_pset.setdefault(loss, pset)
    rows = {f"IMR, L_{loss}": aggregate(per_loss[loss]) for loss in LOSSES} | baseline_rows(ws)
    res.sections += metric_tables(rows)
    res.data = {"rows": rows, "per_seed": per_loss, "seeds": list(seeds)}
    truth = ws.truth()
    idx = pick_gallery(truth, ws.budget.num_figure_scenes)
    res.figures.append(loss_figure(out / "loss_ablation_scenes.png", truth, idx,
                                   {f"L_{loss}": first_pset[loss] for loss in LOSSES},
                                   f"same val scenes, three regression losses (seed {seeds[0]}); "
                                   "purple dashes = the route alternatives the world could have taken"))
    return res


def _loss_overrides(loss: str) -> tuple[str, ...]:
    return IMR_DEFAULT if loss == "mode_world" else (f"loss.regression={loss}",)


# --- 2. decoder ablation ------------------------------------------------------------------


def forward_latency(model, scenes, batch_size: int, num_batches: int, iterations: int, repeats: int) -> float:
    """Median over ``repeats`` of the model's forward time, ms per scene, on the first
    ``num_batches`` batches of ``scenes`` (collated once; one untimed warm-up pass)."""
    batches = list(scene_batches(scenes, batch_size, batch_size * num_batches))
    n = sum(len(b.scenario_id) for b in batches)  # scenes timed
    model.eval()
    times = []
    with torch.inference_mode():
        for r in range(repeats + 1):
            t0 = time.perf_counter()
            for b in batches:
                model(b, iterations=iterations)
            if r:
                times.append(time.perf_counter() - t0)
    return 1000.0 * statistics.median(times) / n


def decoder_ablation(ws: Workspace, out: Path, seeds: tuple[int, ...]) -> ExperimentResult:
    """Iterative vs propose_refine (same encoder, loss, budget), the iterative decoder with
    3-step trajectory tokens (``model.traj_patch=3``, what configs/av2.yaml runs for speed),
    plus accuracy and latency vs the number of inference iterations of the seed-``seeds[0]``
    model of each."""
    res = ExperimentResult("decoder_ablation")
    variants = {"iterative": (IMR_DEFAULT, "IMR, iterative decoder"),
                "propose_refine": (PROPOSE_REFINE, "IMR, propose_refine decoder"),
                "iterative_patch3": (TRAJ_PATCH, "IMR, iterative decoder, 3-step trajectory tokens")}
    per, runs = {name: [] for name in variants}, {}
    for name, (ov, _) in variants.items():
        for s in seeds:
            run = ws.train_synth(ov, s, f"decoder={name} seed={s}")
            m, _, _ = ws.model_metrics(run)
            per[name].append(with_run_info(m, run))
            runs.setdefault(name, run)
    rows = {variants[k][1]: aggregate(v) for k, v in per.items()} | baseline_rows(ws)
    res.sections += metric_tables(rows)

    b = ws.budget
    scenes = open_scenes(ws.synth()["cache"]["val"])
    sweep = []
    before = torch.get_num_threads()
    torch.set_num_threads(b.threads)
    try:
        for name, run in runs.items():
            model = load_model(run.checkpoint("last"))
            for n in range(1, model.max_iterations + 1):
                m, _, _ = ws.model_metrics(run, iterations=n, model=model)  # loaded once, for its latency too
                lat = forward_latency(model, scenes, b.predict_batch_size, b.latency_batches, n, b.latency_repeats)
                sweep.append({"decoder": name, "iterations": n, "latency_ms": lat,
                              **{k.split("/")[-1]: v for k, v in _flat(m).items()
                                 if k in ("multi/avgBrierMinFDE6", "multi/avgMinFDE6", "single/minFDE6",
                                          "single/minADE6", "multi/avgMinFDE1")}})
    finally:
        torch.set_num_threads(before)
    header = ["decoder", "iterations", "avgBrierMinFDE6", "avgMinFDE6", "avgMinFDE1", "minFDE6", "minADE6",
              "latency ms/scene"]
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    for r in sweep:
        vals = [r["decoder"], str(r["iterations"])] + [f"{r.get(k, float('nan')):.3f}" for k in header[2:7]]
        lines.append("| " + " | ".join(vals + [f"{r['latency_ms']:.1f}"]) + " |")
    res.sections.append(f"Accuracy and forward latency vs decoder iterations run at inference (seed {seeds[0]}, "
                        f"latency = median of {b.latency_repeats} passes over {b.latency_batches} val batches of "
                        f"{b.predict_batch_size} scenes, CPU, {b.threads} thread):\n\n" + "\n".join(lines))
    it_rows = [r for r in sweep if r["decoder"] == "iterative"]
    res.figures.append(iterations_plot(out / "decoder_iterations.png", it_rows,
                                       ["avgBrierMinFDE6", "avgMinFDE6", "minFDE6"],
                                       f"iterative decoder, one model (seed {seeds[0]}): early exit after n iterations"))
    res.data = {"rows": rows, "per_seed": per, "iterations": sweep, "seeds": list(seeds)}
    return res


def _flat(m: dict) -> dict:
    return flatten(m)


# --- 3. ensemble --------------------------------------------------------------------------


def ensemble_experiment(ws: Workspace, out: Path, seeds: tuple[int, ...]) -> ExperimentResult:
    """Weighted k-means ensemble of the mode_world ``seeds`` vs their mean and the best member."""
    res = ExperimentResult("ensemble")
    members, psets, keys = [], [], []
    for s in seeds:
        run = ws.train_synth(IMR_DEFAULT, s, f"ensemble member seed={s}")
        m, pset, path = ws.model_metrics(run)
        members.append(with_run_info(m, run))
        psets.append(pset)
        keys.append(read_marker(path)["key"])
    rows = {}
    for mode in ("multi", "single"):
        key = stage_key("ensemble", mode, keys, "kmeans=batched")
        path = ws.root / "predictions" / f"ensemble_{mode}_{key}.parquet"
        if done(path, key) is None or not path.is_file():
            t0 = time.perf_counter()
            with threadpool_limits(1):  # one OpenMP thread for k-means on a busy CPU (docs/benchmarks.md)
                write_predictions(ensemble(psets, mode=mode, kmeans="batched"), path)
            write_marker(path, {"key": key, "done": True, "seconds": time.perf_counter() - t0})
        ens = read_predictions(path)
        m = ws.metrics(path, lambda: evaluate(ens, ws.truth(), "both"))
        rows[f"ensemble of {len(seeds)} ({mode}: k-means over {'worlds' if mode == 'multi' else 'each agent’s modes'})"] = single(m)
    best = min(range(len(members)), key=lambda i: members[i]["multi"]["avgBrierMinFDE6"])
    rows[f"members, mean ± std over {len(seeds)} seeds"] = aggregate(members)
    rows[f"best member (seed {seeds[best]}, picked on this same val split)"] = single(members[best])
    rows |= baseline_rows(ws)
    res.sections += metric_tables(rows, with_run=False)
    res.data = {"rows": rows, "members": members, "seeds": list(seeds), "best_member_seed": seeds[best]}
    return res


# --- 4. anchor ablation -------------------------------------------------------------------

ANCHORS: dict[str, tuple[str, tuple[str, ...]]] = {  # row name -> (table label, overrides)
    "none": ("IMR, anchor=none (paper form)", PAPER_FORM),
    "none_best": ("IMR, anchor=none, best recipe (turned worlds, offset refinement, world term from "
                  "iteration 1, w_mode 1)", BEST_PAPER_FORM),
    "kinematic": ("IMR, anchor=kinematic", IMR_DEFAULT),
    "lane": ("IMR, anchor=lane", LANE_FORM),
}


def anchor_ablation(ws: Workspace, out: Path, seeds: tuple[int, ...]) -> ExperimentResult:
    """The output form: ``model.anchor`` none (the paper form, plain and with the best recipe
    measured), kinematic (the CPU-budget default of configs/experiments/synth.yaml) and lane:
    what each is worth at this budget."""
    res = ExperimentResult("anchor_ablation")
    per = {}
    for name, (_, ov) in ANCHORS.items():
        per[name] = [with_run_info(ws.model_metrics(r)[0], r)
                     for r in (ws.train_synth(ov, s, f"anchor={name} seed={s}") for s in seeds)]
    rows = {ANCHORS[name][0]: aggregate(v) for name, v in per.items()}
    res.sections += metric_tables(rows | baseline_rows(ws))
    res.data = {"rows": rows, "per_seed": per, "seeds": list(seeds)}
    return res


SYNTH_EXPERIMENTS: dict[str, Callable] = {
    "loss_ablation": loss_ablation,
    "decoder_ablation": decoder_ablation,
    "ensemble": ensemble_experiment,
    "anchor_ablation": anchor_ablation,
}
