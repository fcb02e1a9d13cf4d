"""Score a `PredictionSet` against ground-truth scenes with the AV2 metrics (`imr.evaluation.metrics`).

Which agents count:
- multi-agent: every SCORED or FOCAL track whose whole future (``T_f`` steps) is observed;
  worlds are shared by all of them. A scene without such tracks is skipped.
- single-agent: the focal track (its valid future steps; see `imr.evaluation.metrics`). Scenes without a
  focal track (ETH/UCY) are skipped.
Both need these tracks in the predictions; a missing one is an error, not a silent skip.

On the synthetic world the scenario folders carry a sidecar with every scored agent's
alternative route futures and their probabilities (`imr.data.synth.read_sidecar`); then
``synthetic`` also reports mode coverage: the share of alternatives with probability > 0 whose
end point some world reaches within 2 m (``mode_coverage``; ``mode_coverage_weighted`` weights
them by their probabilities), over the scored agents (the focal one only with
``benchmark="single"``). ``collision_rate`` (every multi-agent run): the share of
(scored actor, world) pairs, over all K worlds, in which the actor comes within 1 m of another
scored actor; ``gt_collision_rate`` is the same on the ground truth, for reference.

``plausibility`` (multi-agent, scenario folders whose map has drivable areas: real AV2 and the
synthetic world; caches do not keep them): over the scored road vehicles
(`imr.evaluation.drivable.ROAD_VEHICLE_TYPES`, pedestrians and cyclists apart), ``dac`` = the
share of (agent, world) trajectories that stay inside the drivable area at every step (Argoverse
1's DAC), ``dac_weighted`` = the same with each agent's worlds weighted by their probabilities,
``offroad_end`` / ``offroad_end_weighted`` = the share of end points off it, and ``gt_dac`` /
``gt_offroad_end`` for the ground truth; over every scored actor, ``path_ratio`` = mean path
length over start-to-end displacement (trajectories moving at least 5 m; 1 = straight) and
``gt_path_ratio``; ``heading_change`` = mean absolute change of direction per step in degrees
(the same trajectories; a wiggle is large, a smooth turn small) and ``gt_heading_change``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Literal, Mapping

import numpy as np

from imr.constants import AV2_MISS_THRESHOLD_M, SCORED_CATEGORIES
from imr.data.av2 import read_scenario, scenario_folders
from imr.data.cache import SceneCache
from imr.data.scene import Scene
from imr.evaluation.drivable import ROAD_VEHICLE_TYPES, drivable_compliance, heading_change, path_ratio
from imr.evaluation.metrics import (
    AdeOf,
    Pooling,
    aggregate_world_errors,
    collisions,
    single_agent_metrics,
    world_errors,
)
from imr.inference.predictions import PredictionSet, ScenePrediction, read_predictions

Benchmark = Literal["multi", "single", "both"]
METRICS_VERSION = 2
"""Bumped whenever `evaluate` reports a new or changed number (2: ``heading_change``); metrics
cached by an earlier version (`imr.experiments.runner.Workspace.metrics`) are recomputed."""


class EvaluationError(ValueError):
    """Predictions and ground truth that do not fit together; the message says how."""


# --- ground truth -------------------------------------------------------------------------


@dataclass
class GroundTruth:
    """Lazily read ground truth: iterating yields ``(Scene, routes or None)``.

    ``routes`` maps track id -> `RouteAlternatives` (synthetic scenario folders only).
    """

    path: Path
    kind: Literal["cache", "folders"]
    folders: list[Path]

    def __iter__(self) -> Iterator[tuple[Scene, dict | None]]:
        if self.kind == "cache":
            cache = SceneCache(self.path)
            for i in range(len(cache)):
                yield cache[i], None
            return
        for folder in self.folders:
            yield read_scenario(folder), _read_routes(folder)


def _read_routes(folder: Path) -> dict | None:
    """The synthetic route sidecar of a scenario folder, or None where there is none."""
    try:  # lazy: imr.data.synth loads torch, which scoring does not need otherwise
        from imr.data.synth import read_sidecar
    except ImportError:
        return None
    try:
        return read_sidecar(folder)
    except FileNotFoundError:
        return None


def load_ground_truth(path: str | os.PathLike) -> GroundTruth:
    """Ground truth from a scene cache (``imr prep`` output), one scenario folder, or a folder of them."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: ground truth not found; give a scenario folder, a folder of them, or a cache")
    if (path / "index.json").is_file():
        return GroundTruth(path, "cache", [])
    folders = scenario_folders(path)
    if not folders:
        raise EvaluationError(
            f"{path}: no scenario folders (scenario_<id>.parquet) and no cache index.json inside; "
            "point at an AV2 split folder, a synthetic output folder, or an `imr prep` cache"
        )
    return GroundTruth(path, "folders", folders)


# --- one scene ----------------------------------------------------------------------------


def _future(scene: Scene, T_f: int, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth future ``[A, T_f, 2]`` and validity ``[A, T_f]`` of every track."""
    if scene.num_future == 0:
        raise EvaluationError(f"{where}: the ground truth has no future steps (a test split?); it cannot be scored")
    if scene.num_future != T_f:
        raise EvaluationError(
            f"{where}: predictions cover {T_f} future steps, the ground truth {scene.num_future}; "
            "predict with the dataset's horizon"
        )
    H = scene.num_history
    return scene.agents.position[:, H : H + T_f], scene.agents.valid[:, H : H + T_f]


def _take(pred: ScenePrediction, track_ids: np.ndarray, what: str, where: str) -> np.ndarray:
    try:
        return pred.agent_index(track_ids)
    except KeyError:
        have = set(map(str, pred.track_id))
        missing = [str(t) for t in track_ids if str(t) not in have]
        raise EvaluationError(
            f"{where}: {what} tracks {missing} have no prediction; predict every scored/focal track"
        ) from None


def _coverage(traj: np.ndarray, routes: dict, tracks: np.ndarray, threshold: float) -> tuple[float, float, float, float]:
    """(covered, total, covered probability, total probability) of the route alternatives.

    ``traj [M, K, T_f, 2]`` of the scored ``tracks [M]``.
    """
    covered = total = p_cov = p_tot = 0.0
    for m, tid in enumerate(tracks):
        alt = routes.get(str(tid))
        if alt is None:
            continue
        prob = np.asarray(alt.probabilities, dtype=np.float64)  # [R]
        ends = np.asarray(alt.futures, dtype=np.float64)[prob > 0, -1]  # [R', 2]
        hit = np.linalg.norm(traj[m, None, :, -1] - ends[:, None], axis=-1).min(-1) <= threshold  # [R']
        covered, total = covered + hit.sum(), total + len(hit)
        p_cov, p_tot = p_cov + prob[prob > 0][hit].sum(), p_tot + prob[prob > 0].sum()
    return covered, total, p_cov, p_tot


# --- the whole set ------------------------------------------------------------------------


def evaluate(
    pset: PredictionSet,
    ground_truth: GroundTruth | Iterable[Scene] | Iterable[tuple[Scene, dict | None]],
    benchmark: Benchmark = "both",
    ade_of: AdeOf = "fde",
    pooling: Pooling = "actor",
    partial: bool = False,
) -> dict:
    """Metrics of ``pset`` on ``ground_truth`` (Scenes, or ``(Scene, routes)`` pairs, or `GroundTruth`).

    Returns ``{"multi": {...}, "single": {...}, "synthetic": {...}, "num_scenes": n}`` (the
    benchmarks asked for; ``synthetic`` only where route sidecars exist). Every predicted scene
    must be in the ground truth; with ``partial=False`` every ground-truth scene that has tracks to
    score must also be predicted.
    """
    if benchmark not in ("multi", "single", "both"):
        raise ValueError(f"benchmark must be 'multi', 'single' or 'both', got {benchmark!r}")
    do_multi, do_single = benchmark in ("multi", "both"), benchmark in ("single", "both")
    K, T_f = pset.num_worlds, pset.num_future
    predicted = {s.scenario_id for s in pset}
    seen: set[str] = set()
    unpredicted: list[str] = []
    worlds, singles = [], []
    cov = np.zeros(4)
    coll_pred = coll_gt = coll_n = 0
    plaus = _Plausibility()

    for item in ground_truth:
        scene, routes = item if isinstance(item, tuple) else (item, None)
        sid = scene.scenario_id
        where = f"scenario {sid}"
        if sid not in predicted:
            cat, valid = scene.agents.category, scene.agents.valid[:, scene.num_history :]
            if (np.isin(cat, SCORED_CATEGORIES) & valid.any(-1)).any():
                unpredicted.append(sid)
            continue
        seen.add(sid)
        pred = pset.scene(sid)
        gt, gt_valid = _future(scene, T_f, where)
        category = scene.agents.category
        if do_multi:
            scored = np.flatnonzero(np.isin(category, SCORED_CATEGORIES) & gt_valid.all(-1))
            if len(scored):
                tracks = scene.agents.track_id[scored]
                idx = _take(pred, tracks, "scored/focal", where)
                traj = pred.trajectory[idx]  # [M, K, T_f, 2]
                worlds.append(world_errors(traj, gt[scored], pred.world_probability, ade_of=ade_of))
                coll_pred += int(collisions(traj).sum())
                coll_gt += int(collisions(gt[scored][:, None]).sum())
                coll_n += len(scored)
                if routes:
                    cov += _coverage(traj, routes, tracks, AV2_MISS_THRESHOLD_M)
                plaus.add(scene, scored, traj, gt[scored], pred.world_probability)
        if do_single and scene.focal_index >= 0 and gt_valid[scene.focal_index].any():
            f = scene.focal_index
            (i,) = _take(pred, scene.agents.track_id[f : f + 1], "focal", where)
            if routes and not do_multi:
                cov += _coverage(pred.trajectory[i : i + 1], routes, scene.agents.track_id[f : f + 1], AV2_MISS_THRESHOLD_M)
            singles.append((pred.trajectory[i], gt[f], gt_valid[f], pred.mode_probability[i]))

    missing = sorted(predicted - seen)
    if missing:
        raise EvaluationError(
            f"{len(missing)} predicted scenario ids are not in the ground truth (first: {missing[:3]}); "
            "evaluate on the data the predictions were made for"
        )
    if unpredicted and not partial:
        raise EvaluationError(
            f"{len(unpredicted)} ground-truth scenarios with scored tracks have no prediction "
            f"(first: {unpredicted[:3]}); predict them, or pass partial=True (--partial) to score a subset"
        )
    out: dict = {"num_scenes": len(seen), "num_worlds": K, "num_future": T_f}
    if do_multi:
        out["multi"] = aggregate_world_errors(worlds, K, pooling) if worlds else {"num_scenes": 0}
        if coll_n:
            out["multi"]["collision_rate"] = coll_pred / (coll_n * K)
            out["multi"]["gt_collision_rate"] = coll_gt / coll_n
    if do_single:
        out["single"] = _aggregate_single(singles, ade_of)
    if plaus.num_actors:
        out["plausibility"] = plaus.result()
    if cov[1] > 0:
        out["synthetic"] = {
            "mode_coverage": float(cov[0] / cov[1]),
            "mode_coverage_weighted": float(cov[2] / cov[3]) if cov[3] > 0 else float("nan"),
            "num_alternatives": int(cov[1]),
        }
    return out


class _Plausibility:
    """Running sums of the ``plausibility`` group (see the module docstring)."""

    def __init__(self) -> None:
        self.sums = dict.fromkeys(("dac", "dac_weighted", "offroad_end", "offroad_end_weighted",
                                   "gt_dac", "gt_offroad_end"), 0.0)
        self.num_vehicles = 0
        self.ratios: list[np.ndarray] = []
        self.gt_ratios: list[np.ndarray] = []
        self.turns: list[np.ndarray] = []
        self.gt_turns: list[np.ndarray] = []
        self.num_actors = 0

    def add(self, scene: Scene, scored: np.ndarray, traj: np.ndarray, gt: np.ndarray,
            world_p: np.ndarray) -> None:
        """``scored [M]`` agent indices, ``traj [M, K, T_f, 2]``, ``gt [M, T_f, 2]``, ``world_p [K]``."""
        start = scene.agents.position[scored, scene.num_history - 1]  # [M, 2]
        self.ratios.append(path_ratio(traj, start).ravel())
        self.gt_ratios.append(path_ratio(gt[:, None], start).ravel())
        self.turns.append(heading_change(traj, start).ravel())
        self.gt_turns.append(heading_change(gt[:, None], start).ravel())
        self.num_actors += len(scored)
        areas = scene.map.drivable_areas
        road = np.isin(scene.agents.type[scored], list(ROAD_VEHICLE_TYPES))
        if not areas or not road.any():
            return
        ok, off = drivable_compliance(traj[road], areas)  # [V, K]
        gt_ok, gt_off = drivable_compliance(gt[road][:, None], areas)  # [V, 1]
        s = self.sums
        s["dac"] += ok.mean(-1).sum()
        s["dac_weighted"] += (ok * world_p).sum(-1).sum()
        s["offroad_end"] += off.mean(-1).sum()
        s["offroad_end_weighted"] += (off * world_p).sum(-1).sum()
        s["gt_dac"] += gt_ok.sum()
        s["gt_offroad_end"] += gt_off.sum()
        self.num_vehicles += int(road.sum())

    def result(self) -> dict:
        out: dict = {}
        if self.num_vehicles:
            out |= {k: float(v / self.num_vehicles) for k, v in self.sums.items()}
        for name, parts in (("path_ratio", self.ratios), ("gt_path_ratio", self.gt_ratios),
                            ("heading_change", self.turns), ("gt_heading_change", self.gt_turns)):
            v = np.concatenate(parts)
            out[name] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
        return out | {"num_road_vehicles": self.num_vehicles}


def _aggregate_single(rows: list[tuple], ade_of: AdeOf) -> dict:
    """`single_agent_metrics` of the focal tracks ``rows = [(traj [K,T,2], gt [T,2], valid [T], prob [K])]``."""
    if not rows:
        return {"num_agents": 0}
    traj, gt, valid, prob = (np.stack(x) for x in zip(*rows))
    return single_agent_metrics(traj, gt, prob, valid, ade_of)


def evaluate_paths(
    predictions: str | os.PathLike, data: str | os.PathLike, benchmark: Benchmark = "both", **kwargs
) -> dict:
    """`evaluate` of a prediction file on a data folder or cache (what ``imr eval`` calls)."""
    return evaluate(read_predictions(predictions), load_ground_truth(data), benchmark, **kwargs)


def format_results(results: Mapping) -> str:
    """The results as aligned ``benchmark  metric  value`` lines, for the terminal."""
    lines = []
    for group in ("multi", "single", "synthetic", "plausibility"):
        for k, v in results.get(group, {}).items():
            lines.append(f"{group:<10} {k:<18} {v:.4f}" if isinstance(v, float) else f"{group:<10} {k:<18} {v}")
    return "\n".join(lines)
