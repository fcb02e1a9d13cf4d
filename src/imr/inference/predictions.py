"""`PredictionSet`: the one prediction format, in the global city frame.

``imr predict`` writes it, and ``eval``, ``submit``, ``ensemble`` and ``viz`` read it. Model
output (agent frames, logits) is converted to it exactly once, in :func:`from_model_output`.

Per scene ``s`` with ``A_s`` predicted agents, ``K`` worlds and ``T_f`` future steps:
the same trajectory tensor ``[A_s, K, T_f, 2]`` serves both benchmarks. Read along ``K`` with
``world_probability [K]`` it is a set of joint worlds (multi-agent); read per agent with
``mode_probability [A_s, K]`` it is that agent's marginal modes (single-agent).

On disk: one parquet file, one row per (scenario, agent); see ``docs/prediction_format.md``.
This module needs numpy and pyarrow only (torch is imported inside `from_model_output`).
"""

from __future__ import annotations

import os
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from imr.io import atomic_output

if TYPE_CHECKING:  # pragma: no cover
    from imr.batch import Batch, Prediction

FORMAT_NAME = "imr-predictions"
FORMAT_VERSION = 1
PROBABILITY_TOLERANCE = 1e-6  # |sum - 1| allowed in a valid file
_SCENES_PER_ROW_GROUP = 1000
_META_PREFIX = "imr."
COLUMNS = ("scenario_id", "track_id", "category", "trajectory", "mode_probability", "world_probability")


class PredictionFormatError(ValueError):
    """A prediction file or `PredictionSet` that breaks the format; the message says how."""


@dataclass
class ScenePrediction:
    """Predictions for one scene, global frame. ``A`` predicted agents, ``K`` worlds."""

    scenario_id: str
    track_id: np.ndarray  # [A] str (object dtype)
    category: np.ndarray  # [A] int64, constants.TrackCategory (-1 unknown)
    trajectory: np.ndarray  # [A, K, T_f, 2] float64, global frame
    world_probability: np.ndarray  # [K] float64, sums to 1
    mode_probability: np.ndarray  # [A, K] float64, each row sums to 1

    @property
    def num_agents(self) -> int:
        return int(self.track_id.shape[0])

    def agent_index(self, track_ids) -> np.ndarray:
        """``[n]`` indices of ``track_ids`` in this scene; KeyError naming the missing ones."""
        lookup = {str(t): i for i, t in enumerate(self.track_id)}
        missing = [str(t) for t in track_ids if str(t) not in lookup]
        if missing:
            raise KeyError(f"scene {self.scenario_id}: no prediction for tracks {missing}")
        return np.array([lookup[str(t)] for t in track_ids], dtype=np.int64)


@dataclass
class PredictionSet:
    """Predictions for many scenes plus file-level metadata."""

    scenes: list[ScenePrediction]
    num_worlds: int  # K
    num_future: int  # T_f
    iteration: int = -1  # decoder iteration the trajectories come from (-1: unknown/last)
    source: str = ""  # model / checkpoint that produced them (free text)
    _by_id: dict[str, int] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __len__(self) -> int:
        return len(self.scenes)

    def __iter__(self) -> Iterator[ScenePrediction]:
        return iter(self.scenes)

    @property
    def scenario_ids(self) -> list[str]:
        return [s.scenario_id for s in self.scenes]

    def scene(self, scenario_id: str) -> ScenePrediction:
        """The prediction of ``scenario_id``; KeyError if absent."""
        if len(self._by_id) != len(self.scenes):
            self._by_id = {s.scenario_id: i for i, s in enumerate(self.scenes)}
        if scenario_id not in self._by_id:
            raise KeyError(f"no prediction for scenario {scenario_id}")
        return self.scenes[self._by_id[scenario_id]]

    def validate(self, where: str = "PredictionSet") -> None:
        """Raise `PredictionFormatError` (naming ``where``) unless every scene is consistent."""
        K, T = self.num_worlds, self.num_future
        seen: set[str] = set()
        for s in self.scenes:
            at = f"{where}: scene {s.scenario_id}"
            if s.scenario_id in seen:
                raise PredictionFormatError(f"{at}: appears twice; each scene must be listed once")
            seen.add(s.scenario_id)
            A = s.num_agents
            if A == 0:
                raise PredictionFormatError(f"{at}: no predicted agents; drop the scene instead")
            if len(set(map(str, s.track_id))) != A:
                raise PredictionFormatError(f"{at}: duplicate track ids {list(s.track_id)}")
            for name, arr, shape in (
                ("category", s.category, (A,)),
                ("trajectory", s.trajectory, (A, K, T, 2)),
                ("world_probability", s.world_probability, (K,)),
                ("mode_probability", s.mode_probability, (A, K)),
            ):
                if tuple(arr.shape) != shape:
                    raise PredictionFormatError(
                        f"{at}: {name} has shape {tuple(arr.shape)}, expected {shape} (K={K}, T_f={T})"
                    )
            if not np.isfinite(s.trajectory).all():
                raise PredictionFormatError(f"{at}: trajectory holds NaN or inf")
            _check_probabilities(s.world_probability[None], f"{at}: world_probability")
            _check_probabilities(s.mode_probability, f"{at}: mode_probability")


def _check_probabilities(p: np.ndarray, what: str) -> None:
    """``p [n, K]``: finite, >= 0, rows summing to 1 within `PROBABILITY_TOLERANCE`."""
    if not np.isfinite(p).all() or (p < 0).any():
        raise PredictionFormatError(f"{what}: probabilities must be finite and >= 0, got {p.tolist()}")
    err = np.abs(p.sum(-1) - 1.0)
    if (err > PROBABILITY_TOLERANCE).any():
        bad = p[int(err.argmax())]
        raise PredictionFormatError(
            f"{what}: probabilities sum to {bad.sum():.9f}, not 1; normalise them (softmax of the logits)"
        )


# --- parquet I/O ------------------------------------------------------------------------


def _stack(parts: list[np.ndarray], row_shape: tuple, dtype) -> np.ndarray:
    """Per-scene arrays ``[A_s, ...]`` as one ``[R, *row_shape]`` array (R = all agents)."""
    rows = [np.asarray(p).reshape(len(p), *row_shape) for p in parts]
    return np.concatenate(rows).astype(dtype) if rows else np.zeros((0, *row_shape), dtype)


def _table(scenes: list[ScenePrediction], K: int, T: int) -> pa.Table:
    """The rows of ``scenes`` as one arrow table (columns of docs/prediction_format.md)."""
    scen = np.concatenate([np.full(s.num_agents, s.scenario_id, dtype=object) for s in scenes] or [np.zeros(0, object)])
    track = _stack([np.asarray(s.track_id).astype(str).astype(object) for s in scenes], (), object)
    category = _stack([s.category for s in scenes], (), np.int64)
    traj = _stack([s.trajectory for s in scenes], (K * T * 2,), np.float64)  # [R, K*T_f*2]
    mode_p = _stack([s.mode_probability for s in scenes], (K,), np.float64)  # [R, K]
    world_p = _stack([np.broadcast_to(s.world_probability, (s.num_agents, K)) for s in scenes], (K,), np.float64)

    def fixed(values: np.ndarray, width: int) -> pa.Array:
        return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), pa.float64()), width)

    return pa.table(
        {
            "scenario_id": pa.array(scen, pa.string()),
            "track_id": pa.array(track, pa.string()),
            "category": pa.array(category, pa.int64()),
            "trajectory": fixed(traj, K * T * 2),
            "mode_probability": fixed(mode_p, K),
            "world_probability": fixed(world_p, K),
        }
    )


def write_predictions(pset: PredictionSet, path: str | os.PathLike) -> Path:
    """Validate ``pset`` and write it to the parquet file ``path`` atomically; returns the path.

    Written in row groups of `_SCENES_PER_ROW_GROUP` scenes, so memory stays bounded.
    """
    path = Path(path)
    pset.validate(where=str(path))
    K, T = pset.num_worlds, pset.num_future
    meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "num_worlds": K, "num_future": T,
            "iteration": pset.iteration, "source": pset.source}
    schema = _table([], K, T).schema.with_metadata({f"{_META_PREFIX}{k}": str(v) for k, v in meta.items()})
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path) as tmp, pq.ParquetWriter(tmp, schema) as writer:
        for i in range(0, max(len(pset.scenes), 1), _SCENES_PER_ROW_GROUP):
            writer.write_table(_table(pset.scenes[i : i + _SCENES_PER_ROW_GROUP], K, T).replace_schema_metadata(schema.metadata))
    return path


def read_predictions(path: str | os.PathLike) -> PredictionSet:
    """Read a file written by `write_predictions`; `PredictionFormatError` names what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: prediction file not found; write one with `imr predict`")
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as e:
        raise PredictionFormatError(f"{path}: not a readable parquet file ({e}); expected the output of `imr predict`") from e
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items() if k.startswith(_META_PREFIX.encode())}
    meta = {k[len(_META_PREFIX):]: v for k, v in meta.items()}
    if meta.get("format") != FORMAT_NAME:
        raise PredictionFormatError(
            f"{path}: not an IMR prediction file (parquet metadata 'imr.format' is {meta.get('format')!r}); "
            "an AV2 submission file is not read back here, use the file `imr predict` wrote"
        )
    if int(meta.get("version", -1)) > FORMAT_VERSION:
        raise PredictionFormatError(f"{path}: format version {meta['version']} is newer than {FORMAT_VERSION}; update imr")
    missing = [c for c in COLUMNS if c not in table.column_names]
    if missing:
        raise PredictionFormatError(f"{path}: missing columns {missing}; expected {list(COLUMNS)}")
    try:
        K, T = int(meta["num_worlds"]), int(meta["num_future"])
        iteration, source = int(meta.get("iteration", -1)), meta.get("source", "")
    except (KeyError, ValueError) as e:
        raise PredictionFormatError(f"{path}: bad or missing metadata 'imr.num_worlds'/'imr.num_future' ({e})") from e

    def fixed(name: str, width: int) -> np.ndarray:
        col = table.column(name).combine_chunks()
        if not pa.types.is_fixed_size_list(col.type) or col.type.list_size != width:
            raise PredictionFormatError(
                f"{path}: column {name!r} has type {col.type}, expected fixed_size_list<double>[{width}] "
                f"for K={K}, T_f={T}; the file is inconsistent, re-run `imr predict`"
            )
        return col.flatten().to_numpy(zero_copy_only=False).astype(np.float64, copy=False).reshape(len(col), width)

    traj = fixed("trajectory", K * T * 2).reshape(-1, K, T, 2)  # [R, K, T_f, 2]
    mode_p = fixed("mode_probability", K)  # [R, K]
    world_p = fixed("world_probability", K)  # [R, K]
    scen = np.asarray(table.column("scenario_id").to_pylist(), dtype=object)
    track = np.asarray(table.column("track_id").to_pylist(), dtype=object)
    category = table.column("category").to_numpy().astype(np.int64)

    # group rows by scene, scenes in order of first appearance, rows in file order
    _, first, inverse = np.unique(scen.astype(str), return_index=True, return_inverse=True)
    scene_rank = np.argsort(np.argsort(first, kind="stable"), kind="stable")[inverse]  # [R]
    order = np.argsort(scene_rank, kind="stable")
    bounds = np.flatnonzero(np.diff(scene_rank[order])) + 1
    scenes = []
    for rows in np.split(order, bounds) if len(order) else []:
        sid = str(scen[rows[0]])
        wp = world_p[rows]
        if not np.allclose(wp, wp[:1], rtol=0, atol=1e-12):
            raise PredictionFormatError(f"{path}: scene {sid}: rows disagree on world_probability; each row of a scene must repeat it")
        scenes.append(
            ScenePrediction(sid, track[rows], category[rows], traj[rows], wp[0].copy(), mode_p[rows])
        )
    pset = PredictionSet(scenes, num_worlds=K, num_future=T, iteration=iteration, source=source)
    pset.validate(where=str(path))
    return pset


# --- from model output --------------------------------------------------------------------


def from_model_output(batch: "Batch", pred: "Prediction", iteration: int = -1, source: str = "") -> PredictionSet:
    """Global-frame predictions of ``batch``'s predicted agents (``batch.predict_mask``).

    ``pred.loc[iteration] [B, A, K, T_f, 2]`` (agent frames) goes to the global frame with each
    agent's float64 ``agent_origin [B, A, 2]`` / ``agent_theta [B, A]``; probabilities are
    ``softmax(world_logits) [B, K]`` and ``softmax(mode_logits) [B, A, K]`` in float64.
    Scenes without a predicted agent are left out.
    """
    # lazy: prediction files are read and written without torch (imr eval, submit, ensemble)
    import torch

    from imr.data.dataset import to_global

    I = pred.num_iterations
    it = iteration if iteration >= 0 else I + iteration
    if not 0 <= it < I:
        raise IndexError(f"iteration {iteration} out of range: the prediction has {I} decoder iterations")
    with torch.no_grad():
        loc = pred.loc[it].detach().to("cpu", torch.float64)  # [B, A, K, T_f, 2]
        glob = to_global(loc, batch).cpu().numpy()  # [B, A, K, T_f, 2] float64
        world_p = torch.softmax(pred.world_logits.detach().to("cpu", torch.float64), -1).numpy()  # [B, K]
        mode_p = torch.softmax(pred.mode_logits.detach().to("cpu", torch.float64), -1).numpy()  # [B, A, K]
        predict = batch.predict_mask.detach().cpu().numpy()  # [B, A]
        category = batch.agent_category.detach().cpu().numpy()  # [B, A]
    K, T = int(loc.shape[2]), int(loc.shape[3])
    scenes = []
    for b, sid in enumerate(batch.scenario_id):
        tracks = batch.track_id[b]
        idx = np.flatnonzero(predict[b, : len(tracks)])
        if len(idx) == 0:
            continue
        scenes.append(
            ScenePrediction(
                scenario_id=str(sid),
                track_id=np.array([str(tracks[i]) for i in idx], dtype=object),
                category=category[b, idx].astype(np.int64),
                trajectory=glob[b, idx],
                world_probability=world_p[b],
                mode_probability=mode_p[b, idx],
            )
        )
    return PredictionSet(scenes, num_worlds=K, num_future=T, iteration=it, source=source)


def mirror_predictions(pset: PredictionSet) -> PredictionSet:
    """``pset`` with every trajectory reflected across the global x-axis (`imr.data.mirror.FLIP_Y`):
    predictions made on mirrored scenes (`imr.data.mirror.mirror_scene`) as predictions for the
    scenes themselves. Probabilities and ids are unchanged; a new set."""
    from imr.data.mirror import FLIP_Y

    scenes = [dataclasses.replace(s, trajectory=s.trajectory * FLIP_Y) for s in pset.scenes]
    return PredictionSet(scenes, pset.num_worlds, pset.num_future, pset.iteration, pset.source)


def concatenate(psets: list[PredictionSet]) -> PredictionSet:
    """One set from several with the same K, T_f (e.g. one per batch); metadata from the first."""
    if not psets:
        raise ValueError("concatenate: no prediction sets given")
    first = psets[0]
    for p in psets[1:]:
        if (p.num_worlds, p.num_future) != (first.num_worlds, first.num_future):
            raise PredictionFormatError(
                f"concatenate: K/T_f differ ({p.num_worlds}, {p.num_future}) vs ({first.num_worlds}, {first.num_future})"
            )
    scenes = [s for p in psets for s in p.scenes]
    return PredictionSet(scenes, first.num_worlds, first.num_future, first.iteration, first.source)
