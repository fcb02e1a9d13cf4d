"""Tables and figures of the ``eth_ucy`` experiment (`imr.experiments.eth`) from its per-scene runs.

``per_scene[scene]`` is `imr.experiments.eth.scene_runs`: ``runs`` (one per seed, each with
``metrics[protocol]``, ``curve``, ``train_seconds``, ``steps``), ``ensemble`` (the seed ensemble,
`imr.experiments.eth_ensemble`, or None), ``ensemble_tta`` (the same of both views of every seed,
or None), ``constant_velocity`` (``[protocol]``),
``steps_per_epoch`` and ``windows``. Seeds are averaged per scene first; the
average column is the mean over the five scenes (as the published rows), given only where every
scene has a run. A scene without runs (``--recorded`` before its runs are finished) is shown as
not run ("—"); its constant-velocity row is still scored.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from imr.data.eth_ucy import ETH_UCY_SCENES, PROTOCOLS
from imr.experiments.plots import eth_bar_plot, eth_curve_plot
from imr.experiments.specs import ExperimentResult

K = 20  # the benchmark's samples per pedestrian
ENSEMBLE_ROW = f"IMR, ensemble of the seeds (this project, K={K})"
TTA_ROW = f"IMR, mirror TTA (this project, K={K}, seed mean)"
ENSEMBLE_TTA_ROW = f"IMR, ensemble of the seeds with mirror TTA (this project, K={K})"
ENSEMBLES = (("ensemble", ENSEMBLE_ROW), ("ensemble_tta", ENSEMBLE_TTA_ROW))
"""``scene_runs`` field and main-table row of each kind of seed ensemble."""


def seed_mean(runs: list[dict], protocol: str, metric: str) -> tuple[float, float]:
    """(mean, sample std; NaN with one seed) of ``metric`` under ``protocol`` over the seeds' runs
    (both NaN without runs)."""
    if not runs:
        return float("nan"), float("nan")
    v = np.array([r["metrics"][protocol][metric] for r in runs], np.float64)
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else float("nan")


def tta_runs(runs: list[dict]) -> list[dict]:
    """The runs that have a mirror TTA, each as ``{"metrics": its TTA's metrics}`` (for `seed_mean`)."""
    return [{"metrics": r["mirror_tta"]["metrics"]} for r in runs if r.get("mirror_tta")]


def _pm(mean: float, std: float) -> str:
    return f"{mean:.3f}" if std != std else f"{mean:.3f} ± {std:.3f}"


def main_rows(per_scene: Mapping[str, dict], protocol: str) -> dict[str, dict[str, tuple[float, float]]]:
    """``{row name: {scene or "avg": (minADE, minFDE)}}`` of IMR (K = 20, seed mean), the seed
    ensembles (of the runs, of their two views) and the mirror TTA (where a scene has them) and
    constant velocity."""
    scenes = list(per_scene)
    rows = {
        f"IMR (this project, K={K})": {s: (seed_mean(per_scene[s]["runs"], protocol, f"minADE{K}")[0],
                                           seed_mean(per_scene[s]["runs"], protocol, f"minFDE{K}")[0])
                                       for s in scenes if per_scene[s]["runs"]},
        **{row: {s: (per_scene[s][field]["metrics"][protocol][f"minADE{K}"],
                     per_scene[s][field]["metrics"][protocol][f"minFDE{K}"])
                 for s in scenes if per_scene[s].get(field)} for field, row in ENSEMBLES},
        TTA_ROW: {s: tuple(seed_mean(tta, protocol, f"{m}{K}")[0] for m in ("minADE", "minFDE"))
                  for s in scenes if (tta := tta_runs(per_scene[s]["runs"]))},
        "constant velocity (this project, K=1)": {s: (per_scene[s]["constant_velocity"][protocol]["minADE1"],
                                                     per_scene[s]["constant_velocity"][protocol]["minFDE1"]) for s in scenes},
    }
    for name in (ENSEMBLE_ROW, ENSEMBLE_TTA_ROW, TTA_ROW):  # no scene with two or more seeds' runs / a TTA: no row
        if not rows[name]:
            del rows[name]
    if tuple(sorted(scenes)) == tuple(sorted(ETH_UCY_SCENES)):
        for row in rows.values():
            if all(s in row for s in scenes):  # no average over a subset of the scenes
                row["avg"] = tuple(float(np.mean([row[s][i] for s in scenes])) for i in (0, 1))
    return rows


def _table(rows: Mapping[str, Mapping[str, tuple[float, float]]], cols: list[str]) -> str:
    lines = ["| method | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, row in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{row[c][0]:.2f}/{row[c][1]:.2f}" if c in row else "—" for c in cols) + " |")
    return "\n".join(lines)


def _known_mean(values: list[float | None]) -> str:
    """Mean seconds of a scene's runs, "—" unless every run's figure is known."""
    return "—" if not values or any(v is None for v in values) else f"{np.mean(values):.0f}"


def detail_table(per_scene: Mapping[str, dict]) -> str:
    """Per scene and protocol: the three ADE definitions, FDE, joint, bootstrap interval, CV, training."""
    head = ("| scene | protocol | pedestrians (windows) | minADE20 | AV2 ADE20 | minFDE20 | joint ADE20/FDE20 | "
            "95 % interval ADE / FDE | CV ADE1/FDE1 | seeds | epochs | train wall s | train CPU s |")
    lines = [head, "|---" * (head.count("|") - 1) + "|"]
    for s, p in per_scene.items():
        runs = p["runs"]
        if not runs:
            for proto in PROTOCOLS:
                cv = p["constant_velocity"][proto]
                lines.append(f"| {s} | {proto} | {cv['num_pedestrians']} ({cv['num_windows']}) | not run | — | — | — "
                             f"| — | {cv['minADE1']:.3f}/{cv['minFDE1']:.3f} | 0 | — | — | — |")
            continue
        epochs = np.mean([r["steps"] for r in runs]) / p["steps_per_epoch"]
        wall, cpu = (_known_mean([r.get(k) for r in runs]) for k in ("train_seconds", "train_cpu_seconds"))
        for proto in PROTOCOLS:
            m0 = runs[0]["metrics"][proto]
            ci = [np.mean([r["metrics"][proto].get(f"{k}{K}_ci", [np.nan, np.nan]) for r in runs], 0)
                  for k in ("minADE", "minFDE")]
            cv = p["constant_velocity"][proto]
            cells = [s, proto, f"{m0['num_pedestrians']} ({m0['num_windows']})",
                     _pm(*seed_mean(runs, proto, f"minADE{K}")), _pm(*seed_mean(runs, proto, f"minADE{K}_av2")),
                     _pm(*seed_mean(runs, proto, f"minFDE{K}")),
                     f"{seed_mean(runs, proto, f'jointADE{K}')[0]:.3f}/{seed_mean(runs, proto, f'jointFDE{K}')[0]:.3f}",
                     f"[{ci[0][0]:.3f}, {ci[0][1]:.3f}] / [{ci[1][0]:.3f}, {ci[1][1]:.3f}]",
                     f"{cv['minADE1']:.3f}/{cv['minFDE1']:.3f}", str(len(runs)), f"{epochs:.2f}", wall, cpu]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def ensemble_table(per_scene: Mapping[str, dict]) -> str:
    """Per scene and protocol: the seed ensembles (`imr.experiments.eth_ensemble`: of the runs, of
    their two views) against their members' mean."""
    lines = ["| scene | protocol | seeds | ensemble minADE20 / minFDE20 | 95 % interval ADE / FDE | AV2 ADE20 | "
             "minADE1 / minFDE1 | members minADE20 / minFDE20 | k-means s |", "|---" * 9 + "|"]
    found = [(s, p, p[field]) for s, p in per_scene.items() for field, _ in ENSEMBLES if p.get(field)]
    for s, p, ens in found:
        members = [r for r in p["runs"] if r["seed"] in ens["seeds"]]
        seeds = "+".join(map(str, ens["seeds"])) + (", 2 views each" if ens.get("views", 1) == 2 else "")
        for proto in PROTOCOLS:
            m = ens["metrics"][proto]
            (alo, ahi), (flo, fhi) = (m.get(f"{k}{K}_ci", (np.nan, np.nan)) for k in ("minADE", "minFDE"))
            secs = "—" if ens.get("seconds") is None else f"{ens['seconds']:.0f}"
            lines.append(f"| {s} | {proto} | {seeds} | {m[f'minADE{K}']:.3f} / "
                         f"{m[f'minFDE{K}']:.3f} | [{alo:.3f}, {ahi:.3f}] / [{flo:.3f}, {fhi:.3f}] | "
                         f"{m[f'minADE{K}_av2']:.3f} | {m['minADE1']:.3f} / {m['minFDE1']:.3f} | "
                         f"{_pm(*seed_mean(members, proto, f'minADE{K}'))} / {_pm(*seed_mean(members, proto, f'minFDE{K}'))} "
                         f"| {secs} |")
    return "\n".join(lines)


def mirror_tta_table(per_scene: Mapping[str, dict]) -> str:
    """Per scene and protocol: the mirror test-time augmentation of each run that has one
    (`imr.experiments.eth_ensemble.mirror_tta`), seed mean ± std, against the same runs alone."""
    lines = ["| scene | protocol | seeds | TTA minADE20 / minFDE20 | TTA AV2 ADE20 | the runs alone minADE20 / minFDE20 "
             "| k-means s |", "|---" * 7 + "|"]
    for s, p in per_scene.items():
        runs = [r for r in p["runs"] if r.get("mirror_tta")]
        if not runs:
            continue
        tta = tta_runs(runs)
        secs = [r["mirror_tta"].get("seconds") for r in runs]
        for proto in PROTOCOLS:
            lines.append(f"| {s} | {proto} | {'+'.join(str(r['seed']) for r in runs)} | "
                         f"{_pm(*seed_mean(tta, proto, f'minADE{K}'))} / {_pm(*seed_mean(tta, proto, f'minFDE{K}'))} | "
                         f"{_pm(*seed_mean(tta, proto, f'minADE{K}_av2'))} | "
                         f"{_pm(*seed_mean(runs, proto, f'minADE{K}'))} / "
                         f"{_pm(*seed_mean(runs, proto, f'minFDE{K}'))} | "
                         f"{'—' if None in secs else f'{sum(secs):.0f}'} |")
    return "\n".join(lines)


def provenance_table(per_scene: Mapping[str, dict]) -> str:
    """Per run: trained by this invocation's workspace (its folder) or read from the run ledger
    (the commit it ran and when it was recorded, `imr.experiments.ledger`)."""
    lines = ["| scene | seed | source | trained by | recorded by | recorded |", "|---|---|---|---|---|---|"]
    for s, p in per_scene.items():
        for r in p["runs"]:
            led = r.get("ledger")
            if led is None:
                lines.append(f"| {s} | {r['seed']} | workspace `{r['run_dir']}` | — | — | — |")
            else:
                trained = (led.get("trained_by") or "unknown")[:10]
                commit = (led.get("commit") or "unknown")[:10] + (" (uncommitted changes)" if led.get("dirty") else "")
                lines.append(f"| {s} | {r['seed']} | ledger | {trained} | {commit} | {led.get('recorded')} |")
    return "\n".join(lines)


def curve_table(per_scene: Mapping[str, dict]) -> str:
    """Val minADE20/minFDE20 against epochs (first seed's run of every scene)."""
    lines = ["| scene | epoch | val minADE20 (AV2) | val minFDE20 |", "|---|---|---|---|"]
    for s, p in per_scene.items():
        for c in (p["runs"][0]["curve"] if p["runs"] else []):
            lines.append(f"| {s} | {c['epoch']:.2f} | {c['minADE20']:.3f} | {c['minFDE20']:.3f} |")
    return "\n".join(lines)


def add_sections(res: ExperimentResult, out: Path, per_scene: Mapping[str, dict],
                 published: Mapping[str, Mapping[str, tuple[float, float]]], headline: str) -> None:
    """Fill ``res`` (sections, data, figures) from the runs; ``headline`` protocol first."""
    scenes = list(per_scene)
    cols = scenes + (["avg"] if len(scenes) == len(ETH_UCY_SCENES) else [])
    ours = {proto: main_rows(per_scene, proto) for proto in PROTOCOLS}
    order = [headline] + [p for p in PROTOCOLS if p != headline]
    for proto in order:
        rows = {**published, **ours[proto]} if proto == "peers" else ours[proto]
        what = ("every pedestrian with 8 observed and 12 future frames (the peers' test set; published rows: "
                "shared data README)" if proto == "peers" else
                "Social-GAN's test set (windows with two or more pedestrians)")
        res.sections.append(f"minADE20 / minFDE20 (m), protocol **{proto}**: {what}; minADE20 is each pedestrian's "
                            f"best ADE of 20 on its own:\n\n" + _table(rows, cols))
    res.sections.append("Per scene and protocol (seed mean ± std; interval: 95 % bootstrap over test pedestrians, "
                        "mean over seeds; AV2 ADE = ADE of the lowest-FDE mode; joint = per-window best of 20):\n\n"
                        + detail_table(per_scene))
    if any(p.get(field) for p in per_scene.values() for field, _ in ENSEMBLES):
        res.sections.append("Seed ensembles (each pedestrian's 20 x seeds modes, or 20 x 2 x seeds with both views "
                            "of the mirror TTA, merged into 20 by weighted k-means, `imr.experiments.eth_ensemble`; "
                            "per pedestrian only, so no joint scores):\n\n"
                            + ensemble_table(per_scene))
    if any(r.get("mirror_tta") for p in per_scene.values() for r in p["runs"]):
        res.sections.append("Mirror test-time augmentation (each run's 20 modes and its 20 on the mirror image of "
                            "every test window, reflected back, merged into 20 by the same k-means; "
                            "`imr.experiments.eth_ensemble.mirror_tta`):\n\n" + mirror_tta_table(per_scene))
    res.sections.append("Where each run comes from (a ledger record is a run another invocation finished, in this "
                        "sitting or an earlier one; `imr.experiments.ledger`):\n\n" + provenance_table(per_scene))
    res.sections.append("Learning curves (validation on the held-out scene's val/ split during training; "
                        "best.ckpt is the lowest val minFDE20):\n\n" + curve_table(per_scene))
    res.data = {"per_scene": per_scene, "published": published, "ours": ours, "headline": headline}
    bars = {name: {s: row[s][1] for s in scenes if s in row} for name, row in {**published, **ours["peers"]}.items()}
    res.figures.append(eth_bar_plot(out / "eth_ucy_minfde20.png", bars, scenes, "ETH/UCY leave-one-out, minFDE20 (peers' test set)"))
    curves = {s: p["runs"][0]["curve"] for s, p in per_scene.items() if p["runs"]}
    if any(len(c) > 1 for c in curves.values()):
        res.figures.append(eth_curve_plot(out / "eth_ucy_learning_curve.png", curves, "ETH/UCY val minFDE20 against epochs"))
