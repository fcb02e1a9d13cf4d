"""Write a `SynthScenario` in the AV2 layout: parquet, map JSON and the route sidecar.

``DIR/<id>/scenario_<id>.parquet``, ``DIR/<id>/log_map_archive_<id>.json`` and
``DIR/<id>/routes_<id>.json``. Bytes depend only on the scenario: pyarrow writes no
timestamps, orjson sorts keys, and the folder appears atomically (temp dir, then os.replace).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.parquet as pq

from imr.data.synth.roads import RoadMap
from imr.data.synth.scenario import ALTERNATIVES_METHOD, SynthScenario

# the official 16-column schema, in the official order
AV2_SCHEMA = pa.schema([
    ("observed", pa.bool_()), ("track_id", pa.string()), ("object_type", pa.string()),
    ("object_category", pa.int64()), ("timestep", pa.int64()), ("position_x", pa.float64()),
    ("position_y", pa.float64()), ("heading", pa.float64()), ("velocity_x", pa.float64()),
    ("velocity_y", pa.float64()), ("scenario_id", pa.string()), ("start_timestamp", pa.float64()),
    ("end_timestamp", pa.float64()), ("num_timestamps", pa.int64()), ("focal_track_id", pa.string()),
    ("city", pa.string()),
])
SIDECAR_PREFIX = "routes_"


def _points(poly: np.ndarray, z: float) -> list[dict]:
    return [{"x": round(float(x), 2), "y": round(float(y), 2), "z": z} for x, y in poly]


def map_json(road: RoadMap) -> dict:
    """The AV2 map archive dict (keys drivable_areas, lane_segments, pedestrian_crossings)."""
    z = round(road.elevation, 2)
    lanes = {
        str(l.id): {
            "centerline": _points(l.centerline, z), "id": l.id, "is_intersection": l.is_intersection,
            "lane_type": "VEHICLE", "left_lane_boundary": _points(l.left, z),
            "left_lane_mark_type": l.left_mark, "left_neighbor_id": l.left_neighbor,
            "predecessors": list(l.predecessors), "right_lane_boundary": _points(l.right, z),
            "right_lane_mark_type": l.right_mark, "right_neighbor_id": l.right_neighbor,
            "successors": list(l.successors),
        }
        for l in road.lanes.values()
    }
    crossings = {str(k): {"edge1": _points(e1, z), "edge2": _points(e2, z), "id": k}
                 for k, (e1, e2) in road.crosswalks.items()}
    areas = {str(k): {"area_boundary": _points(p, z), "id": k} for k, p in road.drivable.items()}
    return {"drivable_areas": areas, "lane_segments": lanes, "pedestrian_crossings": crossings}


def write_scenario(scn: SynthScenario, out_dir: Path) -> Path:
    """Write ``scn`` as ``out_dir/<id>/`` (replacing an older copy); returns that folder."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sid = scn.scenario_id
    tmp = Path(tempfile.mkdtemp(prefix=f".{sid}.", dir=out_dir))
    os.chmod(tmp, 0o755)
    try:
        table = pa.table({f.name: pa.array(scn.columns[f.name], type=f.type) for f in AV2_SCHEMA},
                         schema=AV2_SCHEMA)
        pq.write_table(table, tmp / f"scenario_{sid}.parquet", compression="snappy")
        opt = orjson.OPT_SORT_KEYS
        (tmp / f"log_map_archive_{sid}.json").write_bytes(orjson.dumps(map_json(scn.road), option=opt))
        side = {"scenario_id": sid, "method": ALTERNATIVES_METHOD, "agents": scn.alternatives}
        (tmp / f"{SIDECAR_PREFIX}{sid}.json").write_bytes(orjson.dumps(side, option=opt))
        final = out_dir / sid
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
