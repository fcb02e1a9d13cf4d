"""`Workspace`: the reusable sub-runs every experiment is built from (data, training, predictions, metrics).

Layout under ``DIR/work/<budget>/``::

    synth/{train,val}/        synthetic AV2 scenarios (`imr.pipeline.stages.synth_split`)
    cache/{train,val}/        their scene caches (`imr.pipeline.stages.prep_split`)
    train/<key>/              one training run per distinct RunConfig (`imr.pipeline.stages.train_stage`)
    predictions/<key>.parquet predictions of one model / baseline on one split
    predictions/<key>.metrics.json   its metrics (`imr.evaluation.evaluate.evaluate` or ETH/UCY's)
    eth_ucy/<scene>/...       ETH/UCY caches and runs (`imr.experiments.eth`)

Reuse (decision, the demo's): every sub-run output carries a marker whose key hashes its
parameters and the markers of its inputs (`imr.pipeline.stages`); a sub-run whose key matches is not
redone. The key of a training run is its whole resolved RunConfig, so experiments that train
the same configuration (the mode_world seeds of the loss ablation, the decoder ablation and the
ensemble) share one run. A second ``imr experiment`` only re-reads metrics and rewrites tables.

Models are scored from ``last.ckpt`` on the synthetic val split (no checkpoint selection on it).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import torch

from imr.constants import AV2_NUM_FUTURE
from imr.evaluation.evaluate import METRICS_VERSION, evaluate
from imr.experiments.budgets import Budget
from imr.inference.baselines import Baseline
from imr.io import write_json
from imr.inference.checkpoint import model_or_load
from imr.inference.predict import num_future_of, open_scenes, predict
from imr.inference.predictions import read_predictions
from imr.paths import REPO_ROOT
from imr.pipeline.markers import done, read_marker, stage_key, write_marker
from imr.inference.oracle import oracle_metrics
from imr.pipeline.stages import (
    load_val_truth, oracle_stage, predict_stage, prep_split, synth_split, train_stage,
)
from imr.training.run_config import load_run_config

SYNTH_CONFIG = REPO_ROOT / "configs" / "experiments" / "synth.yaml"
VAL_OFFSET = 1_000_000  # first synthetic val index (train uses 0..num_train-1), as the demo
CPU_TRAINER = (
    "trainer.accelerator=cpu", "trainer.devices=1", "trainer.strategy=auto", "trainer.precision='32'",
    "trainer.enable_progress_bar=false", "trainer.num_sanity_val_steps=0", "data.num_workers=0",
)


@dataclass
class TrainedRun:
    """One finished training run: its folder, marker (train_seconds, global_step, ...) and config."""

    run_dir: Path
    marker: dict
    run_cfg: Any
    label: str

    def checkpoint(self, which: str = "last") -> Path:
        """``checkpoints/last.ckpt`` or ``checkpoints/best.ckpt`` (falls back to last if no best)."""
        ckpt = self.run_dir / "checkpoints" / f"{which}.ckpt"
        return ckpt if ckpt.is_file() else self.run_dir / "checkpoints" / "last.ckpt"


@dataclass
class Workspace:
    """Sub-runs of one budget under ``root`` (= ``DIR/work/<budget>``); ``log`` gets progress lines."""

    root: Path
    budget: Budget
    log: TextIO = field(default_factory=lambda: sys.stderr)
    ledger: Path | None = None
    """the run ledger ETH/UCY runs are read from and recorded in (`imr.experiments.ledger`), or None"""
    recorded_only: bool = False
    """ETH/UCY: train nothing; report the runs ``ledger`` holds and leave the others out"""
    _synth: dict | None = None
    _truth: list | None = None

    def say(self, msg: str) -> None:
        print(f"[experiment {time.strftime('%H:%M:%S')}] {msg}", file=self.log, flush=True)

    # --- synthetic data ---------------------------------------------------------------------

    def synth(self) -> dict:
        """``{"raw": {split: Path}, "cache": {split: Path}, "marker": {split: dict}}``, built once."""
        if self._synth is not None:
            return self._synth

        b, out = self.budget, self.root
        raw = {s: out / "synth" / s for s in ("train", "val")}
        cache = {s: out / "cache" / s for s in ("train", "val")}
        markers = {}
        for split, num, offset in (("train", b.num_train, 0), ("val", b.num_val, VAL_OFFSET)):
            m, reused = synth_split(raw[split], num, 0, offset, b.workers, False)
            c, reused_c = prep_split(raw[split], m, cache[split], b.workers, False)
            markers[split] = c
            self.say(f"synth {split}: {num} scenes {'reused' if reused and reused_c else 'built'}")
        self._synth = {"raw": raw, "cache": cache, "marker": markers}
        return self._synth

    def truth(self) -> list:
        """``[(Scene, routes)]`` of the synthetic val split (scenario folders with their sidecars)."""
        if self._truth is None:
            self._truth = load_val_truth(self.synth()["raw"]["val"])
        return self._truth

    def synth_config(self, overrides: tuple[str, ...], seed: int):
        """The RunConfig of one synthetic run: configs/experiments/synth.yaml + budget + ``overrides``."""
        b, d = self.budget, self.synth()
        fixed = [
            "data.source=synth", f"data.train_cache={d['cache']['train'].resolve()}",
            f"data.val_cache={d['cache']['val'].resolve()}", f"run_root={(self.root / 'train').resolve()}",
            *CPU_TRAINER, "trainer.max_epochs=-1", f"trainer.max_steps={b.max_steps}",
            f"trainer.checkpoint_every_n_steps={b.max_steps}", f"trainer.limit_val_batches={b.val_batches}",
            f"data.batch_size={b.batch_size}", f"data.val_batch_size={b.predict_batch_size}",
            f"optim.lr={b.lr}", *b.model,
        ]
        return load_run_config(SYNTH_CONFIG, fixed + list(overrides) + [f"seed={seed}"])

    def train_synth(self, overrides: tuple[str, ...], seed: int, label: str) -> TrainedRun:
        """Train (or reuse) one synthetic run of ``overrides`` with ``seed``."""
        d = self.synth()
        return self.train(self.synth_config(overrides, seed), d["marker"]["train"], d["marker"]["val"], label)

    def train(self, run_cfg, train_marker: dict, val_marker: dict, label: str) -> TrainedRun:
        """Train ``run_cfg`` into ``run_root/<key>`` (resuming a killed run) unless it is finished."""
        self.say(f"train {label}: start")
        before = torch.get_num_threads()
        torch.set_num_threads(self.budget.threads)
        try:
            run_dir, marker, reused = train_stage(run_cfg, Path(run_cfg.run_root).parent, train_marker, val_marker)
        finally:
            torch.set_num_threads(before)
        self.say(f"train {label}: {'reused' if reused else 'done'} ({marker['train_seconds']:.0f} s, "
                 f"{marker['global_step']} steps) -> {run_dir}")
        return TrainedRun(run_dir, marker, run_cfg, label)

    # --- predictions and metrics ------------------------------------------------------------

    def predict(self, model, scenes, key: str, source: str = "", iterations: int | None = None,
                mirror: bool = False):
        """Predictions of ``model`` on ``scenes`` in ``predictions/<key>.parquet`` (reused by key;
        ``mirror``: made on the scenes' mirror images and reflected back). ``model``: a predictor,
        or a checkpoint path, loaded only if the predictions are not reused (`predict_stage`)."""
        path = self.prediction_path(key)
        before = torch.get_num_threads()
        torch.set_num_threads(self.budget.threads)
        try:
            if iterations is None:
                pset, _ = predict_stage(model, scenes, path, key, self.budget.predict_batch_size, False, source,
                                        mirror)
            else:
                pset = self._predict_iterations(model, scenes, path, key, iterations, source, mirror)
        finally:
            torch.set_num_threads(before)
        return pset, path

    def prediction_path(self, key: str) -> Path:
        """Where `predict` keeps the predictions of ``key``."""
        return self.root / "predictions" / f"{key}.parquet"

    def _predict_iterations(self, model, scenes, path: Path, key: str, iterations: int, source: str,
                            mirror: bool = False):
        if done(path, key) is not None and path.is_file():
            return read_predictions(path)
        pset = predict(model_or_load(model), scenes, path, batch_size=self.budget.predict_batch_size, iterations=iterations,
                       progress=False, source=source, mirror=mirror)
        write_marker(path, {"key": key, "done": True, "num_scenes": len(pset)})
        return pset

    def metrics(self, pred_path: Path, compute) -> dict:
        """``compute()`` cached in ``<pred>.metrics.json`` under the predictions' marker key and
        `METRICS_VERSION` (a cache written before the scorer changed is recomputed)."""
        key = (read_marker(pred_path) or {}).get("key")
        out = pred_path.with_name(pred_path.stem + ".metrics.json")
        if key is not None and out.is_file():
            cached = json.loads(out.read_text())
            if cached.get("key") == key and cached.get("version") == METRICS_VERSION:
                return cached["metrics"]
        result = compute()
        write_json(out, {"key": key, "version": METRICS_VERSION, "metrics": result})
        return result

    def model_metrics(self, run: TrainedRun, iterations: int | None = None,
                      model: Any = None) -> tuple[dict, Any, Path]:
        """Val-split predictions and `imr.evaluation.evaluate.evaluate` metrics of ``run``'s last.ckpt
        (``model``: that checkpoint already loaded, else it is loaded only if the predictions are new)."""
        d = self.synth()
        ckpt = run.checkpoint("last")
        key = stage_key("predict", run.marker, d["marker"]["val"], iterations)
        pset, path = self.predict(ckpt if model is None else model, open_scenes(d["cache"]["val"]), key,
                                  f"imr:{ckpt}", iterations)
        return self.metrics(path, lambda: evaluate(pset, self.truth(), "both")), pset, path

    def oracle_metrics(self) -> dict:
        """Val-split metrics of the route-sidecar oracle (`imr.pipeline.stages.oracle_stage`):
        multi-agent, coverage and plausibility from the joint top-K file, single-agent from the
        per-agent one (`imr.inference.oracle.oracle_metrics`)."""
        d = self.synth()
        out = {}
        for kind in ("multi", "single"):
            pset, path, _ = oracle_stage(d["raw"]["val"], d["marker"]["val"], self.root / "predictions", kind)
            out[kind] = self.metrics(path, lambda p=pset: evaluate(p, self.truth(), "both"))
        return oracle_metrics(out["multi"], out["single"])

    def baseline_metrics(self, name: str) -> tuple[dict, Any]:
        """Val-split metrics of the baseline ``name`` (constant_velocity, cv_multi or lane; K=6)."""
        d = self.synth()
        scenes = open_scenes(d["cache"]["val"])
        t_f, dt = num_future_of(scenes, AV2_NUM_FUTURE)
        base = Baseline(name, t_f, 6, dt)
        pset, path = self.predict(base, scenes, stage_key("predict", repr(base), d["marker"]["val"]))
        return self.metrics(path, lambda: evaluate(pset, self.truth(), "both")), pset
