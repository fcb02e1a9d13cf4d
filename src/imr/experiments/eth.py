"""``eth_ucy``: the ETH/UCY leave-one-out benchmark, K = 20, both test protocols.

For each scene of the budget: ``imr prep --source eth_ucy`` of ``<scene>/{train,val,test}``
(shared data, `imr.paths.shared_data_dir`; the peers' windows, `imr.data.eth_ucy`), one
training run per seed of ``configs/eth_ucy.yaml`` with the ETH/UCY essentials fixed (8
observed / 12 predicted steps, K = 20, no map) and the budget's steps, model size and
validation on top, predictions of ``best.ckpt`` on ``test/``. **Checkpoint selection
(decision): on val/ only** — ``best.ckpt`` is the checkpoint of the lowest val/minFDE20
(``trainer.monitor`` of the config) over the run's periodic validations of the held-out
scene's ``val/`` split; ``test/`` is read once, after training, and never chooses anything.

Scores (`imr.experiments.eth_metrics`): per pedestrian, pooled over the test pedestrians of
the protocol. Main table: ``minADE20`` at its own argmin (the peers' definition) / minFDE20;
second column the AV2-convention ADE (of the lowest-FDE mode); third the joint per-window
best-of-20 (Social-GAN's evaluation). Both protocols come from one test cache and one set of
predictions: the peers' (every pedestrian) and Social-GAN's (windows of >= 2 pedestrians);
``Budget.eth_protocol`` (``--protocol``) picks the headline table. The constant-velocity row
(K = 1, the reader's causal velocity) is scored on both.

Seeds (``Budget.eth_seeds`` or ``--seeds``): one run each; tables give the mean over seeds
(± the std with two or more) and the 95 % bootstrap interval over pedestrians (mean over
seeds of its endpoints); with two or more seeds, also their ensemble (each pedestrian's modes of
every seed merged into 20, `imr.experiments.eth_ensemble`) as its own row, and the ensemble of
every seed's two views (its predictions and its mirror TTA view) as another. Learning curves: the
val/minADE20 and val/minFDE20 the runs logged (``csv/metrics.csv``) against epochs. Every
sub-run (cache, training, predictions, metrics) is reused by the next invocation with the same
budget and ``--out``; with a run ledger (``--ledger``, `imr.experiments.ledger`) a finished run
is also reused where its folder is gone.

The published rows are read from the shared data README (not copied into the code).
"""

from __future__ import annotations

import csv
import json
import math
import re
import shutil
import time
from collections.abc import Callable
from pathlib import Path

from imr.config import apply_overrides, from_dict, load_yaml
from imr.constants import ETH_UCY_FREQ_HZ, ETH_UCY_NUM_FUTURE
from imr.data.cache import SceneCache, prep
from imr.experiments.eth_metrics import protocol_metrics
from imr.experiments.eth_report import add_sections
from imr.experiments.ledger import ledger_key, provenance, read_record, write_record
from imr.experiments.eth_ensemble import mirror_tta, seed_ensemble
from imr.experiments.runner import CPU_TRAINER, TrainedRun, Workspace
from imr.experiments.specs import ExperimentResult
from imr.inference.baselines import Baseline
from imr.paths import REPO_ROOT, shared_data_dir
from imr.io import write_text
from imr.pipeline.markers import done, read_marker, stage_key, write_marker
from imr.pipeline.stages import train_clocks, train_key
from imr.training.anchor_fit import fit_hypotheses_to_scenes
from imr.training.run_config import RunConfig

ETH_CONFIG = REPO_ROOT / "configs" / "eth_ucy.yaml"
# The protocol (8 -> 12 steps, K = 20, no map, selection on val/minFDE20) is configs/eth_ucy.yaml;
# these only pin what the runner relies on, whatever that file is edited to.
ETH_FIXED = ("data.source=eth_ucy", "model.num_modes=20", "model.use_map=false")
FIT_ANCHORS = "model.anchor_hypotheses=fit"
"""An override `eth_config` resolves: the kinematic anchors fitted to the scene's training
windows (`imr.training.anchor_fit`; the ``anchor=fitted`` ablation variant)."""
UNFITTED = "model.anchor_hypotheses=[]"


def eth_raw(ws: Workspace, scene: str, split: str) -> Path:
    """The raw folder of ``scene/split``: the shared data itself, or (``eth_max_rows``) copies of
    the first rows of every file under the workspace (never inside the repository)."""
    src = shared_data_dir() / "eth_ucy" / scene / split
    if not src.is_dir():
        raise FileNotFoundError(f"{src}: ETH/UCY split not found; set IMR_SHARED_DATA to the shared data folder")
    rows = ws.budget.eth_max_rows
    if rows is None:
        return src
    dst = ws.root / "eth_ucy" / "raw" / f"rows{rows}" / scene / split
    if not dst.is_dir():
        tmp = dst.with_name(f".{split}.tmp")
        tmp.mkdir(parents=True, exist_ok=True)
        for f in sorted(src.glob("*.txt")):
            lines = f.read_text().splitlines()[:rows]
            (tmp / f.name).write_text("\n".join(lines) + "\n")
        tmp.rename(dst)
    return dst


def eth_cache(ws: Workspace, scene: str, split: str) -> tuple[Path, dict]:
    """``imr prep --source eth_ucy`` of ``scene/split`` into the workspace: (cache, marker)."""
    raw = eth_raw(ws, scene, split)
    files = [(f.name, f.stat().st_size) for f in sorted(raw.glob("*.txt"))]
    key = stage_key("eth_prep", scene, split, ws.budget.eth_max_rows, files)
    out = ws.root / "eth_ucy" / "cache" / scene / split
    if (m := done(out, key)) is not None and (out / "index.json").is_file():
        return out, m
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    write_marker(out, {"key": key, "done": False})
    summary = prep("eth_ucy", raw, out, workers=ws.budget.workers, progress=False)
    if summary.num_failed:
        path, reason = summary.failures[0]
        raise RuntimeError(f"{raw}: {summary.num_failed} ETH/UCY files could not be cached (first: {path}: {reason})")
    return out, write_marker(out, {"key": key, "done": True, "num_scenes": summary.num_scenes})


def batches_per_epoch(ws: Workspace, train_cache: Path) -> int:
    """Training batches in one epoch of ``train_cache`` at the budget's batch size."""
    return max(1, math.ceil(len(SceneCache(train_cache)) / ws.budget.eth_batch_size))


def eth_config(ws: Workspace, scene: str, caches: dict[str, Path], seed: int = 0):
    """The RunConfig of the ``scene`` leave-one-out run with ``seed``."""
    b = ws.budget
    n_batches = batches_per_epoch(ws, caches["train"])
    steps = b.eth_max_steps if b.eth_epochs is None else b.eth_epochs * n_batches
    val_batches = "1.0" if b.eth_val_batches is None else str(b.eth_val_batches)
    fixed = [
        *ETH_FIXED, f"data.train_cache={caches['train'].resolve()}", f"data.val_cache={caches['val'].resolve()}",
        f"run_root={(ws.root / 'eth_ucy' / 'train').resolve()}", f"name=eth_ucy_{scene}", *CPU_TRAINER,
        "trainer.max_epochs=-1", f"trainer.max_steps={steps}",
        f"trainer.val_check_interval={min(b.eth_val_every, n_batches)}", "trainer.check_val_every_n_epoch=1",
        f"trainer.checkpoint_every_n_steps={steps}", f"trainer.limit_val_batches={val_batches}",
        f"data.batch_size={b.eth_batch_size}", f"data.val_batch_size={b.predict_batch_size}", f"optim.lr={b.lr}",
        *b.eth_model, *b.eth_overrides, f"seed={seed}",
    ]
    base = load_yaml(ETH_CONFIG)
    if FIT_ANCHORS in fixed:  # the scene's own anchors, fitted to its training windows
        plain = from_dict(RunConfig, apply_overrides(base, unfitted(fixed)))
        fitted = fitted_anchors(ws, caches["train"], plain.model.num_modes, plain.model.anchor_min_step)
        fixed = [f"model.anchor_hypotheses={json.dumps(fitted)}" if f == FIT_ANCHORS else f for f in fixed]
    return from_dict(RunConfig, apply_overrides(base, fixed))


def unfitted(overrides) -> list[str]:
    """``overrides`` with `FIT_ANCHORS` read as the empty set (for what the fit itself needs)."""
    return [UNFITTED if f == FIT_ANCHORS else f for f in overrides]


def fitted_anchors(ws: Workspace, train_cache: Path, num: int, min_step: float) -> list[list[float]]:
    """`imr.training.anchor_fit.fit_hypotheses_to_scenes` of ``train_cache``, kept in
    ``eth_ucy/anchors/<key>.json`` of the workspace (reused by the cache's marker key)."""
    key = stage_key("eth_anchor_fit", (read_marker(train_cache) or {}).get("key"), num, min_step)
    path = ws.root / "eth_ucy" / "anchors" / f"{key}.json"
    if done(path, key) is not None and path.is_file():
        return json.loads(path.read_text())["hypotheses"]
    fitted = [list(h) for h in fit_hypotheses_to_scenes(SceneCache(train_cache), num, min_step)]
    write_text(path, json.dumps({"hypotheses": fitted, "train_cache": str(train_cache)}, indent=1))
    write_marker(path, {"key": key, "done": True})
    ws.say(f"eth_ucy: {num} anchor hypotheses fitted to {train_cache} -> {path}")
    return fitted


def base_config_digest(overrides: tuple[str, ...]) -> str:
    """A short hash of the ETH/UCY run config that ``overrides`` make of `ETH_CONFIG` as it reads
    now (the YAML's values, not its comments): what a table's folder name alone cannot tell
    apart when the shipped config changes between two invocations of one command."""
    return stage_key("eth_base_config", apply_overrides(load_yaml(ETH_CONFIG), unfitted(list(overrides))))


def check_overrides(overrides: tuple[str, ...]) -> None:
    """Raise `imr.config.ConfigError` (a ValueError) naming the first override of an ablation
    variant that is not ``KEY=VALUE`` of a field of the ETH/UCY run config, before any work
    (`FIT_ANCHORS` checked as an empty set)."""
    from_dict(RunConfig, apply_overrides(load_yaml(ETH_CONFIG), unfitted(overrides)))


def published_rows(readme: Path) -> dict[str, dict[str, tuple[float, float]]]:
    """The ``method | eth | hotel | univ | zara1 | zara2 | avg`` rows of the shared data README."""
    rows = {}
    pat = re.compile(r"^\|\s*([^|]+?)\s*\|" + r"\s*([\d.]+)/([\d.]+)\s*\|" * 6 + r"\s*$")
    names = ("eth", "hotel", "univ", "zara1", "zara2", "avg")
    for line in readme.read_text().splitlines():
        m = pat.match(line)
        if m:
            v = list(map(float, m.groups()[1:]))
            rows[m.group(1)] = {n: (v[2 * i], v[2 * i + 1]) for i, n in enumerate(names)}
    return rows


def learning_curve(run_dir: Path, steps_per_epoch: int) -> list[dict[str, float]]:
    """``[{"epoch", "step", "minADE20", "minFDE20"}]``: the validations ``run_dir/csv/metrics.csv`` logged."""
    path = run_dir / "csv" / "metrics.csv"
    if not path.is_file():
        return []
    rows = []
    with path.open() as f:
        for r in csv.DictReader(f):
            ade, fde = r.get("val/minADE20") or "", r.get("val/minFDE20") or ""
            if ade and fde and r.get("step"):
                step = int(float(r["step"])) + 1  # Lightning logs the 0-based step of the last batch
                rows.append({"epoch": step / steps_per_epoch, "step": step, "minADE20": float(ade), "minFDE20": float(fde)})
    return rows


def run_predictions(ws: Workspace, run: TrainedRun, markers: dict, test: SceneCache, mirror: bool = False):
    """(PredictionSet, path) of ``run``'s best.ckpt on the test split (reused by key); ``mirror``:
    on the test windows' mirror images, reflected back (the second view of `mirror_tta`)."""
    ckpt = run.checkpoint("best")  # selected on this split's val/ only (trainer.monitor)
    key = stage_key("predict", run.marker, markers["test"], ckpt.name, *(["mirror"] if mirror else []))
    return ws.predict(ckpt, test, key, f"imr:{ckpt}", mirror=mirror)


def finished_run_predictions(ws: Workspace, cfg, markers: dict, test: SceneCache, mirror: bool = False) -> Path | None:
    """The test predictions of the run of ``cfg`` if its finished folder is in this workspace
    (reused, or predicted from its best.ckpt), else None: a ledger run's files for the ensemble."""
    key = train_key(cfg, markers["train"], markers["val"])
    run_dir = Path(cfg.run_root) / key  # where `Workspace.train` puts it
    if (marker := done(run_dir, key)) is None:
        return None
    return run_predictions(ws, TrainedRun(run_dir, marker, cfg, ""), markers, test, mirror)[1]


def _views(plain: Callable[[], Path | None], mirrored: Callable[[], Path | None]) -> tuple[Path, Path] | None:
    """Both test prediction files of a run (`mirror_tta`), or None if its folder is not here."""
    if (p := plain()) is None or (m := mirrored()) is None:
        return None
    return p, m


def scene_runs(ws: Workspace, scene: str, seeds: tuple[int, ...], with_views: bool = True) -> dict:
    """Caches, training runs (one per seed), test metrics of IMR and constant velocity for ``scene``.
    With ``ws.recorded_only`` only the seeds the ledger holds (``runs`` may be empty).
    ``with_views``: also the seed ensembles (of the runs, of both views of each) and each run's
    mirror TTA (`imr.experiments.eth_ensemble`)."""
    b = ws.budget
    caches, markers = {}, {}
    for split in ("train", "val", "test"):
        caches[split], markers[split] = eth_cache(ws, scene, split)
    ws.say(f"eth_ucy {scene}: windows " + ", ".join(f"{s}={markers[s]['num_scenes']}" for s in caches))
    test = SceneCache(caches["test"])
    per_epoch = batches_per_epoch(ws, caches["train"])
    runs, keys, paths, views = [], [], [], []
    for seed in seeds:
        cfg = eth_config(ws, scene, caches, seed)
        key = None if ws.ledger is None else ledger_key(cfg, markers, "best.ckpt")
        if key is not None and (rec := read_record(ws.ledger, key)) is not None:
            ws.say(f"eth_ucy {scene} seed {seed}: from the ledger ({ws.ledger / key}.json, {rec['about']['recorded']})")
            runs.append({**rec["run"], "ledger": provenance(rec)})
            keys.append(key)
            paths.append(lambda cfg=cfg: finished_run_predictions(ws, cfg, markers, test))  # only if needed
            views.append(lambda cfg=cfg, plain=paths[-1]:
                         _views(plain, lambda: finished_run_predictions(ws, cfg, markers, test, True)))
            continue
        if ws.recorded_only:
            ws.say(f"eth_ucy {scene} seed {seed}: not in the ledger, left out (recorded runs only)")
            continue
        run = ws.train(cfg, markers["train"], markers["val"], f"eth_ucy {scene} seed {seed}")
        t0 = time.perf_counter()
        pset, path = run_predictions(ws, run, markers, test)
        metrics = ws.metrics(path, lambda: protocol_metrics(pset, test, b.eth_bootstrap)
                             | {"predict_seconds": time.perf_counter() - t0})
        runs.append({"seed": seed, "metrics": metrics, "checkpoint": run.checkpoint("best").name,
                     "run_dir": str(run.run_dir), **train_clocks(run.marker), "steps": run.marker["global_step"],
                     "curve": learning_curve(run.run_dir, per_epoch)})
        keys.append(key)
        paths.append(lambda path=path: path)
        views.append(lambda path=path, run=run: (path, run_predictions(ws, run, markers, test, True)[1]))
        if key is not None:
            about = {"scene": scene, "seed": seed, "budget": b.name, "overrides": list(b.eth_overrides),
                     "trained_by": (run.marker.get("code") or {}).get("commit")}
            rec = write_record(ws.ledger, key, runs[-1], about)
            runs[-1]["ledger"] = provenance(rec)
    ens = ens_tta = None
    if with_views:
        seeds_run = [r["seed"] for r in runs]
        ens = seed_ensemble(ws, scene, seeds_run, keys, paths, test)
        ens_tta = seed_ensemble(ws, scene, seeds_run, keys, views, test, views=True)
    for r, key, view in zip(runs, keys, views):
        r["mirror_tta"] = mirror_tta(ws, scene, r["seed"], key, view, test) if with_views else None
    base = Baseline("constant_velocity", ETH_UCY_NUM_FUTURE, 1, 1.0 / ETH_UCY_FREQ_HZ)
    bset, bpath = ws.predict(base, test, stage_key("predict", repr(base), markers["test"]))
    cv = ws.metrics(bpath, lambda: protocol_metrics(bset, test, b.eth_bootstrap))
    return {"runs": runs, "ensemble": ens, "ensemble_tta": ens_tta, "constant_velocity": cv,
            "steps_per_epoch": per_epoch, "windows": {s: markers[s]["num_scenes"] for s in caches}}


def eth_ucy(ws: Workspace, out: Path, seeds: tuple[int, ...]) -> ExperimentResult:
    """Leave-one-out training (one run per seed) and K = 20 test metrics per scene, both protocols."""
    res = ExperimentResult("eth_ucy")
    per_scene = {scene: scene_runs(ws, scene, tuple(seeds)) for scene in ws.budget.eth_scenes}
    add_sections(res, out, per_scene, published_rows(shared_data_dir() / "README.md"), ws.budget.eth_protocol)
    return res
