"""The oracle "baseline" of the synthetic world: predictions read from the route sidecar.

An `imr synth` scenario folder stores, for every scored agent, the futures it would have driven
on each route open to it and their probabilities (`imr.data.synth.read_sidecar`); the taken one
is the ground truth up to the sensor noise (~0.03 m). That is the limit any model can reach on
this world, so every synthetic table carries it as its top row:

- ``single``: each agent's own K modes are its alternatives in decreasing probability (mode
  probability = the route's), padded with probability 0 by repeating the most probable one;
  world ``k`` has every agent on its ``k``-th mode (world probability = the focal agent's).
- ``multi``: the K most probable joint combinations of the agents' alternatives, assuming the
  agents choose independently (probability = product; exact top-K by a beam over the agents,
  whose prefix argument holds because every factor is positive), renormalised over the K.

Agents without alternatives (not scored, or a sidecar entry missing) keep the base prediction
given to `oracle_predictions` (``imr predict --baseline oracle`` uses constant velocity).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Mapping

import numpy as np

from imr.constants import AV2_NUM_FUTURE, TrackCategory
from imr.data.synth import RouteAlternatives, read_sidecar
from imr.inference.baselines import Baseline
from imr.inference.predict import ScenarioFolders, num_future_of, predict
from imr.inference.predictions import PredictionSet, ScenePrediction, write_predictions

OracleKind = Literal["single", "multi"]
ORACLE_KINDS: tuple[str, ...] = ("single", "multi")


class MissingSidecarError(FileNotFoundError):
    """The oracle was asked for on data without route sidecars (not `imr synth` output)."""


def _by_probability(alt: RouteAlternatives) -> tuple[np.ndarray, np.ndarray]:
    """``(futures [R, T, 2], probabilities [R])`` of the routes with p > 0, most probable first."""
    keep = np.flatnonzero(alt.probabilities > 0)
    order = keep[np.argsort(-alt.probabilities[keep], kind="stable")]
    return alt.futures[order], alt.probabilities[order]


def top_joint_combinations(probs: list[np.ndarray], k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` most probable choices of one option per agent under independence.

    ``probs``: per agent its options' probabilities ``[R_a]`` (all > 0). Returns
    ``(choices [n, A] int64, probability [n])`` with ``n = min(k, prod R_a)``, most probable
    first (ties in a fixed order).
    """
    choices = np.zeros((1, 0), dtype=np.int64)
    logp = np.zeros(1)
    for p in probs:
        lp = logp[:, None] + np.log(np.asarray(p, dtype=np.float64))[None, :]  # [n, R]
        flat = np.argsort(-lp, axis=None, kind="stable")[:k]
        rows, opts = np.unravel_index(flat, lp.shape)
        choices = np.concatenate([choices[rows], opts[:, None]], axis=1)
        logp = lp[rows, opts]
    return choices, np.exp(logp)


def _oracle_scene(base: ScenePrediction, routes: Mapping[str, RouteAlternatives], k: int,
                  kind: OracleKind, focal: str | None) -> ScenePrediction:
    t_f = base.trajectory.shape[2]
    traj = np.repeat(base.trajectory[:, :1], k, axis=1).copy()  # [A, K, T_f, 2]: the base's world 0
    mode_p = np.zeros((base.num_agents, k))
    mode_p[:, 0] = 1.0
    options: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for a, tid in enumerate(base.track_id):
        alt = routes.get(str(tid))
        if alt is not None and (alt.probabilities > 0).any():
            fut, p = _by_probability(alt)
            options[a] = (fut[:, :t_f], p)
    if kind == "single":
        for a, (fut, p) in options.items():
            r = min(len(p), k)
            traj[a, :r] = fut[:r]
            traj[a, r:] = fut[0]
            mode_p[a] = 0.0
            mode_p[a, :r] = p[:r] / p[:r].sum()
        f = base.agent_index([focal])[0] if focal is not None and focal in set(base.track_id) else None
        world_p = mode_p[f] if f is not None else np.full(k, 1.0 / k)
    else:
        agents = sorted(options)
        choices, p = top_joint_combinations([options[a][1] for a in agents], k)
        n = len(p)
        world_p = np.zeros(k)
        world_p[:n] = p / p.sum()
        for j, a in enumerate(agents):
            fut = options[a][0]
            traj[a, :n] = fut[choices[:, j]]
            traj[a, n:] = fut[choices[0, j]]  # padding worlds (probability 0): the best one
        mode_p = np.repeat(world_p[None], base.num_agents, 0)
    return ScenePrediction(base.scenario_id, base.track_id, base.category, traj, world_p, mode_p)


def oracle_predictions(base: PredictionSet, folders: Mapping[str, Path], num_worlds: int = 6,
                       kind: OracleKind = "multi") -> PredictionSet:
    """The oracle of ``kind`` for every scene of ``base`` (whose agents and fallback
    trajectories it keeps), reading ``folders[scenario_id]``'s sidecar.

    Raises `MissingSidecarError` naming the folder when a scene has no sidecar.
    """
    if kind not in ORACLE_KINDS:
        raise ValueError(f"oracle kind {kind!r}: use one of {list(ORACLE_KINDS)}")
    if num_worlds < 1:
        raise ValueError(f"oracle: num_worlds={num_worlds} must be >= 1")
    scenes = []
    for s in base:
        folder = folders.get(s.scenario_id)
        if folder is None:
            raise MissingSidecarError(f"scenario {s.scenario_id}: no scenario folder to read a route sidecar from")
        try:
            routes = read_sidecar(folder)
        except FileNotFoundError as e:
            raise MissingSidecarError(
                f"{e}; the oracle needs synthetic data written by `imr synth` (real AV2 and "
                "ETH/UCY have no alternative futures)") from None
        focal = next((str(t) for t, c in zip(s.track_id, s.category) if c == TrackCategory.FOCAL_TRACK), None)
        scenes.append(_oracle_scene(s, routes, num_worlds, kind, focal))
    out = PredictionSet(scenes, num_worlds=num_worlds, num_future=base.num_future,
                        source=f"oracle:{kind}(K={num_worlds})")
    out.validate("oracle")
    return out


def predict_oracle(scenes, out: str | Path | None, num_worlds: int = 6, kind: OracleKind = "multi",
                   limit: int | None = None) -> PredictionSet:
    """``imr predict --baseline oracle``: the oracle of ``kind`` on ``scenes`` (scenario folders,
    `imr.inference.predict.open_scenes`), over a constant-velocity base for the agents without
    alternatives; written to ``out`` when given."""
    if not isinstance(scenes, ScenarioFolders):
        raise MissingSidecarError(
            "the oracle reads the route sidecars of scenario folders; give --data the `imr synth` "
            "folder (not its `imr prep` cache)")
    t_f, dt = num_future_of(scenes, AV2_NUM_FUTURE)
    base = predict(Baseline("constant_velocity", t_f, 1, dt), scenes, None, progress=False, limit=limit)
    folders = {f.name: f for f in scenes.folders}
    pset = oracle_predictions(base, folders, num_worlds, kind)
    if out is not None:
        write_predictions(pset, out)
    return pset


def oracle_metrics(joint: dict, own: dict) -> dict:
    """The oracle's table row from `imr.evaluation.evaluate` results of its two files: every
    group of the ``multi`` file's (``joint``) but the single-agent one, which comes from the
    ``single`` file (``own``)."""
    return {k: v for k, v in joint.items() if k != "single"} | {"single": own["single"]}
