"""``eth_ucy``: the standard ETH/UCY leave-one-out protocol, K = 20.

For each scene of the budget: ``imr prep --source eth_ucy`` of ``<scene>/{train,val,test}``
(shared data, `imr.paths.shared_data_dir`), one training run of ``configs/eth_ucy.yaml``
(the dataclass defaults where that file does not exist) with the ETH/UCY essentials fixed
(8 observed / 12 predicted steps, K = 20, no map) and the budget's steps and model size on top,
predictions of ``last.ckpt`` on ``test/`` (decision: no checkpoint selection at all, so nothing
is tuned on test; val/ is only logged during training).

Metric (decision): ETH/UCY has no focal track, so `imr.evaluation.evaluate.evaluate` reports no
single-agent numbers for it (its single-agent benchmark is the focal track) and its multi-agent
numbers are *joint* (one world shared by all pedestrians of a window). The published protocol is
per pedestrian: best of 20 of its own samples. So every pedestrian of every test window is a
single-agent case here, scored with `imr.evaluation.metrics.single_agent_errors` (minADE20 at the
minFDE20 mode, the AV2 convention; ``ade_of="own"``, the usual ETH/UCY one, is reported too), and
pooled over pedestrians. Joint numbers from `evaluate` are kept in the JSON.

The published rows are read from the shared data README (not copied into the code).
"""

from __future__ import annotations

import math
import re
import time
from pathlib import Path

import numpy as np

from imr.config import apply_overrides, from_dict, load_yaml
from imr.constants import ETH_UCY_FREQ_HZ, TrackCategory
from imr.data.cache import SceneCache, prep
from imr.evaluation.evaluate import evaluate
from imr.evaluation.metrics import single_agent_errors
from imr.experiments.plots import eth_bar_plot
from imr.experiments.runner import CPU_TRAINER, REPO_ROOT, Workspace
from imr.experiments.specs import ExperimentResult
from imr.inference.baselines import Baseline
from imr.inference.checkpoint import load_model
from imr.paths import shared_data_dir
from imr.pipeline.markers import done, stage_key, write_marker
from imr.training.run_config import RunConfig

ETH_CONFIG = REPO_ROOT / "configs" / "eth_ucy.yaml"
# The protocol (8 -> 12 steps, K = 20, no map, selection on val/minFDE20) is configs/eth_ucy.yaml;
# these only pin what the runner relies on, whatever that file is edited to.
ETH_FIXED = ("data.source=eth_ucy", "model.num_modes=20", "model.use_map=false")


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
    import shutil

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


def eth_config(ws: Workspace, scene: str, caches: dict[str, Path]):
    """The RunConfig of the ``scene`` leave-one-out run."""
    b = ws.budget
    n_batches = max(1, math.ceil(len(SceneCache(caches["train"])) / b.eth_batch_size))
    fixed = [
        *ETH_FIXED, f"data.train_cache={caches['train'].resolve()}", f"data.val_cache={caches['val'].resolve()}",
        f"run_root={(ws.root / 'eth_ucy' / 'train').resolve()}", f"name=eth_ucy_{scene}", *CPU_TRAINER,
        "trainer.max_epochs=-1", f"trainer.max_steps={b.eth_max_steps}",
        f"trainer.val_check_interval={min(b.eth_val_every, n_batches)}", "trainer.check_val_every_n_epoch=1",
        f"trainer.checkpoint_every_n_steps={b.eth_max_steps}", f"trainer.limit_val_batches={10 * b.val_batches}", f"data.batch_size={b.eth_batch_size}",
        f"data.val_batch_size={b.predict_batch_size}", f"optim.lr={b.lr}", *b.eth_model, "seed=0",
    ]
    base = load_yaml(ETH_CONFIG)
    return from_dict(RunConfig, apply_overrides(base, fixed))


def pedestrian_metrics(pset, scenes) -> dict:
    """Per-pedestrian best-of-K metrics over every scored agent with a full future (pooled)."""
    T = pset.num_future
    traj, gt, prob = [], [], []
    for scene in scenes:
        H = scene.num_history
        fut, valid = scene.agents.position[:, H : H + T], scene.agents.valid[:, H : H + T]
        sel = np.isin(scene.agents.category, (int(TrackCategory.SCORED_TRACK), int(TrackCategory.FOCAL_TRACK)))
        sel &= valid.all(-1) & (valid.shape[1] == T)
        if not sel.any():
            continue
        pred = pset.scene(scene.scenario_id)
        idx = pred.agent_index(scene.agents.track_id[sel])
        traj.append(pred.trajectory[idx])
        gt.append(fut[sel])
        prob.append(pred.mode_probability[idx])
    traj, gt, prob = np.concatenate(traj), np.concatenate(gt), np.concatenate(prob)
    K = traj.shape[1]
    own = single_agent_errors(traj, gt, prob, ade_of="own")
    errs = single_agent_errors(traj, gt, prob)
    out = {k: float(v.mean()) for k, v in errs.items()}
    out[f"minADE{K}_own"] = float(own[f"minADE{K}"].mean())
    out["num_pedestrians"] = int(len(gt))
    out["num_worlds"] = K
    return out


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


def eth_ucy(ws: Workspace, out: Path, seeds: tuple[int, ...]) -> ExperimentResult:
    """Leave-one-out training and K = 20 test metrics per scene (``seeds`` unused: one run per scene)."""
    res = ExperimentResult("eth_ucy")
    per_scene = {}
    for scene in ws.budget.eth_scenes:
        caches, markers = {}, {}
        for split in ("train", "val", "test"):
            caches[split], markers[split] = eth_cache(ws, scene, split)
        counts = ", ".join(f"{s}={markers[s]['num_scenes']}" for s in caches)
        ws.say(f"eth_ucy {scene}: windows {counts}")
        run = ws.train(eth_config(ws, scene, caches), markers["train"], markers["val"], f"eth_ucy {scene}")
        test = SceneCache(caches["test"])
        ckpt = run.checkpoint("best")  # selected on this split's val/ only (trainer.monitor)
        model = load_model(ckpt)
        t0 = time.perf_counter()
        pset, path = ws.predict(model, test, stage_key("predict", run.marker, markers["test"], ckpt.name), f"imr:{ckpt}")
        imr = ws.metrics(path, lambda: pedestrian_metrics(pset, test) | {
            "joint": evaluate(pset, test, "multi")["multi"], "predict_seconds": time.perf_counter() - t0})
        base = Baseline("constant_velocity", 12, 20, 1.0 / ETH_UCY_FREQ_HZ)
        bset, bpath = ws.predict(base, test, stage_key("predict", repr(base), markers["test"]))
        cv = ws.metrics(bpath, lambda: pedestrian_metrics(bset, test))
        per_scene[scene] = {"imr": imr, "constant_velocity": cv, "checkpoint": ckpt.name,
                            "train_seconds": run.marker["train_seconds"], "steps": run.marker["global_step"],
                            "windows": {s: markers[s]["num_scenes"] for s in caches}}
    scenes = list(ws.budget.eth_scenes)
    ours = {"IMR (this project, K=20)": {s: (per_scene[s]["imr"]["minADE20"], per_scene[s]["imr"]["minFDE20"]) for s in scenes},
            "constant velocity (this project, K=1)": {s: (per_scene[s]["constant_velocity"]["minADE1"],
                                                         per_scene[s]["constant_velocity"]["minFDE1"]) for s in scenes}}
    for row in ours.values():
        if len(scenes) == 5:
            row["avg"] = tuple(float(np.mean([row[s][i] for s in scenes])) for i in (0, 1))
    published = published_rows(shared_data_dir() / "README.md")
    cols = scenes + (["avg"] if len(scenes) == 5 else [])
    lines = ["| method | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, row in {**published, **ours}.items():
        lines.append(f"| {name} | " + " | ".join(f"{row[c][0]:.2f}/{row[c][1]:.2f}" if c in row else "—" for c in cols) + " |")
    res.sections.append("minADE20 / minFDE20 (m) on the test scene of each leave-one-out split "
                        "(published rows: shared data README):\n\n" + "\n".join(lines))
    info = ["| scene | train/val/test windows | test pedestrians | steps | train s | checkpoint | minADE20 (own argmin) |",
            "|---|---|---|---|---|---|---|"]
    for s in scenes:
        p = per_scene[s]
        w = p["windows"]
        info.append(f"| {s} | {w['train']}/{w['val']}/{w['test']} | {p['imr']['num_pedestrians']} | {p['steps']} | "
                    f"{p['train_seconds']:.0f} | {p['checkpoint']} | {p['imr']['minADE20_own']:.3f} |")
    res.sections.append("Per scene: data, training and the ETH/UCY-style minADE20 (argmin of ADE):\n\n" + "\n".join(info))
    res.data = {"per_scene": per_scene, "published": published, "ours": ours}

    bars = {name: {s: row[s][1] for s in scenes} for name, row in {**published, **ours}.items()}
    res.figures.append(eth_bar_plot(out / "eth_ucy_minfde20.png", bars, scenes, "ETH/UCY leave-one-out, minFDE20"))
    return res
