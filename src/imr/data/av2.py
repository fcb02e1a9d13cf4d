"""Argoverse 2 motion-forecasting scenario (parquet + map JSON) → `Scene`, vectorised.

The parquet is read with pyarrow (only the columns used), tracks are indexed with one
dictionary encoding and every row is scattered into the ``[A, T]`` grids at once; no
per-row or per-track Python and no pandas. Both released parquet variants work (16-column
pyarrow files and 18-column fastparquet files with ``map_id``/``slice_id``).

Choices (where AV2 leaves it open):
- agents are **all** tracks, sorted by ``track_id`` as strings (the order of the official
  loader, which groups with pandas ``groupby("track_id")``); type and category are taken
  from each track's first row;
- ``T`` = ``num_timestamps`` (110), except on the test split, whose files say 110 but hold
  only the observed steps: when no row lies at or after ``AV2_NUM_HISTORY``, ``T`` = 50;
- position, heading and velocity are float64 at their timestep and 0 where ``valid`` is
  False; ``focal_index`` / ``av_index`` index the focal track and the ego track ``"AV"``
  (``av_index`` = -1 if a file has no ego track).
The map is read by `imr.data.av2_map.read_map` (see there for its layout).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from imr.constants import AV2_FREQ_HZ, AV2_NUM_HISTORY, AV_TRACK_ID, OBJECT_TYPE_BY_NAME, TrackCategory
from imr.data.av2_map import read_map
from imr.data.scene import Agents, Scene, SceneError

__all__ = ["find_scenario_files", "is_scenario_folder", "scenario_folders", "read_map", "read_scenario", "read_tracks", "REQUIRED_COLUMNS"]

# parquet columns the reader uses (the release also has observed, start/end_timestamp, ...)
REQUIRED_COLUMNS = (
    "track_id", "object_type", "object_category", "timestep",
    "position_x", "position_y", "heading", "velocity_x", "velocity_y",
    "scenario_id", "num_timestamps", "focal_track_id", "city",
)  # fmt: skip
_CONSTANT_COLUMNS = ("scenario_id", "num_timestamps", "focal_track_id", "city")  # one value per file
_KINEMATICS = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")


def is_scenario_folder(d: Path) -> bool:
    """Whether ``d`` holds a ``scenario_*.parquet`` (an AV2 or `imr synth` scenario folder)."""
    return any(Path(d).glob("scenario_*.parquet"))


def scenario_folders(path: str | Path) -> list[Path]:
    """``[path]`` if it is a scenario folder, else its scenario sub-folders, sorted (maybe [])."""
    path = Path(path)
    if is_scenario_folder(path):
        return [path]
    return sorted(d for d in path.iterdir() if d.is_dir() and is_scenario_folder(d))


def find_scenario_files(scenario_dir: str | Path) -> tuple[Path, Path]:
    """The ``(scenario_<id>.parquet, log_map_archive_<id>.json)`` of one AV2 scenario folder."""
    d = Path(scenario_dir)
    if not d.is_dir():
        raise SceneError(f"{d}: not a scenario folder (expected scenario_<id>.parquet and log_map_archive_<id>.json)")
    parquet, json = d / f"scenario_{d.name}.parquet", d / f"log_map_archive_{d.name}.json"
    if not parquet.is_file():
        found = sorted(d.glob("scenario_*.parquet"))
        if len(found) != 1:
            what = "no scenario_<id>.parquet file" if not found else f"{len(found)} scenario_*.parquet files"
            raise SceneError(f"{d}: {what} in the scenario folder; expected exactly one")
        parquet = found[0]
    if not json.is_file():
        found = sorted(d.glob("log_map_archive_*.json"))
        if len(found) != 1:
            what = "no map file log_map_archive_<id>.json" if not found else f"{len(found)} log_map_archive_*.json files"
            raise SceneError(f"{d}: {what} in the scenario folder; "
                             "expected exactly one (copy the map that came with the scenario)")
        json = found[0]
    return parquet, json


def _constants_from_stats(pf: pq.ParquetFile) -> dict | None:
    """The per-scenario columns (`_CONSTANT_COLUMNS`) from the footer statistics, or None.

    They repeat one value on every row, so where every row group's statistics say
    ``min == max`` with no nulls the value is known without decoding the column (what that
    saves: docs/benchmarks.md, "Measurements behind defaults"). Values of 64 bytes or more are
    not trusted (some writers truncate long statistics); files without statistics (fastparquet)
    fall back to reading the columns.
    """
    md = pf.metadata
    if md.num_rows == 0 or md.num_row_groups == 0:
        return None
    leaves = md.schema.names
    out = {}
    for name in _CONSTANT_COLUMNS:
        if name not in leaves:
            return None
        i, value = leaves.index(name), None
        for rg in range(md.num_row_groups):
            st = md.row_group(rg).column(i).statistics
            if st is None or not (st.has_min_max and st.has_null_count) or st.null_count or st.min != st.max:
                return None
            if (value is not None and st.min != value) or (isinstance(st.min, str) and len(st.min) >= 64):
                return None
            value = st.min
        out[name] = value
    return out


def _read_table(path: Path) -> tuple[pa.Table, dict]:
    """The used columns of a scenario parquet and its per-scenario values; errors are SceneErrors."""
    try:
        pf = pq.ParquetFile(path)
        names = set(pf.schema_arrow.names)
        missing = [c for c in REQUIRED_COLUMNS if c not in names]
        if missing:
            raise SceneError(f"{path}: parquet lacks required column(s) {missing}; an AV2 scenario has {list(REQUIRED_COLUMNS)}")
        constants = _constants_from_stats(pf)
        columns = [c for c in REQUIRED_COLUMNS if constants is None or c not in constants]
        table = pf.read(columns=columns, use_threads=False, use_pandas_metadata=False)
    except SceneError:
        raise
    except (OSError, pa.ArrowException, ValueError) as e:
        msg = " ".join(str(e).split())
        raise SceneError(f"{path}: cannot read parquet ({type(e).__name__}: {msg}); the file is truncated or corrupt, "
                         "re-download it") from None
    if constants is None and table.num_rows:
        constants = {c: table.column(c)[0].as_py() for c in _CONSTANT_COLUMNS}
    return table, constants or {}


def _codes(column: pa.ChunkedArray) -> tuple[np.ndarray, list]:
    """Dictionary-encode a column → (codes [n] int64 in first-appearance order, dictionary values)."""
    arr = column.combine_chunks()
    if pa.types.is_dictionary(arr.type):
        arr = arr.dictionary_decode()
    enc = arr.dictionary_encode()
    return enc.indices.to_numpy(zero_copy_only=False).astype(np.int64), enc.dictionary.to_pylist()


def read_tracks(parquet_path: str | Path, num_history: int = AV2_NUM_HISTORY) -> tuple[dict, Agents]:
    """Read a scenario parquet → (meta ``{scenario_id, city, focal_track_id}``, `Agents`).

    ``Agents``: ``A`` tracks sorted by id, ``T`` steps (see the module docstring); arrays
    ``position [A, T, 2]``, ``heading [A, T]``, ``velocity [A, T, 2]``, ``valid [A, T]``.
    """
    path = Path(parquet_path)
    table, constants = _read_table(path)
    n = table.num_rows
    if n == 0:
        raise SceneError(f"{path}: parquet has no rows; an AV2 scenario has one row per track and timestep")
    nulls = [c for c in table.column_names if table.column(c).null_count]
    if nulls:
        raise SceneError(f"{path}: null values in column(s) {nulls}; every row needs all of {list(REQUIRED_COLUMNS)}")
    # --- tracks: first-appearance codes -> rank of the id in sorted order
    code, ids = _codes(table.column("track_id"))  # [n], [A]
    order = np.argsort(np.array(ids, dtype=object), kind="stable")
    rank = np.empty(len(ids), np.int64)
    rank[order] = np.arange(len(ids))
    agent = rank[code]  # [n] agent index of every row
    track_id = np.array(ids, dtype=object)[order]  # [A] sorted
    A = len(ids)
    # codes number the ids in order of first appearance: code k first shows where the running max reaches k
    grows = np.flatnonzero(np.diff(np.maximum.accumulate(code), prepend=-1) > 0)  # [A] first row of code k
    first_row = grows[order]  # [A] first row of each (sorted) agent
    # --- types and categories from each track's first row
    try:
        type_names = table.column("object_type").take(first_row).to_pylist()  # [A]
        obj_type = np.array([OBJECT_TYPE_BY_NAME[t] for t in type_names], np.int64).reshape(A)
    except KeyError as e:
        raise SceneError(f"{path}: unknown object_type {e.args[0]!r}; expected one of {sorted(OBJECT_TYPE_BY_NAME)}") from None
    category = table.column("object_category").to_numpy()[first_row].astype(np.int64)  # [A]
    if category.min() < 0 or category.max() > max(TrackCategory):
        raise SceneError(f"{path}: object_category outside 0..{int(max(TrackCategory))}")
    # --- steps
    ts = table.column("timestep").to_numpy().astype(np.int64)  # [n]
    num_timestamps = int(constants["num_timestamps"])
    T = num_timestamps if int(ts.max()) >= num_history else num_history
    if ts.min() < 0 or ts.max() >= T:
        raise SceneError(f"{path}: timestep outside 0..{T - 1} (num_timestamps = {num_timestamps})")
    flat = agent * T + ts  # [n] cell of every row in the [A, T] grid
    counts = np.bincount(flat, minlength=A * T)
    if counts.max() > 1:
        cell = int(np.argmax(counts))
        raise SceneError(f"{path}: duplicate rows for track {track_id[cell // T]!r} at timestep {cell % T} "
                         f"({int(counts.max())} rows); each (track_id, timestep) must appear once")
    kin = np.stack([table.column(c).to_numpy() for c in _KINEMATICS], 1).astype(np.float64, copy=False)  # [n, 5]
    finite = np.isfinite(kin)
    if not finite.all():
        r, c = map(int, np.argwhere(~finite)[0])
        where = "observed" if ts[r] < num_history else "future"
        raise SceneError(f"{path}: non-finite {_KINEMATICS[c]} ({kin[r, c]}) in {where} row of track "
                         f"{track_id[agent[r]]!r} at timestep {int(ts[r])}")
    position = np.zeros((A * T, 2), np.float64)
    velocity = np.zeros((A * T, 2), np.float64)
    heading = np.zeros(A * T, np.float64)
    position[flat, 0], position[flat, 1], heading[flat], velocity[flat, 0], velocity[flat, 1] = kin.T
    valid = (counts > 0).reshape(A, T)
    meta = {"scenario_id": str(constants["scenario_id"]), "city": str(constants["city"]),
            "focal_track_id": constants["focal_track_id"]}
    agents = Agents(
        track_id=track_id,
        type=obj_type,
        category=category,
        position=position.reshape(A, T, 2),
        heading=heading.reshape(A, T),
        velocity=velocity.reshape(A, T, 2),
        valid=valid,
    )
    return meta, agents


def _index_of(track_id: np.ndarray, key) -> int:
    """Index of ``key`` in the sorted ``track_id [A]``, -1 if absent."""
    i = int(np.searchsorted(track_id, key)) if key is not None else len(track_id)
    return i if i < len(track_id) and track_id[i] == key else -1


def read_scenario(scenario_dir: str | Path, num_history: int = AV2_NUM_HISTORY) -> Scene:
    """Read one AV2 scenario folder (``scenario_<id>.parquet`` + ``log_map_archive_<id>.json``) → `Scene`.

    Agents ``[A, T]`` in the global city frame (module docstring), map as in `read_map`.
    Raises `SceneError` naming the file and the problem for anything unreadable.
    """
    parquet, json = find_scenario_files(scenario_dir)
    meta, agents = read_tracks(parquet, num_history)
    focal = _index_of(agents.track_id, meta["focal_track_id"])
    if focal < 0:
        raise SceneError(f"{parquet}: focal_track_id {meta['focal_track_id']!r} is not among the {agents.num_agents} tracks")
    return Scene(
        scenario_id=meta["scenario_id"],
        city=meta["city"],
        agents=agents,
        map=read_map(json),
        focal_index=focal,
        av_index=_index_of(agents.track_id, AV_TRACK_ID),
        num_history=num_history,
        freq_hz=float(AV2_FREQ_HZ),
    )
