"""Official Argoverse 2 leaderboard submission files from a `PredictionSet`.

The file is the parquet that ``av2.datasets.motion_forecasting.eval.submission.
ChallengeSubmission.from_parquet`` reads: one row per (scenario, track, world) with columns
``scenario_id`` (string), ``track_id`` (string), ``probability`` (double),
``predicted_trajectory_x`` / ``predicted_trajectory_y`` (list<double>, 60 values, global frame).

- ``benchmark="multi"``: every SCORED and FOCAL track of each scene, all K worlds, with the
  scene's world probabilities. The official reader sorts all rows by probability (an unstable
  sort) and takes a scene's probabilities from its last track, so worlds stay aligned across
  tracks only if every track carries the same probabilities in the same order and no two worlds
  of a scene tie. Rows are written in descending probability; exact ties are broken by adding
  ``1e-9 * (K - 1 - rank)`` and renormalising (a change far below any metric's resolution).
- ``benchmark="single"``: the focal track only, its K modes with its mode probabilities.

Refused, with the scene named: NaN/inf coordinates, K > 6, a horizon other than 60 steps,
negative probabilities or ones whose sum is off 1 by more than `SUM_TOLERANCE` (smaller float
error is renormalised away), and missing tracks: the scored/focal tracks (multi) or the focal
track (single) that ``required`` (scenario id -> track ids, e.g. `required_tracks(scenes)`)
lists, or else that the predictions' own ``category`` marks.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Collection, Iterable, Literal, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from imr.constants import AV2_MAX_WORLDS, AV2_NUM_FUTURE, SCORED_CATEGORIES, TrackCategory
from imr.data.scene import Scene
from imr.io import atomic_output
from imr.inference.predictions import PredictionSet, ScenePrediction

SUM_TOLERANCE = 1e-3  # |sum(p) - 1| above this is refused; below it p is renormalised
TIE_EPS = 1e-9  # step used to break exact probability ties
_SCENES_PER_ROW_GROUP = 2000


class SubmissionError(ValueError):
    """Predictions that would make an invalid or mis-scored leaderboard file."""


def required_tracks(scenes: Iterable[Scene], benchmark: Literal["multi", "single"]) -> dict[str, list[str]]:
    """Scenario id -> the track ids a submission must contain (scored + focal, or focal only)."""
    out = {}
    for s in scenes:
        if benchmark == "single":
            out[s.scenario_id] = [str(s.agents.track_id[s.focal_index])] if s.focal_index >= 0 else []
        else:
            out[s.scenario_id] = [str(t) for t in s.agents.track_id[np.isin(s.agents.category, SCORED_CATEGORIES)]]
    return out


def _probabilities(p: np.ndarray, where: str) -> np.ndarray:
    """Checked, normalised ``p [K]``; refuse negatives and sums off by more than `SUM_TOLERANCE`."""
    p = np.asarray(p, dtype=np.float64)
    if not np.isfinite(p).all() or (p < 0).any():
        raise SubmissionError(f"{where}: probabilities must be finite and >= 0, got {p.tolist()}")
    total = p.sum()
    if abs(total - 1.0) > SUM_TOLERANCE:
        raise SubmissionError(
            f"{where}: probabilities sum to {total:.6f}, more than {SUM_TOLERANCE} away from 1; "
            "normalise them (softmax of the logits) before submitting"
        )
    return p / total


def _untie(p: np.ndarray) -> np.ndarray:
    """``p [K]`` sorted descending with exact ties broken (see the module docstring)."""
    if len(np.unique(p)) == len(p):
        return p
    K = len(p)
    p = (p + TIE_EPS * np.arange(K - 1, -1, -1)) / (1.0 + TIE_EPS * K * (K - 1) / 2)
    if len(np.unique(p)) != K:  # pragma: no cover - cannot happen for p in [0, 1]
        raise SubmissionError(f"could not break probability ties in {p.tolist()}")
    return p


def _scene_rows(
    s: ScenePrediction, benchmark: str, required: Collection[str] | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(track ids [n], probabilities [K], trajectories [n, K, T_f, 2]) of one scene, worlds sorted."""
    where = f"scenario {s.scenario_id}"
    if required is not None:
        tracks = [str(t) for t in required]
        if benchmark == "single" and len(tracks) != 1:
            raise SubmissionError(f"{where}: the single-agent benchmark needs exactly one focal track, required lists {tracks}")
        have = set(map(str, s.track_id))
        missing = [t for t in tracks if t not in have]
        if missing:
            what = "focal" if benchmark == "single" else "scored/focal"
            raise SubmissionError(f"{where}: {what} tracks {missing} have no prediction; predict every one of them")
        idx = s.agent_index(tracks)
    else:
        cats = (int(TrackCategory.FOCAL_TRACK),) if benchmark == "single" else SCORED_CATEGORIES
        idx = np.flatnonzero(np.isin(s.category, cats))
        if len(idx) == 0 or (benchmark == "single" and len(idx) != 1):
            raise SubmissionError(
                f"{where}: the predictions mark {len(idx)} {'focal' if benchmark == 'single' else 'scored/focal'} "
                "tracks; pass the ground-truth scenes (or required track ids) to say which tracks to submit"
            )
    if benchmark == "single":
        p = _probabilities(s.mode_probability[idx[0]], f"{where}: mode probabilities of track {s.track_id[idx[0]]}")
    else:
        p = _probabilities(s.world_probability, f"{where}: world probabilities")
    traj = s.trajectory[idx]  # [n, K, T_f, 2]
    if not np.isfinite(traj).all():
        raise SubmissionError(f"{where}: trajectories hold NaN or inf; fix the model output before submitting")
    order = np.argsort(-p, kind="stable")  # worlds by descending probability
    return s.track_id[idx].astype(str), _untie(p[order]), traj[:, order]


def write_submission(
    pset: PredictionSet,
    benchmark: Literal["multi", "single"],
    out: str | os.PathLike,
    required: Mapping[str, Collection[str]] | None = None,
    scenes: Iterable[Scene] | None = None,
) -> Path:
    """Write ``pset`` as an AV2 ``benchmark`` submission parquet at ``out`` (atomically).

    ``required`` (scenario id -> track ids) or ``scenes`` (the split's Scenes) name the tracks
    that must be submitted; with neither, the predictions' ``category`` decides. With either,
    every listed scenario must be predicted and no other may appear.
    """
    if benchmark not in ("multi", "single"):
        raise ValueError(f"benchmark must be 'multi' or 'single', got {benchmark!r}")
    if pset.num_worlds > AV2_MAX_WORLDS:
        raise SubmissionError(f"{pset.num_worlds} worlds per scene; the leaderboard accepts at most {AV2_MAX_WORLDS}")
    if pset.num_future != AV2_NUM_FUTURE:
        raise SubmissionError(f"predictions cover {pset.num_future} steps; the AV2 leaderboard expects {AV2_NUM_FUTURE}")
    if scenes is not None:
        required = required_tracks(scenes, benchmark)
    if required is not None:
        ids = set(pset.scenario_ids)
        missing, extra = sorted(set(required) - ids), sorted(ids - set(required))
        if missing:
            raise SubmissionError(f"{len(missing)} scenarios have no prediction (first: {missing[:3]}); predict the whole split")
        if extra:
            raise SubmissionError(f"{len(extra)} predicted scenarios are not in the split (first: {extra[:3]}); predict the right split")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    schema = pa.schema([
        ("scenario_id", pa.string()), ("track_id", pa.string()), ("probability", pa.float64()),
        ("predicted_trajectory_x", pa.list_(pa.float64())), ("predicted_trajectory_y", pa.list_(pa.float64())),
    ])
    with atomic_output(out) as tmp, pq.ParquetWriter(tmp, schema) as writer:
        for start in range(0, len(pset.scenes), _SCENES_PER_ROW_GROUP):
            chunk = pset.scenes[start : start + _SCENES_PER_ROW_GROUP]
            rows = [_scene_rows(s, benchmark, None if required is None else required[s.scenario_id]) for s in chunk]
            writer.write_table(_table(chunk, rows, schema))
    return out


def _table(chunk: list[ScenePrediction], rows: list[tuple], schema: pa.Schema) -> pa.Table:
    """Rows (scene, track, world) of a chunk of scenes as one arrow table."""
    sid, tid, prob, xy = [], [], [], []
    for s, (tracks, p, traj) in zip(chunk, rows):
        n, K, T = traj.shape[:3]
        sid.append(np.full(n * K, s.scenario_id, dtype=object))
        tid.append(np.repeat(tracks.astype(object), K))
        prob.append(np.tile(p, n))
        xy.append(traj.reshape(n * K, T, 2))
    xy_all = np.concatenate(xy)  # [R, T, 2]
    R, T = xy_all.shape[:2]
    offsets = pa.array(np.arange(R + 1, dtype=np.int32) * T)

    def lists(v: np.ndarray) -> pa.Array:
        return pa.ListArray.from_arrays(offsets, pa.array(np.ascontiguousarray(v).reshape(-1), pa.float64()))

    return pa.Table.from_arrays(
        [pa.array(np.concatenate(sid), pa.string()), pa.array(np.concatenate(tid), pa.string()),
         pa.array(np.concatenate(prob), pa.float64()), lists(xy_all[..., 0]), lists(xy_all[..., 1])],
        schema=schema,
    )


def check_with_av2(path: str | os.PathLike):
    """Read ``path`` back with the official ``ChallengeSubmission.from_parquet`` (validates it)."""
    # lazy: av2 is an optional extra (pip install imr[av2]); only this check needs it
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    return ChallengeSubmission.from_parquet(Path(path))
