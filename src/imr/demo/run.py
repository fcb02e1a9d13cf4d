"""`run_demo(cfg, out)`: the whole pipeline on the synthetic AV2 world, what ``make demo`` runs.

Stages (each prints a header on stderr and shows its own progress bar):

1. synth train / 2. synth val  `imr.data.synth.generate_dataset` into ``OUT/synth/{train,val}``
3. prep train / 4. prep val    `imr.data.cache.prep` into ``OUT/cache/{train,val}``
5. train                       `imr.training.train.train` of ``cfg.config`` into ``OUT/train/<key>``
6. predict IMR                 `imr.inference.predict.predict` with ``checkpoints/last.ckpt`` on the val cache
7. predict baselines           constant velocity (K=1), the 6-hypothesis constant turn rate and lane following
8. predict oracle              `imr.inference.oracle` from the val route sidecars (the limit row)
9. evaluate                    `imr.evaluation.evaluate.evaluate` (multi + single + synthetic +
                               plausibility) -> ``OUT/metrics.json``
10. gallery                    `imr.viz.scene.draw_scene` panels IMR | constant velocity -> ``OUT/figures``
11. report                     ``OUT/report.md`` (`imr.demo.report`)

Each stage is one of `imr.pipeline.stages`. Reuse (decision): every stage output carries a marker (`imr.pipeline.markers`) ``.demo-done.json`` (beside a file:
``<file>.demo-done.json``) holding a *key*, a hash of the stage's parameters and of the markers
of its inputs. A stage whose marker key matches is skipped, so a second run only re-evaluates
and rewrites the report. A changed parameter changes the key and the stage (and everything
after it) is redone; a stage that was killed resumes (synth regenerates from the first missing
scenario, prep reuses its finished shards, training resumes from ``last.ckpt``). The training
run folder is named by its key, so runs of different configs never overwrite each other.

The model evaluated is ``last.ckpt`` (the end of training), not ``best.ckpt``: best.ckpt is
picked on the same val set, which would flatter IMR.
"""


from __future__ import annotations

import contextlib
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import torch

from imr.io import write_json
from imr.constants import AV2_NUM_FUTURE
from imr.demo.config import DemoConfig, DemoError
from imr.demo.report import BASELINE_LABELS, ORACLE, DemoResult, draw_gallery, write_report
from imr.evaluation.evaluate import evaluate
from imr.inference.baselines import Baseline
from imr.inference.oracle import oracle_metrics
from imr.inference.checkpoint import load_model
from imr.inference.predict import num_future_of, open_scenes
from imr.pipeline.markers import stage_key
from imr.pipeline.stages import (
    load_val_truth, oracle_stage, predict_stage, prep_split, resolve_config_path, synth_split,
    train_stage,
)
from imr.training.run_config import RunConfig, load_run_config


@dataclass
class Stages:
    """Numbered stage headers on stderr; turns a stage's exception into a `DemoError`."""

    total: int
    log: Any = field(default_factory=lambda: sys.stderr)
    times: dict[str, tuple[float, bool]] = field(default_factory=dict)  # name -> (seconds, reused)
    n: int = 0

    @contextlib.contextmanager
    def __call__(self, name: str, what: str, hint: str) -> Iterator[dict]:
        self.n += 1
        tag = f"[demo {self.n}/{self.total}] {name}"
        print(f"\n{tag}: {what}", file=self.log, flush=True)
        state = {"reused": False}
        t0 = time.perf_counter()
        try:
            yield state
        except DemoError:
            raise
        except Exception as e:
            raise DemoError(f"stage {self.n}/{self.total} '{name}' failed: {type(e).__name__}: {e}\n"
                            f"  what to do: {hint}") from e
        dt = time.perf_counter() - t0
        self.times[name] = (dt, state["reused"])
        print(f"{tag}: {'reused' if state['reused'] else 'done'} in {dt:.1f} s", file=self.log, flush=True)




def train_config(cfg: DemoConfig, out: Path) -> RunConfig:
    """The demo's `RunConfig`: ``cfg.config`` on the demo caches, plus ``cfg.overrides``."""
    fixed = ["data.source=synth", f"data.train_cache={(out / 'cache' / 'train').resolve()}",
             f"data.val_cache={(out / 'cache' / 'val').resolve()}", f"run_root={(out / 'train').resolve()}"]
    quiet = [] if cfg.progress else ["trainer.enable_progress_bar=false"]
    return load_run_config(resolve_config_path(cfg.config), fixed + list(cfg.overrides) + quiet)


# --- the whole demo -----------------------------------------------------------------------


def run_demo(cfg: DemoConfig, out: str | os.PathLike, log=None) -> Path:
    """Run every stage into ``out`` (reusing finished ones); returns the path of ``report.md``.

    Raises `DemoError` naming the failed stage and what to do.
    """
    before = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        return _run_stages(cfg, Path(out), sys.stderr if log is None else log)
    finally:
        torch.set_num_threads(before)


def _run_stages(cfg: DemoConfig, out: Path, log) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    stage = Stages(total=11, log=log)
    again = f"fix the cause and rerun `imr demo --out {out}` (finished stages are reused)"
    raw = {s: out / "synth" / s for s in ("train", "val")}
    cache = {s: out / "cache" / s for s in ("train", "val")}
    synth_m, cache_m = {}, {}
    for split, num, offset in (("train", cfg.num_train, 0), ("val", cfg.num_val, cfg.val_offset)):
        with stage(f"synth {split}", f"{num} synthetic AV2 scenarios -> {raw[split]}",
                   f"check free disk space under {out}; {again}") as st:
            synth_m[split], st["reused"] = synth_split(raw[split], num, cfg.seed, offset, cfg.workers, cfg.progress)
    for split in ("train", "val"):
        with stage(f"prep {split}", f"{raw[split]} -> scene cache {cache[split]}",
                   f"delete {cache[split]} and {raw[split]}, then {again}") as st:
            cache_m[split], st["reused"] = prep_split(raw[split], synth_m[split], cache[split], cfg.workers, cfg.progress)

    with stage("train", f"{cfg.config} on {cfg.num_train} scenes",
               f"check {cfg.config} and the overrides {list(cfg.overrides)} (`imr train --help`); {again}") as st:
        run_cfg = train_config(cfg, out)
        run_dir, train_m, st["reused"] = train_stage(run_cfg, out, cache_m["train"], cache_m["val"])

    pred_dir = out / "predictions"
    preds, reused = {}, {}
    with stage("predict IMR", f"{run_dir / 'checkpoints/last.ckpt'} on {cache['val']}",
               f"delete {run_dir} to retrain; {again}") as st:
        val_scenes = open_scenes(cache["val"])
        ckpt = Path(train_m["checkpoint"])
        model = load_model(ckpt)
        preds["IMR"], st["reused"] = predict_stage(
            model, val_scenes, pred_dir / "imr.parquet", stage_key("predict", train_m, cache_m["val"]),
            cfg.predict_batch_size, cfg.progress, source=f"imr:{ckpt}")
    with stage("predict baselines", "constant velocity (K=1), constant turn rate and lane following (K=6)", again) as st:
        t_f, dt = num_future_of(val_scenes, AV2_NUM_FUTURE)
        for name, label in BASELINE_LABELS.items():
            base = Baseline(name, t_f, 6, dt)
            preds[label], reused[label] = predict_stage(
                base, val_scenes, pred_dir / f"{name}.parquet", stage_key("predict", repr(base), cache_m["val"]),
                cfg.predict_batch_size, cfg.progress)
        st["reused"] = all(reused.values())

    with stage("predict oracle", f"the route sidecars of {raw['val']} (the limit: joint top-6 "
               "combinations and each agent's own alternatives)", again) as st:
        oracle, reused_o = {}, []
        for kind in ("multi", "single"):
            oracle[kind], _, reused_k = oracle_stage(raw["val"], synth_m["val"], pred_dir, kind)
            reused_o.append(reused_k)
        st["reused"] = all(reused_o)

    with stage("evaluate", f"AV2 multi/single metrics + mode coverage + drivable area on {raw['val']}", again):
        truth = load_val_truth(raw["val"])
        metrics = {name: evaluate(p, truth, "both") for name, p in preds.items()}
        metrics[ORACLE] = oracle_metrics(evaluate(oracle["multi"], truth, "both"),
                                         evaluate(oracle["single"], truth, "single"))
        write_json(out / "metrics.json", metrics)

    with stage("gallery", f"{cfg.num_gallery} val scenes -> {out / 'figures'}", again) as st:
        figures, st["reused"] = draw_gallery(out / "figures", truth, preds, model, cfg.num_gallery,
                                             stage_key("gallery", train_m, cache_m["val"], cfg.num_gallery))

    with stage("report", f"{out / 'report.md'}", again):
        result = DemoResult(cfg=cfg, out=out, run_dir=run_dir, run_cfg=run_cfg, train=train_m,
                            metrics=metrics, figures=figures, stage_times=dict(stage.times),
                            total_seconds=time.perf_counter() - t_start, config_path=resolve_config_path(cfg.config))
        report = write_report(result)
    print(f"\nimr demo: finished in {time.perf_counter() - t_start:.1f} s -> {report}", file=log, flush=True)
    return report
