"""Figures of the experiments (matplotlib Agg, written atomically with `imr.viz.save_figure`)."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from imr.viz.scene import crop_box, draw_scene, save_figure


def _save_titled(fig: Figure, ax, title: str, path: Path) -> Path:
    """Title ``ax``, write ``fig`` to ``path`` (PNG, atomically) and return ``path``."""
    ax.set_title(title, fontsize=10)
    save_figure(fig, path)
    return path


def loss_figure(path: Path, truth: Sequence, indices: Sequence[int], preds: Mapping[str, object],
                title: str) -> Path:
    """Figure-3 analogue: one row per val scene ``truth[i] = (Scene, routes)``, one panel per
    ``preds`` label (a `PredictionSet` each), same crop in a row; route alternatives in purple."""
    labels = list(preds)
    n = len(indices)
    fig = Figure(figsize=(5.0 * len(labels), 5.0 * n + 0.5), layout="constrained")
    for r, i in enumerate(indices):
        scene, routes = truth[i]
        sp = {p: preds[p].scene(scene.scenario_id) for p in labels}
        box = crop_box(scene, sp[labels[-1]], routes=routes)
        for c, p in enumerate(labels):
            ax = fig.add_subplot(n, len(labels), r * len(labels) + c + 1)
            draw_scene(ax, scene, sp[p], "multi", box=box, legend=r == 0 and c == 0, routes=routes,
                       title=f"{p}\n{scene.scenario_id}")
    fig.suptitle(title, fontsize=11)
    save_figure(fig, path)
    return path


def iterations_plot(path: Path, rows: Sequence[Mapping], metrics: Sequence[str], title: str) -> Path:
    """Accuracy (``metrics`` of each row, left axis) and latency (``latency_ms``, right axis)
    against the number of decoder iterations run at inference (``rows[i]["iterations"]``)."""
    fig = Figure(figsize=(7.0, 4.2), layout="constrained")
    ax = fig.add_subplot()
    n = [r["iterations"] for r in rows]
    for name in metrics:
        ax.plot(n, [r[name] for r in rows], marker="o", label=name)
    ax.set_xlabel("decoder iterations run at inference")
    ax.set_ylabel("metres")
    ax.set_xticks(n)
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(n, [r["latency_ms"] for r in rows], marker="s", color="black", linestyle="--", label="latency")
    ax2.set_ylabel("forward latency, ms per scene (CPU, 1 thread)")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper center", fontsize=8)
    return _save_titled(fig, ax, title, path)


def eth_bar_plot(path: Path, table: Mapping[str, Mapping[str, float]], scenes: Sequence[str], title: str) -> Path:
    """minFDE20 per ETH/UCY scene: one bar group per scene, one bar per method of ``table``."""
    fig = Figure(figsize=(8.0, 4.0), layout="constrained")
    ax = fig.add_subplot()
    methods = list(table)
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(scenes))
    for j, m in enumerate(methods):
        ax.bar(x + j * width, [table[m].get(s, np.nan) for s in scenes], width, label=m)
    ax.set_xticks(x + 0.4 - width / 2, scenes)
    ax.set_ylabel("minFDE20 (m)")
    ax.legend(fontsize=7)
    return _save_titled(fig, ax, title, path)


def eth_curve_plot(path: Path, curves: Mapping[str, Sequence[Mapping[str, float]]], title: str) -> Path:
    """Val minADE20 (dashed) and minFDE20 (solid) against epochs, one colour per ETH/UCY scene."""

    fig = Figure(figsize=(6.0, 4.0), layout="constrained")
    ax = fig.add_subplot()
    for i, (scene, rows) in enumerate(curves.items()):
        if not rows:
            continue
        ep = [r["epoch"] for r in rows]
        ax.plot(ep, [r["minFDE20"] for r in rows], "-o", ms=3, color=f"C{i}", label=f"{scene} minFDE20")
        ax.plot(ep, [r["minADE20"] for r in rows], "--", color=f"C{i}", label=f"{scene} minADE20")
    ax.set_xlabel("epoch")
    ax.set_ylabel("val error (m)")
    ax.legend(fontsize=7)
    return _save_titled(fig, ax, title, path)


def curve_plot(path: Path, curves: Mapping[str, Sequence[Mapping[str, float]]],
               refs: Mapping[str, Mapping[str, float]], metrics: Sequence[str]) -> Path:
    """One panel per metric: each form's value against training steps (top axis: minutes of
    training of the first form), the oracle / constant turn rate / constant velocity as lines."""
    fig = Figure(figsize=(4.2 * len(metrics) / 2, 7.0), layout="constrained")
    cols = (len(metrics) + 1) // 2
    styles = {"oracle": ("k", ":"), "anchors": ("tab:red", "--"), "cv": ("tab:gray", "-.")}
    names = {"oracle": "oracle", "anchors": "constant turn rate", "cv": "constant velocity"}
    for i, m in enumerate(metrics):
        ax = fig.add_subplot(2, cols, i + 1)
        for form, points in curves.items():
            ax.plot([p["step"] for p in points], [p.get(m, float("nan")) for p in points], "o-",
                    ms=3, label=form)
        for ref, (color, ls) in styles.items():
            v = refs.get(ref, {}).get(m)
            if v is not None:
                ax.axhline(v, color=color, ls=ls, lw=1, label=names[ref])
        ax.set_xlabel("training step")
        ax.set_title(m.split("/")[-1], fontsize=10)
        if i == 0:
            ax.legend(fontsize=7)
    save_figure(fig, path)
    return path
