"""The scene cache: `prep` builds it, `SceneCache` reads it lazily, `merge_caches` joins parts.

Opening a cache reads only its ``index.json`` (scenario ids and shard sizes); a scene is
decoded on demand from its shard's memory map (safetensors), and only the bytes of that
scene are read. Format: `imr.data.cache_format`; building: `imr.data.cache_prep`.
"""

from __future__ import annotations

import bisect
import os
import shutil
import time
from collections import OrderedDict
from pathlib import Path

from imr.data.cache_format import (
    FORMAT_NAME,
    FORMAT_VERSION,
    INDEX_NAME,
    CacheError,
    ShardReader,
    read_json,
    status_path,
    write_json,
)
from imr.data.cache_prep import PrepError, PrepSummary, CacheLock, build_index, finished_status, prep
from imr.data.scene import Scene

__all__ = ["SceneCache", "prep", "merge_caches", "PrepSummary", "PrepError", "CacheError"]

_MAX_OPEN_SHARDS = 32  # open shard handles kept per SceneCache (per process)


def read_index(path: Path) -> dict:
    """The index of the cache folder ``path``, checked for format and version."""
    file = path / INDEX_NAME
    try:
        index = read_json(file)
    except FileNotFoundError:
        if any(path.glob("shard-*.json")):
            raise CacheError(f"{path}: no {INDEX_NAME}: an `imr prep` run into it was interrupted or is running; "
                             "rerun the same command to finish it (finished shards are reused)") from None
        raise CacheError(f"{path}: no {INDEX_NAME}; not a scene cache (build one with `imr prep`)") from None
    if not isinstance(index, dict) or index.get("format") != FORMAT_NAME:
        raise CacheError(f"{file}: not an {FORMAT_NAME} index")
    if index.get("version") != FORMAT_VERSION:
        raise CacheError(f"{file}: cache version {index.get('version')}, this code reads {FORMAT_VERSION}; rerun `imr prep`")
    return index


class SceneCache:
    """A read-only, lazily loaded sequence of `Scene` in input order.

    ``len(cache)``, ``cache[i] -> Scene`` (negative ``i`` allowed), ``cache.scenario_ids``,
    ``cache.index_of(scenario_id)``. Picklable (open shards are dropped), so it can be a
    DataLoader dataset with worker processes.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        index = read_index(self.path)
        self.source: str = index["source"]
        self.part: list[int] | None = index["part"]
        self.failures: list[list[str]] = index["failures"]
        self._shards = [s for s in index["shards"] if s["num_scenes"] > 0]
        self._ids_per_shard = [s["scenario_ids"] for s in self._shards]
        self._starts = []  # first global scene index of each shard
        n = 0
        for s in self._shards:
            self._starts.append(n)
            n += s["num_scenes"]
        self._len = n
        self._open: OrderedDict[int, ShardReader] = OrderedDict()
        self._positions: dict[str, int] | None = None

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, i: int) -> Scene:
        if not isinstance(i, int):
            i = int(i)  # numpy / torch integer scalars
        if i < 0:
            i += self._len
        if not 0 <= i < self._len:
            raise IndexError(f"scene {i} out of range for a cache of {self._len} scenes ({self.path})")
        k = bisect.bisect_right(self._starts, i) - 1
        return self._reader(k).scene(i - self._starts[k])

    def __iter__(self):
        for i in range(self._len):
            yield self[i]

    def _reader(self, k: int) -> ShardReader:
        reader = self._open.get(k)
        if reader is None:
            reader = ShardReader(self.path / self._shards[k]["file"])
            if reader.scenario_ids != self._ids_per_shard[k]:
                raise CacheError(f"{reader.path}: holds other scenes than {self.path / INDEX_NAME} says; "
                                 "the cache changed while open or is half rebuilt: rerun `imr prep`")
            self._open[k] = reader
            if len(self._open) > _MAX_OPEN_SHARDS:
                self._open.popitem(last=False)
        else:
            self._open.move_to_end(k)
        return reader

    @property
    def scenario_ids(self) -> list[str]:
        """Every scene's scenario id, in cache order."""
        return [sid for ids in self._ids_per_shard for sid in ids]

    def index_of(self, scenario_id: str) -> int:
        """Position of ``scenario_id`` (its first occurrence); KeyError if absent."""
        if self._positions is None:
            self._positions = {}
            for i, sid in enumerate(self.scenario_ids):
                self._positions.setdefault(sid, i)
        try:
            return self._positions[scenario_id]
        except KeyError:
            raise KeyError(f"scenario {scenario_id!r} is not in the cache {self.path}") from None

    def close(self) -> None:
        self._open.clear()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_open"] = OrderedDict()
        return state

    def __repr__(self) -> str:
        return f"SceneCache({str(self.path)!r}, {self._len} scenes, source={self.source!r})"


def _copy_into(src: Path, dst: Path) -> None:
    """Hard-link (or copy) ``src`` to ``dst`` atomically; nothing to do if they are one file."""
    if dst.exists() and os.path.samefile(src, dst):
        return
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    try:
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)


def merge_caches(parts: list[Path], out: Path) -> PrepSummary:
    """Join the caches of ``imr prep --shard I/N`` runs into one, equal to a single full run.

    The parts must come from the same inputs, source and shard size, and together hold
    every chunk. Shards are hard-linked (or copied) into ``out``; ``out`` may be one of the parts.
    """
    t0 = time.perf_counter()
    parts, out = [Path(p) for p in parts], Path(out)
    if not parts:
        raise CacheError("merge: give at least one part cache")
    keys = ("source", "shard_size", "num_inputs", "inputs_sha256", "num_chunks")
    indexes = [read_index(p) for p in parts]
    for p, ix in zip(parts[1:], indexes[1:]):
        for key in keys:
            if ix[key] != indexes[0][key]:
                raise CacheError(f"merge: {p} has {key}={ix[key]!r} but {parts[0]} has {indexes[0][key]!r}; "
                                 "parts must come from one split with one --shard-size")
    found: dict[int, tuple[Path, dict]] = {}
    for p, ix in zip(parts, indexes):
        for entry in ix["shards"]:
            c = entry["chunk"]
            st = finished_status(p, c, ix["source"], None)
            if st is None:
                raise CacheError(f"merge: {p} lists chunk {c} but its shard or status is missing or invalid; "
                                 "rerun `imr prep` for that part")
            if c in found and found[c][1] != st:
                raise CacheError(f"merge: chunk {c} differs between {found[c][0]} and {p}")
            found.setdefault(c, (p, st))
    missing = [c for c in range(indexes[0]["num_chunks"]) if c not in found]
    if missing:
        raise CacheError(f"merge: chunks {missing[:10]}{'...' if len(missing) > 10 else ''} are in no part; "
                         "run the missing `imr prep --shard I/N` parts first")
    out.mkdir(parents=True, exist_ok=True)
    with CacheLock(out):
        for c, (p, st) in sorted(found.items()):
            if st["shard"] is not None:
                _copy_into(p / st["shard"], out / st["shard"])
            _copy_into(status_path(p, c), status_path(out, c))
        meta = {key: indexes[0][key] for key in keys} | {"raw": indexes[0].get("raw"), "part": None}
        index = build_index(meta, [st for _, st in found.values()])
        write_json(out / INDEX_NAME, index)
    return PrepSummary(
        num_inputs=index["num_inputs"],
        num_scenes=index["num_scenes"],
        num_failed=len(index["failures"]),
        failures=[(rel, reason) for rel, reason in index["failures"]],
        elapsed=time.perf_counter() - t0,
        num_chunks=index["num_chunks"],
    )
