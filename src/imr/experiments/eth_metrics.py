"""ETH/UCY scores of one prediction set: per pedestrian, per protocol, with a bootstrap interval.

Definitions (``K`` = worlds of the predictions, 20 for the model, 1 for constant velocity):

- ``minADE{K}`` — the peers' (AgentFormer, EqMotion, Trajectron++, MID) and the main table's:
  each pedestrian's ADE minimised over its K samples *on its own*;
- ``minADE{K}_av2`` — the AV2 convention: ADE of the pedestrian's lowest-FDE mode (>= the above);
- ``minFDE{K}`` — each pedestrian's FDE minimised over its K samples;
- ``jointADE{K}`` / ``jointFDE{K}`` — per window best-of-K (Social-GAN's own evaluation): for each
  window, the world whose *summed* ADE (FDE) over the window's pedestrians is lowest, summed
  over windows and divided by the number of pedestrians; ADE and FDE take their argmins apart;
- ``minADE1`` / ``minFDE1`` — the most probable world.

Each protocol (`imr.data.eth_ucy.PROTOCOLS`) scores the windows it keeps
(`imr.data.eth_ucy.keep_window`): the test cache holds the peers' windows, Social-GAN's are
those with two or more pedestrians. ``{metric}_ci`` is the 95 % percentile interval of the
pooled mean over ``num_bootstrap`` resamples of the pedestrians (with replacement; the same
pedestrian appears in several overlapping windows, so the interval is, if anything, narrow).
"""

from __future__ import annotations

from typing import Any, Iterable, Sequence

import numpy as np

from imr.constants import SCORED_CATEGORIES
from imr.data.eth_ucy import PROTOCOLS, keep_window
from imr.evaluation.metrics import displacement_errors, single_agent_errors

BOOTSTRAP_LEVEL = 0.95
BOOTSTRAP_CHUNK = 64  # resamples drawn at once (memory: chunk x pedestrians indices)
BOOTSTRAPPED = ("minADE", "minFDE")  # metric stems that get an interval
# Edges of the last observed speed's bins for `speed_breakdown`, m/s: standing; slow below the
# kinematic anchors' still-step floor (0.2 m per 0.4 s step, configs/eth_ucy.yaml's
# `anchor_min_step`); slow; walking (most of zara1 and zara2); fast.
SPEED_EDGES_MPS = (0.2, 0.5, 0.8, 1.5)
MOVES_AWAY_M = 1.0  # "standing, then moves": the final true position this far from the last observed


def bootstrap_interval(values: np.ndarray, num: int, seed: int = 0, level: float = BOOTSTRAP_LEVEL
                       ) -> tuple[float, float]:
    """``(low, high)``: percentile interval at ``level`` of the mean of ``values [N]`` over ``num``
    resamples of its N entries with replacement (NaN, NaN if ``N == 0`` or ``num < 1``)."""
    values = np.asarray(values, np.float64)
    if values.size == 0 or num < 1:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = []
    for start in range(0, num, BOOTSTRAP_CHUNK):
        idx = rng.integers(0, values.size, size=(min(BOOTSTRAP_CHUNK, num - start), values.size))
        means.append(values[idx].mean(1))
    lo, hi = np.quantile(np.concatenate(means), [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def gather(pset: Any, scenes: Iterable) -> dict[str, np.ndarray]:
    """Every scored pedestrian with a full future: ``traj [N, K, T, 2]``, ``gt [N, T, 2]``,
    ``prob [N, K]``, ``window [N]`` (index of its window in ``scenes``), ``size [N]`` (pedestrians
    of its window), ``speed [N]`` (m/s: the norm of the reader's causal velocity at the last
    observed step, what the model and constant velocity see), ``heading [N]`` (rad, global
    frame: the reader's heading there, the x axis of the pedestrian's agent frame; held from the
    last moving step at rest) and ``travel [N]`` (m, last observed position to the final true
    one)."""
    T = pset.num_future
    traj, gt, prob, window, size, speed, heading, travel = [], [], [], [], [], [], [], []
    for w, scene in enumerate(scenes):
        H = scene.num_history
        fut, valid = scene.agents.position[:, H : H + T], scene.agents.valid[:, H : H + T]
        sel = np.isin(scene.agents.category, SCORED_CATEGORIES)
        sel &= valid.all(-1) & (valid.shape[1] == T)
        if not sel.any():
            continue
        pred = pset.scene(scene.scenario_id)
        idx = pred.agent_index(scene.agents.track_id[sel])
        traj.append(pred.trajectory[idx])
        gt.append(fut[sel])
        prob.append(pred.mode_probability[idx])
        window.append(np.full(int(sel.sum()), w))
        size.append(np.full(int(sel.sum()), len(scene.agents.track_id)))
        speed.append(np.linalg.norm(scene.agents.velocity[sel, H - 1], axis=-1))
        heading.append(scene.agents.heading[sel, H - 1])
        travel.append(np.linalg.norm(fut[sel, -1] - scene.agents.position[sel, H - 1], axis=-1))
    if not traj:
        raise ValueError("no scored pedestrian with a full future in these scenes")
    return {"traj": np.concatenate(traj), "gt": np.concatenate(gt), "prob": np.concatenate(prob),
            "window": np.concatenate(window), "size": np.concatenate(size), "speed": np.concatenate(speed),
            "heading": np.concatenate(heading), "travel": np.concatenate(travel)}


def protocol_mask(size: np.ndarray, protocol: str) -> np.ndarray:
    """``[N]`` bool: the pedestrians (of windows with ``size [N]`` pedestrians) ``protocol``
    scores (`imr.data.eth_ucy.keep_window`)."""
    return np.array([keep_window(int(n), protocol) for n in size], bool)


def errors(traj: np.ndarray, gt: np.ndarray, prob: np.ndarray, window: np.ndarray) -> dict[str, np.ndarray]:
    """Per-pedestrian errors ``[N]`` of ``traj [N, K, T, 2]`` against ``gt [N, T, 2]`` (module doc);
    the joint ones are spread over the window's pedestrians so that their mean is the metric.
    Displacements and the per-agent metrics are `imr.evaluation.metrics`'s."""
    K = traj.shape[1]
    own = single_agent_errors(traj, gt, prob, ade_of="own")
    av2 = single_agent_errors(traj, gt, prob, ade_of="fde")
    out = {f"minADE{K}": own[f"minADE{K}"], f"minADE{K}_av2": av2[f"minADE{K}"], f"minFDE{K}": av2[f"minFDE{K}"],
           "minADE1": av2["minADE1"], "minFDE1": av2["minFDE1"]}
    ade, fde = displacement_errors(traj, gt)  # [N, K]
    rows = np.arange(len(gt))
    _, inv = np.unique(window, return_inverse=True)
    for name, e in (("ADE", ade), ("FDE", fde)):
        per_world = np.zeros((inv.max() + 1, K))
        np.add.at(per_world, inv, e)  # [W, K] summed over each window's pedestrians
        best_world = per_world.argmin(-1)  # [W]
        out[f"joint{name}{K}"] = e[rows, best_world[inv]]
    return out


def protocol_metrics(pset: Any, scenes: Sequence, num_bootstrap: int = 0,
                     protocols: Sequence[str] = PROTOCOLS) -> dict[str, dict[str, float]]:
    """``{protocol: {metric: mean, metric_ci: [lo, hi], num_pedestrians, num_windows, num_worlds}}``."""
    g = gather(pset, scenes)
    errs = errors(g["traj"], g["gt"], g["prob"], g["window"])
    out = {}
    for protocol in protocols:
        keep = protocol_mask(g["size"], protocol)  # [N]
        row: dict[str, Any] = {k: float(v[keep].mean()) for k, v in errs.items()}
        for k, v in errs.items():
            if num_bootstrap and any(k.startswith(s) for s in BOOTSTRAPPED) and not k.endswith("_av2"):
                row[f"{k}_ci"] = list(bootstrap_interval(v[keep], num_bootstrap))
        row |= {"num_pedestrians": int(keep.sum()), "num_windows": int(np.unique(g["window"][keep]).size),
                "num_worlds": int(g["traj"].shape[1])}
        out[protocol] = row
    return out


def speed_breakdown(pset: Any, scenes: Sequence, edges: Sequence[float] = SPEED_EDGES_MPS,
                    protocol: str = "peers") -> list[dict[str, Any]]:
    """Where the error sits: the pedestrians of ``protocol`` binned by last observed speed
    (``[edges[i-1], edges[i])`` m/s, open at both ends), plus the standing ones (below
    ``edges[0]``) whose final true position is more than `MOVES_AWAY_M` away, and ``all``. One
    row per bin:
    ``label``, ``num`` pedestrians, ``share`` of them, ``minADE{K}`` / ``minFDE{K}`` (the peers'
    definitions, `errors`), ``fde_share`` (the bin's part of the summed minFDE{K}: what the bin
    contributes to the scene's number), ``travel`` (mean metres to the final true position).
    Empty bins get NaN metrics."""
    if list(edges) != sorted(edges) or len(edges) < 1:
        raise ValueError(f"speed edges must be increasing, got {list(edges)}")
    g = gather(pset, scenes)
    keep = protocol_mask(g["size"], protocol)  # [N]
    if not keep.any():
        raise ValueError(f"no pedestrian of these scenes is scored under protocol {protocol!r}")
    g = {k: v[keep] for k, v in g.items()}
    errs = errors(g["traj"], g["gt"], g["prob"], g["window"])
    K = int(g["traj"].shape[1])
    ade, fde = errs[f"minADE{K}"], errs[f"minFDE{K}"]
    bounds = [-np.inf, *edges, np.inf]
    rows = [(f"{lo:g}-{hi:g} m/s" if np.isfinite(lo) and np.isfinite(hi) else
             f"< {hi:g} m/s" if np.isfinite(hi) else f">= {lo:g} m/s",
             (g["speed"] >= lo) & (g["speed"] < hi)) for lo, hi in zip(bounds[:-1], bounds[1:])]
    rows.append((f"< {edges[0]:g} m/s, then moves > {MOVES_AWAY_M:g} m",
                 (g["speed"] < edges[0]) & (g["travel"] > MOVES_AWAY_M)))
    rows.append(("all", np.ones_like(fde, bool)))  # the scene's own minADE / minFDE
    total = float(fde.sum())
    out = []
    for label, sel in rows:
        n = int(sel.sum())
        ade_b, fde_b, travel_b = (float(v[sel].mean()) if n else float("nan") for v in (ade, fde, g["travel"]))
        out.append({"label": label, "num": n, "share": n / len(fde), f"minADE{K}": ade_b, f"minFDE{K}": fde_b,
                    "fde_share": float(fde[sel].sum()) / total if total > 0 else float("nan"), "travel": travel_b})
    return out


def best_worlds(pset: Any, scenes: Sequence, speed_range: tuple[float, float] = (0.0, np.inf),
                protocol: str = "peers") -> dict[str, Any]:
    """How the K worlds cover the pedestrians of ``protocol`` whose last observed speed is in
    ``[lo, hi)``: ``wins [K]`` (share of them whose lowest-FDE world is world k), ``along`` /
    ``across`` (mean absolute end-point error of that world along and across the pedestrian's
    heading at the last observed step, its agent frame's axes, m), ``spread_along`` /
    ``spread_across`` (mean over pedestrians of the standard deviation of the K end points in
    those directions, m) and ``num``."""
    g = gather(pset, scenes)
    keep = protocol_mask(g["size"], protocol) & (g["speed"] >= speed_range[0]) & (g["speed"] < speed_range[1])
    if not keep.any():
        raise ValueError(f"no pedestrian of protocol {protocol!r} with a last observed speed in {list(speed_range)} m/s")
    traj, gt, h = g["traj"][keep], g["gt"][keep], g["heading"][keep]  # [N, K, T, 2], [N, T, 2], [N]
    K = traj.shape[1]
    _, fde = displacement_errors(traj, gt)  # [N, K]
    best = fde.argmin(1)  # [N]
    cos, sin = np.cos(h), np.sin(h)

    def to_agent(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # [N, ..., 2] -> along, across
        c, s_ = cos.reshape((-1,) + (1,) * (d.ndim - 2)), sin.reshape((-1,) + (1,) * (d.ndim - 2))
        return c * d[..., 0] + s_ * d[..., 1], c * d[..., 1] - s_ * d[..., 0]

    err_along, err_across = to_agent(traj[np.arange(len(best)), best, -1] - gt[:, -1])  # [N]
    end_along, end_across = to_agent(traj[:, :, -1])  # [N, K]
    return {"num": int(keep.sum()), "wins": np.bincount(best, minlength=K) / len(best),
            "along": float(np.abs(err_along).mean()), "across": float(np.abs(err_across).mean()),
            "spread_along": float(end_along.std(1).mean()), "spread_across": float(end_across.std(1).mean())}
