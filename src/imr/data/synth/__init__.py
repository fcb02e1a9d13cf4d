"""Synthetic AV2 world: procedural intersections and rule-based traffic in the exact AV2 layout,
plus a route sidecar with every scored agent's alternative futures and their probabilities.

Per scenario folder ``<id>/``: ``scenario_<id>.parquet`` (official 16 columns),
``log_map_archive_<id>.json`` (official map keys) and ``routes_<id>.json``::

    {"scenario_id": str, "method": str, "agents": {track_id: {
        "routes": [maneuver, ...], "probabilities": [R], "taken": int,
        "futures": [R][60][2] (global x, y, steps 50..109, noise-free), "branch_step": int}}}

for the focal and every scored track (see `imr.data.synth.scenario` for how alternatives are
re-simulated). Content: 3-/4-way intersections with 1-2 lanes a direction (`roads`), IDM
traffic with first-come yielding at the stop line, walkers on crosswalks, parked cars and
static clutter (`traffic`). Scenario ``k`` of seed ``s`` depends only on ``(s, k)``.

Public API: `generate_dataset`, `generate_scenario`, `read_sidecar`, `RouteAlternatives`,
`dataset_stats`, `scenario_id`.
"""

from __future__ import annotations

import multiprocessing as mp
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import orjson
from tqdm import tqdm

from imr.constants import AV2_NUM_FUTURE
from imr.data.synth.scenario import generate_scenario, scenario_id
from imr.data.synth.stats import dataset_stats
from imr.data.synth.writer import SIDECAR_PREFIX, write_scenario

__all__ = ["RouteAlternatives", "dataset_stats", "generate_dataset", "generate_scenario",
           "read_sidecar", "scenario_id"]


@dataclass(frozen=True)
class RouteAlternatives:
    """The futures one agent would have driven on each route open to it at step 49."""

    futures: np.ndarray  # [R, 60, 2] float64, global frame, steps 50..109, noise-free
    probabilities: np.ndarray  # [R] float64, sums to 1
    taken: int  # index of the route actually driven
    routes: tuple[str, ...]  # maneuver names ("straight", "left", "right", "walk")
    branch_step: int  # first step inside the intersection (-1: never)


def read_sidecar(scenario_dir: str | Path) -> dict[str, RouteAlternatives]:
    """``routes_<id>.json`` of a synthetic scenario folder -> {track id: RouteAlternatives}."""
    scenario_dir = Path(scenario_dir)
    path = scenario_dir / f"{SIDECAR_PREFIX}{scenario_dir.name}.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no route sidecar (is {scenario_dir} an `imr synth` folder?)")
    try:
        agents = orjson.loads(path.read_bytes())["agents"]
    except (orjson.JSONDecodeError, KeyError) as e:
        raise ValueError(f"{path}: not a route sidecar ({e}); regenerate with `imr synth`") from e
    out = {}
    for tid, a in agents.items():
        fut = np.asarray(a["futures"], np.float64)
        prob = np.asarray(a["probabilities"], np.float64)
        if fut.ndim != 3 or fut.shape[1:] != (AV2_NUM_FUTURE, 2) or prob.shape != fut.shape[:1]:
            raise ValueError(f"{path}: track {tid} has futures {fut.shape} / probabilities {prob.shape}")
        out[tid] = RouteAlternatives(fut, prob, int(a["taken"]), tuple(a["routes"]), int(a["branch_step"]))
    return out


def _one(job: tuple[int, int, str]) -> str:
    seed, index, out = job
    return write_scenario(generate_scenario(seed, index), Path(out)).name


def generate_dataset(out_dir: str | Path, num: int, seed: int, workers: int = 1,
                     index_offset: int = 0, progress: bool = True) -> list[str]:
    """Write scenarios ``index_offset .. index_offset + num - 1`` of dataset ``seed`` into
    ``out_dir``; returns their ids in index order. Output bytes do not depend on ``workers``."""
    jobs = [(seed, index_offset + k, str(out_dir)) for k in range(num)]
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    bar = dict(total=num, desc="synth", unit="scene", file=sys.stderr, disable=not progress)
    if workers <= 1:
        return [_one(j) for j in tqdm(jobs, **bar)]
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    with ctx.Pool(workers) as pool:
        return list(tqdm(pool.imap(_one, jobs, chunksize=4), **bar))
