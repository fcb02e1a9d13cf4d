"""``eth_ablation``: the ETH/UCY ablations of issue 11 (loss, anchors, width, augmentation), chosen on val only.

Every variant is one factor of the ``eth_ucy`` runs changed (`VARIANTS`: ``<ablation>=<value>``
and its run-config overrides), everything else as `imr.experiments.eth` trains it under the
budget: the same scenes, seeds, epochs and val selection. Each variant spells its factor out,
the default included (``loss=mode_world`` is ``loss.regression=mode_world``), so a variant means
the same thing whatever ``configs/eth_ucy.yaml`` defaults to; a run's key is its whole config,
so a variant equal to the default reuses the ``eth_ucy`` run, and one equal to an ``eth_ucy
--set`` run reuses that.

The choice (decision): per ablation, the variant with the lowest **val** minFDE20 (the run's
selected epoch, ``trainer.monitor``), averaged over seeds per scene and then over the scenes.
The test scene's numbers are reported beside it and never choose anything.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Mapping

import numpy as np

from imr.experiments.budgets import ETH_VARIANTS
from imr.experiments.eth import check_overrides, scene_runs
from imr.experiments.eth_report import K, provenance_table, seed_mean
from imr.experiments.runner import Workspace
from imr.experiments.specs import ExperimentResult
from imr.model.anchors import HYPOTHESES

MIXED_ANCHORS = json.dumps([list(h) for h in HYPOTHESES[:10]] + [[0.0, 0.0]] * 10)
"""``anchor=mixed``'s set (K = 20): `imr.model.anchors.HYPOTHESES` 0-9, then ten free worlds."""

VARIANTS: dict[str, tuple[str, ...]] = {
    # the loss: the per-agent winner-take-all term, the per-window world term, or both (the paper's)
    "loss=mode_world": ("loss.regression=mode_world",),
    "loss=mode": ("loss.regression=mode",),
    "loss=world": ("loss.regression=world",),
    # the output form: kinematic anchors (with the still-step floor of configs/eth_ucy.yaml, or
    # without it: a still last step puts all 20 anchors on the current position), or none (the paper's)
    "anchor=kinematic": ("model.anchor=kinematic",),
    "anchor=kinematic_nofloor": ("model.anchor=kinematic", "model.anchor_min_step=0.0"),
    "anchor=none": ("model.anchor=none",),
    # the kinematic anchors fitted to each scene's training windows instead of the hand-set AV2 ones
    "anchor=fitted": ("model.anchor=kinematic", "model.anchor_hypotheses=fit"),
    # half and half: the first ten hand-set anchors, the other ten worlds free (an anchor of speed
    # 0 is the current position, so those heads emit whole positions, as with anchor none)
    "anchor=mixed": ("model.anchor=kinematic", "model.anchor_hypotheses=" + MIXED_ANCHORS),
    # the width, four heads throughout (head width = width / 4)
    "width=32": ("model.hidden_dim=32", "model.head_dim=8"),
    "width=64": ("model.hidden_dim=64", "model.head_dim=16"),
    "width=128": ("model.hidden_dim=128", "model.head_dim=32"),
    # training augmentation: none, or each training window reflected with probability 1/2 (the
    # encoder is rotation invariant, so a reflection is the one rigid change it can still learn
    # from), or played backwards with probability 1/2 (a path walked the other way), or both
    # (both fields always spelt out, so that a variant keeps its meaning when the config's default changes)
    "augment=none": ("data.mirror=false", "data.reverse=false"),
    "augment=mirror": ("data.mirror=true", "data.reverse=false"),
    "augment=reverse": ("data.mirror=false", "data.reverse=true"),
    "augment=mirror_reverse": ("data.mirror=true", "data.reverse=true"),
}
assert tuple(VARIANTS) == ETH_VARIANTS, "imr.experiments.budgets.ETH_VARIANTS lists VARIANTS' keys"


def ablation_of(variant: str) -> str:
    """``"loss=mode"`` -> ``"loss"``."""
    return variant.split("=", 1)[0]


def best_val(curve: list[dict]) -> dict | None:
    """The validation ``best.ckpt`` holds: the first lowest val minFDE20 of ``curve``
    (`imr.experiments.eth.learning_curve`), None without one."""
    return min(curve, key=lambda c: c["minFDE20"]) if curve else None


def variant_summary(per_scene: Mapping[str, dict]) -> dict[str, dict]:
    """``{scene: {...}}`` of one variant: seed means of the selected epoch's val minADE20 /
    minFDE20, the test metrics on the peers' protocol, and the training CPU seconds."""
    out = {}
    for scene, p in per_scene.items():
        runs = p["runs"]
        vals = [best_val(r["curve"]) for r in runs]
        known = [v for v in vals if v is not None]
        cpu = [r.get("train_cpu_seconds") for r in runs]
        out[scene] = {
            "seeds": len(runs),
            "val_epoch": float(np.mean([v["epoch"] for v in known])) if known else float("nan"),
            "val_minADE20": float(np.mean([v["minADE20"] for v in known])) if known else float("nan"),
            "val_minFDE20": float(np.mean([v["minFDE20"] for v in known])) if known and len(known) == len(vals)
            else float("nan"),
            **{f"test_{m}": seed_mean(runs, "peers", m) for m in (f"minADE{K}", f"minFDE{K}", f"jointFDE{K}")},
            "train_cpu_seconds": float(np.mean(cpu)) if cpu and None not in cpu else None,
        }
    return out


def choose(summaries: Mapping[str, Mapping[str, dict]]) -> dict[str, str]:
    """``{ablation: variant}``: per ablation of two or more variants, the variant of the lowest
    mean over scenes of the val minFDE20 (`variant_summary`); a variant missing a scene's val
    figure cannot be chosen, and an ablation none of whose variants has every figure has no choice."""
    best: dict[str, tuple[float, str]] = {}
    counts: dict[str, int] = {}
    for variant, per_scene in summaries.items():
        v = np.mean([s["val_minFDE20"] for s in per_scene.values()]) if per_scene else np.nan
        a = ablation_of(variant)
        counts[a] = counts.get(a, 0) + 1
        if v == v and (a not in best or v < best[a][0]):
            best[a] = (float(v), variant)
    return {a: name for a, (_, name) in best.items() if counts[a] >= 2}


def _pm(mean_std: tuple[float, float] | list) -> str:
    m, s = mean_std
    return f"{m:.3f}" if s is None or s != s else f"{m:.3f} ± {s:.3f}"


def ablation_table(summaries: Mapping[str, Mapping[str, dict]], chosen: Mapping[str, str]) -> str:
    """One row per variant and scene, then the val mean the choice reads."""
    head = ("| ablation | variant | overrides | scene | seeds | best val epoch | val minADE20 / minFDE20 | "
            "test minADE20 | test minFDE20 | test joint FDE20 | train CPU s | val minFDE20, mean of scenes |")
    lines = [head, "|---" * (head.count("|") - 1) + "|"]
    for variant, per_scene in summaries.items():
        a, value = variant.split("=", 1)
        mean = np.mean([s["val_minFDE20"] for s in per_scene.values()])
        mark = ("— (a scene not run)" if mean != mean else
                f"**{mean:.3f}** (chosen)" if chosen.get(a) == variant else f"{mean:.3f}")
        for scene, s in per_scene.items():
            if not s["seeds"]:  # --recorded: no run of this variant and scene yet
                lines.append(f"| {a} | {value} | `{' '.join(VARIANTS[variant])}` | {scene} | 0 | not run | — | — | — "
                             f"| — | — | {mark} |")
                continue
            cpu = "—" if s["train_cpu_seconds"] is None else f"{s['train_cpu_seconds']:.0f}"
            lines.append(f"| {a} | {value} | `{' '.join(VARIANTS[variant])}` | {scene} | {s['seeds']} | "
                         f"{s['val_epoch']:.1f} | {s['val_minADE20']:.3f} / {s['val_minFDE20']:.3f} | "
                         f"{_pm(s['test_minADE20'])} | {_pm(s['test_minFDE20'])} | {_pm(s['test_jointFDE20'])} | "
                         f"{cpu} | {mark} |")
    return "\n".join(lines)


def eth_ablation(ws: Workspace, out: Path, seeds: tuple[int, ...]) -> ExperimentResult:
    """Train (or reuse) every variant of ``Budget.eth_variants`` on the budget's scenes and seeds;
    the comparison table and the val choice per ablation."""
    variants = ws.budget.eth_variants
    for v in variants:
        check_overrides(ws.budget.eth_overrides + VARIANTS[v])  # every variant's keys, before any work
    per_variant = {}
    for v in variants:
        vws = dataclasses.replace(ws, budget=dataclasses.replace(ws.budget, eth_overrides=ws.budget.eth_overrides
                                                                   + VARIANTS[v]))
        vws.say(f"eth_ablation {v}")
        per_variant[v] = {scene: scene_runs(vws, scene, seeds, with_views=False) for scene in ws.budget.eth_scenes}
    summaries = {v: variant_summary(p) for v, p in per_variant.items()}
    chosen = choose(summaries)
    res = ExperimentResult("eth_ablation")
    res.sections.append(
        "One factor of the ETH/UCY runs changed at a time, the rest as `eth_ucy` trains it (K = 20; val: the "
        "held-out scene's val/ split at the epoch best.ckpt holds; test: the peers' protocol, seed mean ± std). "
        "Chosen per ablation: the lowest val minFDE20, mean over the scenes; the test columns choose nothing.\n\n"
        + ablation_table(summaries, chosen))
    res.sections.append("Where each run comes from:\n\n" + provenance_table(
        {f"{v}, {scene}": p for v, per in per_variant.items() for scene, p in per.items()}))
    res.data = {"order": list(variants), "variants": {v: list(VARIANTS[v]) for v in variants},
                "summaries": summaries, "chosen": chosen, "per_variant": per_variant}
    return res
