"""The scene cache: exact round-trip of real AV2 scenes, laziness, lookups, clear errors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from imr.data.av2 import read_scenario
from imr.data.cache import CacheError, SceneCache, prep
from imr.data.cache_format import ShardReader, ShardWriter, scene_differences, shard_path
from imr.data.scene import MapFeatures
from train_helpers import link_raw




@pytest.fixture
def av2_cache(tmp_path, av2_dirs) -> tuple[Path, list[Path]]:
    raw = link_raw(av2_dirs, tmp_path / "raw")
    prep("av2", raw, tmp_path / "cache", shard_size=1, progress=False)
    order = sorted(av2_dirs, key=lambda d: f"{d.parent.name}/{d.name}")
    return tmp_path / "cache", order


def test_round_trip_is_exact_on_real_av2(av2_cache):
    path, dirs = av2_cache
    cache = SceneCache(path)
    assert len(cache) == len(dirs) == 3
    for i, d in enumerate(dirs):
        want, got = read_scenario(d), cache[i]
        assert scene_differences(want, got) == [], d
        assert got.agents.track_id.dtype == object and isinstance(got.agents.track_id[0], str)
        assert len(got.map.drivable_areas) == len(want.map.drivable_areas) > 0
    assert cache.scenario_ids == [read_scenario(d).scenario_id for d in dirs]


def test_scene_differences_sees_every_kind_of_change(av2_dirs):
    """The comparison used above must be able to fail: dtype, value, string, list, scalar type."""
    base = read_scenario(av2_dirs[0])
    assert scene_differences(base, read_scenario(av2_dirs[0])) == []
    changes = [
        lambda s: setattr(s.agents, "position", s.agents.position.astype(np.float32)),
        lambda s: s.agents.heading.__setitem__((0, 0), s.agents.heading[0, 0] + 1e-12),
        lambda s: s.agents.track_id.__setitem__(0, s.agents.track_id[0] + "x"),
        lambda s: s.map.drivable_areas.pop(),
        lambda s: setattr(s, "freq_hz", int(s.freq_hz)),
        lambda s: setattr(s, "city", s.city.upper()),
    ]
    for change in changes:
        other = read_scenario(av2_dirs[0])
        change(other)
        assert scene_differences(base, other) != []


def test_shard_round_trips_unusual_scenes(av2_dirs, tmp_path):
    """Empty maps, fixed-width strings, numpy scalars, no agents, odd dtypes all come back as-is."""
    a = read_scenario(av2_dirs[0])
    b = dataclasses.replace(read_scenario(av2_dirs[1]), map=MapFeatures.empty(), freq_hz=np.float32(0.1))
    a.freq_hz = float("nan")
    b.agents.track_id = b.agents.track_id.astype(str)  # '<U..' instead of object
    c = read_scenario(av2_dirs[2])
    c.agents = dataclasses.replace(
        c.agents, **{f.name: getattr(c.agents, f.name)[:0] for f in dataclasses.fields(c.agents)}
    )
    c.map.point_type = c.map.point_type.astype(np.uint8)
    c.map.drivable_areas = [x.astype(np.float32) for x in c.map.drivable_areas] + [np.zeros((0, 2))]
    writer = ShardWriter(chunk=0)
    writer.add_all([a, b])
    with pytest.raises(CacheError):  # an unsupported field fails alone and leaves the writer intact
        writer.add_all([dataclasses.replace(c, city=object())])
    writer.add_all([c])
    path = tmp_path / "s.safetensors"
    path.write_bytes(writer.to_bytes())
    reader = ShardReader(path)
    assert reader.scenario_ids == [a.scenario_id, b.scenario_id, c.scenario_id]
    for j, want in enumerate([a, b, c]):
        assert scene_differences(want, reader.scene(j)) == []


def test_opening_reads_only_the_index(av2_cache):
    """Shards are opened on first use: with two shard files gone, the cache still opens and serves the rest."""
    path, dirs = av2_cache
    shard_path(path, 1).unlink()
    shard_path(path, 2).write_bytes(b"not a shard")
    cache = SceneCache(path)
    assert len(cache) == 3 and len(cache.scenario_ids) == 3
    assert scene_differences(read_scenario(dirs[0]), cache[0]) == []
    assert cache._open.keys() == {0}
    with pytest.raises((CacheError, OSError)):
        cache[1]
    with pytest.raises(CacheError, match="shard-000002"):
        cache[2]


def test_shard_that_does_not_match_the_index_is_refused(av2_cache):
    path, _ = av2_cache
    a, b = shard_path(path, 0), shard_path(path, 1)
    data = a.read_bytes()
    a.write_bytes(b.read_bytes())
    b.write_bytes(data)
    with pytest.raises(CacheError, match="rerun `imr prep`"):
        SceneCache(path)[0]


def test_lookup_by_id_and_index_errors(av2_cache):
    path, dirs = av2_cache
    cache = SceneCache(path)
    for i, sid in enumerate(cache.scenario_ids):
        assert cache.index_of(sid) == i
        assert cache[i].scenario_id == sid
    assert cache[-1].scenario_id == cache.scenario_ids[-1]
    assert cache[np.int64(1)].scenario_id == cache.scenario_ids[1]
    with pytest.raises(IndexError):
        cache[3]
    with pytest.raises(KeyError, match="nope"):
        cache.index_of("nope")
    assert [s.scenario_id for s in cache] == cache.scenario_ids


def test_not_a_cache_is_a_clear_error(tmp_path):
    with pytest.raises(CacheError, match="imr prep"):
        SceneCache(tmp_path)
    (tmp_path / "index.json").write_text("{broken")
    with pytest.raises(CacheError, match="index.json"):
        SceneCache(tmp_path)
