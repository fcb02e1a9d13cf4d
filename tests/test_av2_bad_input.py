"""Bad AV2 input gives a `SceneError` naming the file and the problem (one test per case).

Each bad file is built in ``tmp_path`` from a copy of a real shared scenario.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from imr.data.av2 import find_scenario_files, read_scenario
from imr.data.scene import SceneError


@pytest.fixture
def scenario(av2_dirs, tmp_path) -> Path:
    """A writable copy of a real train scenario (has future rows)."""
    src = next(d for d in av2_dirs if d.parent.name == "train")
    dst = tmp_path / src.name
    shutil.copytree(src, dst)
    return dst


def _parquet(d: Path) -> Path:
    return find_scenario_files(d)[0]


def _rewrite(d: Path, fn) -> Path:
    path = _parquet(d)
    pq.write_table(fn(pq.read_table(path)), path)
    return path


def _with_value(t: pa.Table, column: str, row: int, value, type: pa.DataType | None = None) -> pa.Table:
    """``t`` with ``column[row]`` replaced by ``value`` (the column rebuilt as ``type``)."""
    values = t.column(column).to_pylist()
    values[row] = value
    return t.set_column(t.schema.get_field_index(column), column, pa.array(values, type))


def test_good_copy_reads(scenario):
    assert read_scenario(scenario).agents.num_agents > 0


def test_truncated_parquet(scenario):
    path = _parquet(scenario)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(SceneError, match=r"truncated or corrupt") as e:
        read_scenario(scenario)
    assert str(path) in str(e.value)


def test_corrupt_parquet(scenario):
    path = _parquet(scenario)
    raw = bytearray(path.read_bytes())
    raw[4 : len(raw) - 8] = np.random.default_rng(0).integers(0, 256, len(raw) - 12, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(raw))
    with pytest.raises(SceneError, match=r"cannot read parquet.*truncated or corrupt") as e:
        read_scenario(scenario)
    assert str(path) in str(e.value)


def test_missing_column(scenario):
    path = _rewrite(scenario, lambda t: t.drop_columns(["heading"]))
    with pytest.raises(SceneError, match=r"lacks required column.*'heading'") as e:
        read_scenario(scenario)
    assert str(path) in str(e.value)


def test_map_not_json(scenario):
    json = find_scenario_files(scenario)[1]
    json.write_bytes(b'{"lane_segments": {"1": [oops')
    with pytest.raises(SceneError, match=r"not valid JSON") as e:
        read_scenario(scenario)
    assert str(json) in str(e.value)


def test_folder_without_map(scenario):
    find_scenario_files(scenario)[1].unlink()
    with pytest.raises(SceneError, match=r"no map file") as e:
        read_scenario(scenario)
    assert str(scenario) in str(e.value)


def test_folder_without_parquet(scenario):
    _parquet(scenario).unlink()
    with pytest.raises(SceneError, match=r"no scenario_<id>.parquet") as e:
        read_scenario(scenario)
    assert str(scenario) in str(e.value)


def test_nan_position_in_observed_row(scenario):
    table = pq.read_table(_parquet(scenario))
    row = int(np.flatnonzero(table.column("timestep").to_numpy() == 10)[0])
    track = table.column("track_id")[row].as_py()
    x = table.column("position_x").to_numpy().copy()
    x[row] = math.nan
    i = table.schema.get_field_index("position_x")
    path = _rewrite(scenario, lambda t: t.set_column(i, "position_x", pa.array(x)))
    with pytest.raises(SceneError, match=rf"non-finite position_x.*observed.*track '{track}'.*timestep 10") as e:
        read_scenario(scenario)
    assert str(path) in str(e.value)


def test_inf_position_in_observed_row(scenario):
    table = pq.read_table(_parquet(scenario))
    y = table.column("position_y").to_numpy().copy()
    y[0] = math.inf
    track = table.column("track_id")[0].as_py()
    i = table.schema.get_field_index("position_y")
    _rewrite(scenario, lambda t: t.set_column(i, "position_y", pa.array(y)))
    with pytest.raises(SceneError, match=rf"non-finite position_y.*track '{track}'"):
        read_scenario(scenario)


def test_no_focal_track(scenario):
    def drop_focal(t: pa.Table) -> pa.Table:
        focal = t.column("focal_track_id")[0].as_py()
        return t.filter(pc.not_equal(t.column("track_id"), focal))

    path = _rewrite(scenario, drop_focal)
    with pytest.raises(SceneError, match=r"focal_track_id '\w+' is not among") as e:
        read_scenario(scenario)
    assert str(path) in str(e.value)


def test_empty_parquet(scenario):
    path = _rewrite(scenario, lambda t: t.slice(0, 0))
    with pytest.raises(SceneError, match=r"no rows") as e:
        read_scenario(scenario)
    assert str(path) in str(e.value)


def test_duplicate_track_timestep(scenario):
    table = pq.read_table(_parquet(scenario))
    track, step = table.column("track_id")[5].as_py(), table.column("timestep")[5].as_py()
    path = _rewrite(scenario, lambda t: pa.concat_tables([t, t.slice(5, 1)]))
    with pytest.raises(SceneError, match=rf"duplicate rows for track '{track}' at timestep {step}") as e:
        read_scenario(scenario)
    assert str(path) in str(e.value)


def test_unknown_object_type(scenario):
    _rewrite(scenario, lambda t: _with_value(t, "object_type", 0, "spaceship"))
    with pytest.raises(SceneError, match=r"unknown object_type 'spaceship'"):
        read_scenario(scenario)


def test_map_missing_lane_key(scenario):
    import orjson

    json = find_scenario_files(scenario)[1]
    data = orjson.loads(json.read_bytes())
    next(iter(data["lane_segments"].values())).pop("left_lane_boundary")
    json.write_bytes(orjson.dumps(data))
    with pytest.raises(SceneError, match=r"malformed AV2 map.*left_lane_boundary") as e:
        read_scenario(scenario)
    assert str(json) in str(e.value)


def test_null_track_id(scenario):
    path = _rewrite(scenario, lambda t: _with_value(t, "track_id", 3, None, pa.string()))
    with pytest.raises(SceneError, match=r"null values in column\(s\) \['track_id'\]") as e:
        read_scenario(scenario)
    assert str(path) in str(e.value)
