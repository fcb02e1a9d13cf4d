"""`run_demo(cfg, out)`: the whole pipeline on the synthetic AV2 world, what ``make demo`` runs.

Stages (each prints a header on stderr and shows its own progress bar):

1. synth train / 2. synth val  `imr.data.synth.generate_dataset` into ``OUT/synth/{train,val}``
3. prep train / 4. prep val    `imr.data.cache.prep` into ``OUT/cache/{train,val}``
5. train                       `imr.train.train` of ``cfg.config`` into ``OUT/train/<key>``
6. predict IMR                 `imr.predict.predict` with ``checkpoints/last.ckpt`` on the val cache
7. predict baselines           constant velocity (K=1) and the 6-hypothesis constant turn rate
8. evaluate                    `imr.evaluate.evaluate` (multi + single + synthetic) -> ``OUT/metrics.json``
9. gallery                     `imr.viz.draw_scene` panels IMR | constant velocity -> ``OUT/figures``
10. report                     ``OUT/report.md`` (`imr.demo_report`)

Reuse (decision): every stage output carries a marker ``.demo-done.json`` (beside a file:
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
import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator

MARKER = ".demo-done.json"
REPO_ROOT = Path(__file__).resolve().parents[2]
TINY_MODEL = (  # --quick: a model that takes a CPU step in well under a second
    "model.hidden_dim=16", "model.num_heads=2", "model.head_dim=8", "model.num_freq_bands=4",
    "model.ffn_ratio=2", "model.num_iterations=2", "model.num_layers_per_block=1", "model.num_agent_layers=1",
)


@dataclass(frozen=True)
class DemoConfig:
    """Every parameter of one demo run (the training hyperparameters live in ``config``)."""

    config: str = "configs/demo.yaml"
    """training RunConfig YAML; its data paths are replaced by the demo's caches (relative paths
    are looked up in the working directory, then in the repository)"""
    overrides: tuple[str, ...] = ()
    """extra ``key.sub=value`` overrides of the training config, applied last"""
    num_train: int = 800
    """synthetic training scenarios"""
    num_val: int = 200
    """synthetic validation scenarios (the ones scored in the report)"""
    seed: int = 0
    """synthetic dataset seed (same seed and indices, same bytes)"""
    val_offset: int = 1_000_000
    """index of the first validation scenario; train uses 0..num_train-1, so the splits are disjoint"""
    workers: int = 2
    """worker processes of synth and prep"""
    predict_batch_size: int = 16
    """scenes per batch when predicting"""
    num_gallery: int = 4
    """validation scenes drawn in the gallery (plus one decoder-refinement figure)"""
    threads: int = 0
    """torch intra-op threads while the demo runs (0 = torch's default, one per core); 1 is
    much faster on a machine whose cores are already busy (thread oversubscription)"""
    progress: bool = True
    """progress bars on stderr"""

    def __post_init__(self) -> None:
        if self.num_train < 1 or self.num_val < 1:
            raise ValueError(f"DemoConfig: num_train={self.num_train} and num_val={self.num_val} must be >= 1")
        if self.val_offset < self.num_train:
            raise ValueError(f"DemoConfig: val_offset={self.val_offset} overlaps the training indices 0..{self.num_train - 1}")
        if self.workers < 1 or self.predict_batch_size < 1 or self.num_gallery < 0 or self.threads < 0:
            raise ValueError("DemoConfig: workers and predict_batch_size must be >= 1, num_gallery and threads >= 0")


# --quick: a few scenes and a few training steps of a tiny model (what tests/test_demo.py runs)
QUICK = DemoConfig(
    num_train=6, num_val=3, num_gallery=2, predict_batch_size=4, threads=1,
    overrides=TINY_MODEL + (
        "trainer.max_epochs=1", "trainer.max_steps=3", "trainer.limit_val_batches=1", "trainer.val_check_interval=1.0",
        "trainer.num_sanity_val_steps=0", "trainer.accelerator=cpu", "trainer.devices=1",
        "trainer.log_every_n_steps=1", "data.batch_size=2", "data.val_batch_size=2", "data.num_workers=0",
    ),
)


class DemoError(RuntimeError):
    """A demo stage failed; the message names the stage, the cause and what to do."""


# --- markers and stages -------------------------------------------------------------------


def _key(*parts: Any) -> str:
    """A short stable hash of JSON-able ``parts``."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _marker_path(path: Path) -> Path:
    return path / MARKER if path.is_dir() or not path.suffix else path.with_name(path.name + MARKER)


def read_marker(path: Path) -> dict | None:
    """The marker of the stage output ``path`` (a folder or a file), or None."""
    try:
        return json.loads(_marker_path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _write_marker(path: Path, info: dict) -> dict:
    marker = _marker_path(path)
    marker.parent.mkdir(parents=True, exist_ok=True)
    tmp = marker.with_name(f".{marker.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(info, indent=1, sort_keys=True))
    os.replace(tmp, marker)
    return info


def _done(path: Path, key: str) -> dict | None:
    """The marker of ``path`` if it is finished with ``key``."""
    m = read_marker(path)
    return m if m is not None and m.get("key") == key and m.get("done") else None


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


def resolve_config_path(config: str | os.PathLike) -> Path:
    """``config`` as given if it exists, else relative to the repository; error if neither."""
    path = Path(config)
    for cand in (path, REPO_ROOT / path):
        if cand.is_file():
            return cand.resolve()
    raise FileNotFoundError(f"{config}: training config not found (looked in {Path.cwd()} and {REPO_ROOT}); "
                            "give an existing RunConfig YAML with --config")


# --- stages -------------------------------------------------------------------------------


def synth_split(out: Path, num: int, seed: int, offset: int, workers: int, progress: bool) -> tuple[dict, bool]:
    """Synthetic scenarios ``offset .. offset + num - 1`` of dataset ``seed`` in ``out``: (marker, reused).

    A killed run continues from its first missing scenario.
    """
    from imr.data.synth import generate_dataset, scenario_id

    key = _key("synth", num, seed, offset)
    if (m := _done(out, key)) is not None:
        return m, True
    m = read_marker(out)
    if out.exists() and (m is None or m.get("key") != key):
        shutil.rmtree(out)  # another split's scenarios (or unknown content): start over
    out.mkdir(parents=True, exist_ok=True)
    _write_marker(out, {"key": key, "done": False})
    for tmp in out.glob(".*"):  # temp folders of scenarios that a kill interrupted
        if tmp.is_dir():
            shutil.rmtree(tmp)
    ids = [scenario_id(seed, offset + k) for k in range(num)]
    have = lambda sid: (out / sid / f"scenario_{sid}.parquet").is_file()  # noqa: E731
    first = next((k for k, sid in enumerate(ids) if not have(sid)), num)
    if first < num:
        generate_dataset(out, num - first, seed, workers=workers, index_offset=offset + first, progress=progress)
    missing = [sid for sid in ids if not have(sid)]
    if missing:
        raise RuntimeError(f"{out}: {len(missing)} scenarios missing after generation (first: {missing[0]})")
    info = {"key": key, "done": True, "num_scenes": num, "seed": seed, "index_offset": offset, "created": time.time()}
    return _write_marker(out, info), False


def prep_split(raw: Path, raw_marker: dict, out: Path, workers: int, progress: bool) -> tuple[dict, bool]:
    """Scene cache of the synthetic folder ``raw`` at ``out``: (marker, reused)."""
    from imr.data.cache import prep

    key = _key("prep", raw_marker)
    if (m := _done(out, key)) is not None and (out / "index.json").is_file():
        return m, True
    m = read_marker(out)
    if out.exists() and (m is None or m.get("key") != key):
        shutil.rmtree(out)  # built from other scenarios
    out.mkdir(parents=True, exist_ok=True)
    _write_marker(out, {"key": key, "done": False})
    summary = prep("synth", raw, out, workers=workers, progress=progress)
    if summary.num_failed:
        path, reason = summary.failures[0]
        raise RuntimeError(f"{summary.num_failed} scenarios could not be cached (first: {path}: {reason})")
    if summary.num_scenes != raw_marker["num_scenes"]:
        raise RuntimeError(f"{out}: {summary.num_scenes} scenes cached, {raw_marker['num_scenes']} expected")
    info = {"key": key, "done": True, "num_scenes": summary.num_scenes, "created": time.time()}
    return _write_marker(out, info), False


def train_config(cfg: DemoConfig, out: Path):
    """The demo's `RunConfig`: ``cfg.config`` on the demo caches, plus ``cfg.overrides``."""
    from imr.train_config import load_run_config

    fixed = ["data.source=synth", f"data.train_cache={(out / 'cache' / 'train').resolve()}",
             f"data.val_cache={(out / 'cache' / 'val').resolve()}", f"run_root={(out / 'train').resolve()}"]
    quiet = [] if cfg.progress else ["trainer.enable_progress_bar=false"]
    return load_run_config(resolve_config_path(cfg.config), fixed + list(cfg.overrides) + quiet)


def _check_cache(path: Path, marker: dict) -> None:
    """The cache at ``path`` opens and holds the number of scenes its marker says."""
    from imr.data.cache import SceneCache

    n = len(SceneCache(path))
    if n != marker["num_scenes"]:
        raise RuntimeError(f"{path}: {n} scenes, {marker['num_scenes']} expected; delete it and rerun the demo")


def train_stage(run_cfg, out: Path, train_marker: dict, val_marker: dict) -> tuple[Path, dict, bool]:
    """Train ``run_cfg`` into ``out/train/<key>`` (resume a killed run): (run folder, marker, reused)."""
    from imr.checkpoint import safe_torch_load
    from imr.config import to_dict
    from imr.train import CHECKPOINT_DIR, LAST_CKPT, train

    for split, marker in (("train", train_marker), ("val", val_marker)):
        _check_cache(Path(getattr(run_cfg.data, f"{split}_cache")), marker)
    settings = to_dict(run_cfg)
    settings["trainer"].pop("enable_progress_bar", None)  # how it looks does not change what it learns
    key = _key("train", settings, train_marker, val_marker)
    run_dir = (out / "train" / key).resolve()
    last = run_dir / CHECKPOINT_DIR / LAST_CKPT
    if (m := _done(run_dir, key)) is not None and last.is_file():
        return run_dir, m, True
    resume = last.is_file()
    run_dir.mkdir(parents=True, exist_ok=True)
    _write_marker(run_dir, {"key": key, "done": False})
    t0 = time.perf_counter()
    train(run_cfg, run_dir=None if resume else run_dir, resume=run_dir if resume else None)
    seconds = time.perf_counter() - t0
    if not last.is_file():
        raise RuntimeError(f"training ended without {last}; see the Lightning output above")
    ckpt = safe_torch_load(last)
    info = {"key": key, "done": True, "train_seconds": seconds, "resumed": resume,
            "global_step": int(ckpt.get("global_step", -1)), "epoch": int(ckpt.get("epoch", -1)),
            "checkpoint": str(last), "created": time.time()}
    return run_dir, _write_marker(run_dir, info), False


def predict_stage(model, scenes, out_file: Path, key: str, batch_size: int, progress: bool,
                  source: str = ""):
    """Predictions of ``model`` on ``scenes`` in ``out_file`` (reused if its marker matches ``key``).

    Returns ``(PredictionSet, reused)``.
    """
    from imr.predict import predict
    from imr.predictions import read_predictions

    if _done(out_file, key) is not None and out_file.is_file():
        return read_predictions(out_file), True
    out_file.parent.mkdir(parents=True, exist_ok=True)
    pset = predict(model, scenes, out_file, batch_size=batch_size, progress=progress, source=source)
    _write_marker(out_file, {"key": key, "done": True, "num_scenes": len(pset), "created": time.time()})
    return pset, False


def load_val_truth(val_raw: Path) -> list:
    """``[(Scene, routes)]`` of every synthetic val scenario (read once, scored three times)."""
    from imr.evaluate import load_ground_truth

    return list(load_ground_truth(val_raw))


# --- the whole demo -----------------------------------------------------------------------


def run_demo(cfg: DemoConfig, out: str | os.PathLike, log=None) -> Path:
    """Run every stage into ``out`` (reusing finished ones); returns the path of ``report.md``.

    Raises `DemoError` naming the failed stage and what to do.
    """
    import torch

    before = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        return _run_stages(cfg, Path(out), sys.stderr if log is None else log)
    finally:
        torch.set_num_threads(before)


def _run_stages(cfg: DemoConfig, out: Path, log) -> Path:
    from imr.demo_report import DemoResult, write_report

    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    stage = Stages(total=10, log=log)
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

    from imr.predict import num_future_of, open_scenes

    pred_dir = out / "predictions"
    preds, reused = {}, {}
    with stage("predict IMR", f"{run_dir / 'checkpoints/last.ckpt'} on {cache['val']}",
               f"delete {run_dir} to retrain; {again}") as st:
        from imr.checkpoint import load_model

        val_scenes = open_scenes(cache["val"])
        ckpt = Path(train_m["checkpoint"])
        model = load_model(ckpt)
        preds["IMR"], st["reused"] = predict_stage(
            model, val_scenes, pred_dir / "imr.parquet", _key("predict", train_m, cache_m["val"]),
            cfg.predict_batch_size, cfg.progress, source=f"imr:{ckpt}")
    with stage("predict baselines", "constant velocity (K=1) and constant turn rate (K=6)", again) as st:
        from imr.baselines import Baseline
        from imr.constants import AV2_NUM_FUTURE

        t_f, dt = num_future_of(val_scenes, AV2_NUM_FUTURE)
        for name, label in (("constant_velocity", "constant velocity"), ("cv_multi", "constant turn rate")):
            base = Baseline(name, t_f, 6, dt)
            preds[label], reused[label] = predict_stage(
                base, val_scenes, pred_dir / f"{name}.parquet", _key("predict", repr(base), cache_m["val"]),
                cfg.predict_batch_size, cfg.progress)
        st["reused"] = all(reused.values())

    with stage("evaluate", f"AV2 multi/single metrics + mode coverage on {raw['val']}", again):
        from imr.evaluate import evaluate

        truth = load_val_truth(raw["val"])
        metrics = {name: evaluate(p, truth, "both") for name, p in preds.items()}
        _write_json(out / "metrics.json", metrics)

    with stage("gallery", f"{cfg.num_gallery} val scenes -> {out / 'figures'}", again) as st:
        from imr.demo_report import draw_gallery

        figures, st["reused"] = draw_gallery(out / "figures", truth, preds, model, cfg.num_gallery,
                                             _key("gallery", train_m, cache_m["val"], cfg.num_gallery))

    with stage("report", f"{out / 'report.md'}", again):
        result = DemoResult(cfg=cfg, out=out, run_dir=run_dir, run_cfg=run_cfg, train=train_m,
                            metrics=metrics, figures=figures, stage_times=dict(stage.times),
                            total_seconds=time.perf_counter() - t_start, config_path=resolve_config_path(cfg.config))
        report = write_report(result)
    print(f"\nimr demo: finished in {time.perf_counter() - t_start:.1f} s -> {report}", file=log, flush=True)
    return report


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True, default=float))
    os.replace(tmp, path)


def demo_config(quick: bool = False, **changes: Any) -> DemoConfig:
    """`DemoConfig` (or `QUICK` with ``quick``) with ``changes`` applied; ``overrides`` are appended."""
    base = QUICK if quick else DemoConfig()
    extra = tuple(changes.pop("overrides", ()) or ())
    return replace(base, overrides=base.overrides + extra, **{k: v for k, v in changes.items() if v is not None})


def describe(cfg: DemoConfig) -> dict:
    """``cfg`` as a plain dict (for the report)."""
    return asdict(cfg)
