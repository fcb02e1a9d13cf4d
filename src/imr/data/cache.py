"""The scene cache: `prep` builds it, `SceneCache` reads it lazily, `merge_caches` joins parts.

Opening a cache reads only its ``index.json`` (scenario ids and shard sizes); a scene is
decoded on demand from its shard's memory map (safetensors), and only the bytes of that
scene are read. Format: `imr.data.cache_format`; building: `imr.data.cache_prep`.
"""

from __future__ import annotations

import bisect
from collections import OrderedDict
from pathlib import Path

from imr.data.cache_format import INDEX_NAME, CacheError, ShardReader, read_index
from imr.data.cache_merge import merge_caches
from imr.data.cache_prep import PrepError, PrepSummary, prep
from imr.data.scene import Scene

__all__ = ["SceneCache", "prep", "merge_caches", "read_index", "PrepSummary", "PrepError", "CacheError"]

_MAX_OPEN_SHARDS = 32  # open shard handles kept per SceneCache (per process)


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
