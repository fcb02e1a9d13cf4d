"""The pipeline's stages, each reusable by its done-marker (`imr.pipeline.markers`).

`synth_split` (synthetic scenarios) -> `prep_split` (scene cache) -> `train_stage` (a
training run folder, resumed when killed) -> `predict_stage` (a predictions file) ->
`load_val_truth` (what `imr.evaluation.evaluate.evaluate` scores against). `imr demo` and the
experiments compose them.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from pathlib import Path

from imr.config import to_dict
from imr.data.cache import SceneCache, prep
from imr.data.synth import generate_dataset, scenario_id
from imr.evaluation.evaluate import load_ground_truth
from imr.inference.checkpoint import model_or_load, safe_torch_load
from imr.inference.oracle import predict_oracle
from imr.inference.predict import open_scenes, predict
from imr.inference.predictions import read_predictions
from imr.paths import REPO_ROOT
from imr.pipeline.machine import code_version
from imr.pipeline.markers import done, read_marker, stage_key, write_marker
from imr.training.train import CHECKPOINT_DIR, LAST_CKPT, SavedCheckpointFields, train


KEY_NEUTRAL_FIELDS: dict[tuple[str, str], object] = {
    ("model", "world_frames"): "agent", ("model", "refine"): "absolute",
    ("loss", "world_warmup_steps"): 0, ("model", "step_unit"): "metre",
    ("model", "step_unit_floor"): 0.2, ("loss", "world_from_iteration"): 0,
    ("model", "anchor_query"): False, ("model", "displacement_basis"): 0,
    ("model", "anchor_hypotheses"): [],  # as `imr.config.to_dict` writes the empty tuple
    ("data", "mirror"): False, ("data", "reverse"): False,
    ("model", "recompute_keep_inner"): 0,
}
"""Config fields added after runs were keyed, each at the value that reproduces the code
before it: left out of a training key at that value (`train_key`), so finished and half-done
runs (resumable across sessions) keep their keys when a field is added."""

UNKEYED_TRAINER_FIELDS = ("enable_progress_bar", "keep_epoch_checkpoints")
"""Trainer fields never in a training key: how progress looks and which epochs' checkpoints are
kept do not change what a run learns."""


def train_key(run_cfg, train_marker: dict, val_marker: dict) -> str:
    """The key of a training run: its settings (not `UNKEYED_TRAINER_FIELDS`; not the
    `KEY_NEUTRAL_FIELDS` at their neutral values) and the markers of its data."""
    settings = to_dict(run_cfg)
    for name in UNKEYED_TRAINER_FIELDS:
        settings["trainer"].pop(name, None)
    for (section, name), neutral in KEY_NEUTRAL_FIELDS.items():
        if settings.get(section, {}).get(name, neutral) == neutral:
            settings.get(section, {}).pop(name, None)
    return stage_key("train", settings, train_marker, val_marker)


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
    key = stage_key("synth", num, seed, offset)
    if (m := done(out, key)) is not None:
        return m, True
    m = read_marker(out)
    if out.exists() and (m is None or m.get("key") != key):
        shutil.rmtree(out)  # another split's scenarios (or unknown content): start over
    out.mkdir(parents=True, exist_ok=True)
    write_marker(out, {"key": key, "done": False})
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
    return write_marker(out, info), False


def prep_split(raw: Path, raw_marker: dict, out: Path, workers: int, progress: bool) -> tuple[dict, bool]:
    """Scene cache of the synthetic folder ``raw`` at ``out``: (marker, reused)."""
    key = stage_key("prep", raw_marker)
    if (m := done(out, key)) is not None and (out / "index.json").is_file():
        return m, True
    m = read_marker(out)
    if out.exists() and (m is None or m.get("key") != key):
        shutil.rmtree(out)  # built from other scenarios
    out.mkdir(parents=True, exist_ok=True)
    write_marker(out, {"key": key, "done": False})
    summary = prep("synth", raw, out, workers=workers, progress=progress)
    if summary.num_failed:
        path, reason = summary.failures[0]
        raise RuntimeError(f"{summary.num_failed} scenarios could not be cached (first: {path}: {reason})")
    if summary.num_scenes != raw_marker["num_scenes"]:
        raise RuntimeError(f"{out}: {summary.num_scenes} scenes cached, {raw_marker['num_scenes']} expected")
    info = {"key": key, "done": True, "num_scenes": summary.num_scenes, "created": time.time()}
    return write_marker(out, info), False


def check_cache(path: Path, marker: dict) -> None:
    """The cache at ``path`` opens and holds the number of scenes its marker says."""
    n = len(SceneCache(path))
    if n != marker["num_scenes"]:
        raise RuntimeError(f"{path}: {n} scenes, {marker['num_scenes']} expected; delete it and rerun the demo")


def train_stage(run_cfg, out: Path, train_marker: dict, val_marker: dict) -> tuple[Path, dict, bool]:
    """Train ``run_cfg`` into ``out/train/<key>`` (resume a killed run): (run folder, marker, reused)."""
    for split, marker in (("train", train_marker), ("val", val_marker)):
        check_cache(Path(getattr(run_cfg.data, f"{split}_cache")), marker)
    key = train_key(run_cfg, train_marker, val_marker)
    run_dir = (out / "train" / key).resolve()
    last = run_dir / CHECKPOINT_DIR / LAST_CKPT
    if (m := done(run_dir, key)) is not None and last.is_file():
        return run_dir, m, True
    resume = last.is_file()
    run_dir.mkdir(parents=True, exist_ok=True)
    write_marker(run_dir, {"key": key, "done": False})
    t0 = time.perf_counter()
    saved = SavedCheckpointFields()  # last.ckpt's clocks and step, without unpickling it again
    train(run_cfg, run_dir=None if resume else run_dir, resume=run_dir if resume else None, callbacks=[saved])
    seconds = time.perf_counter() - t0
    if not last.is_file():
        raise RuntimeError(f"training ended without {last}; see the Lightning output above")
    # nothing saved in this call: a run killed after its final checkpoint, before its marker
    ckpt = saved.fields or safe_torch_load(last)
    # the checkpoint's clocks span every resume (`imr.training.train.TrainClock`); this call's
    # own seconds only where the checkpoint predates them
    cpu = float(ckpt.get("train_cpu_seconds", math.nan))
    info = {"key": key, "done": True, "code": code_version(),  # what finished it (a resumed run may have begun on other code)
            "train_seconds": float(ckpt.get("train_seconds", seconds)),
            "train_cpu_seconds": None if math.isnan(cpu) else cpu, "resumed": resume,
            "global_step": int(ckpt.get("global_step", -1)), "epoch": int(ckpt.get("epoch", -1)),
            "checkpoint": str(last), "created": time.time()}
    return run_dir, write_marker(run_dir, info), False


def train_clocks(marker: dict) -> dict[str, float | None]:
    """``train_seconds`` (wall) and ``train_cpu_seconds`` of a `train_stage` marker, None where
    unknown: a marker written before the clocks spanned resumes holds a resumed run's last call
    only, and has no CPU figure."""
    spans_resumes = "train_cpu_seconds" in marker
    wall = marker["train_seconds"] if spans_resumes or not marker.get("resumed") else None
    return {"train_seconds": wall, "train_cpu_seconds": marker.get("train_cpu_seconds")}


def oracle_stage(raw: Path, raw_marker: dict, out_dir: Path, kind: str) -> tuple:
    """The route-sidecar oracle of ``kind`` on the scenario folders ``raw`` in
    ``out_dir/oracle_<kind>.parquet`` (reused if its marker matches). Returns ``(PredictionSet,
    path, reused)``."""
    path = out_dir / f"oracle_{kind}.parquet"
    key = stage_key("predict", "oracle", kind, raw_marker)
    if done(path, key) is not None and path.is_file():
        return read_predictions(path), path, True
    pset = predict_oracle(open_scenes(raw), path, 6, kind)
    write_marker(path, {"key": key, "done": True, "num_scenes": len(pset), "created": time.time()})
    return pset, path, False


def predict_stage(model, scenes, out_file: Path, key: str, batch_size: int, progress: bool,
                  source: str = "", mirror: bool = False):
    """Predictions of ``model`` on ``scenes`` in ``out_file`` (reused if its marker matches ``key``;
    ``mirror``: made on the mirror images, `imr.inference.predict.predict`). ``model``: the
    predictor, or the path of the checkpoint to load it from (`model_or_load`), loaded only when
    the predictions are not reused: unpickling a training checkpoint (weights and AdamW state,
    ~3100 tensors for a 0.1 M-parameter model) costs ~0.5 s, most of a rerun of the tiny experiments.

    Returns ``(PredictionSet, reused)``.
    """
    if done(out_file, key) is not None and out_file.is_file():
        return read_predictions(out_file), True
    model = model_or_load(model)
    out_file.parent.mkdir(parents=True, exist_ok=True)
    pset = predict(model, scenes, out_file, batch_size=batch_size, progress=progress, source=source, mirror=mirror)
    write_marker(out_file, {"key": key, "done": True, "num_scenes": len(pset), "created": time.time()})
    return pset, False


def load_val_truth(val_raw: Path) -> list:
    """``[(Scene, routes)]`` of every synthetic val scenario (read once, scored three times)."""
    return list(load_ground_truth(val_raw))


