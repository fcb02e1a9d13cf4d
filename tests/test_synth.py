"""Synthetic AV2 world: official loaders accept it, bytes are deterministic, tracks are physical,
the route sidecar is consistent with the ground truth, and the focal's route is uncertain."""

from __future__ import annotations

import hashlib
import importlib.util
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from imr.constants import AV2_NUM_HISTORY, AV2_NUM_STEPS, AV_TRACK_ID, TrackCategory
from imr.data.synth import dataset_stats, generate_dataset, read_sidecar, scenario_id
from imr.data.synth.roads import classify_turn
from imr.data.synth.stats import entropy_bits
from imr.data.synth.writer import AV2_SCHEMA

NUM_SCENES = 20


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    generate_dataset(out, NUM_SCENES, seed=3, progress=False)
    return out


def _dirs(root: Path) -> list[Path]:
    return sorted(d for d in root.iterdir() if d.is_dir())


def _tracks(d: Path):
    return pq.read_table(d / f"scenario_{d.name}.parquet").to_pandas()


def test_layout_and_ids(synth_dir):
    dirs = _dirs(synth_dir)
    assert len(dirs) == NUM_SCENES
    assert {d.name for d in dirs} == {scenario_id(3, k) for k in range(NUM_SCENES)}
    for d in dirs:
        names = sorted(p.name for p in d.iterdir())
        assert names == sorted([f"log_map_archive_{d.name}.json", f"routes_{d.name}.json",
                                f"scenario_{d.name}.parquet"])
    assert not [p for p in synth_dir.iterdir() if p.name.startswith(".")], "temp dirs left behind"


def test_schema_matches_real_av2(synth_dir, shared_data):
    real = next((shared_data / "av2" / "train").glob("0a0a2bb7-*"))
    real_schema = pq.read_schema(next(real.glob("*.parquet")))
    ours = pq.read_schema(next(_dirs(synth_dir)[0].glob("*.parquet")))
    assert [(f.name, f.type) for f in ours] == [(f.name, f.type) for f in real_schema]
    assert [(f.name, f.type) for f in ours] == [(f.name, f.type) for f in AV2_SCHEMA]


def test_official_av2_loaders_accept_every_file(synth_dir):
    from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet
    from av2.map.map_api import ArgoverseStaticMap

    for d in _dirs(synth_dir):
        scn = load_argoverse_scenario_parquet(d / f"scenario_{d.name}.parquet")
        amap = ArgoverseStaticMap.from_json(d / f"log_map_archive_{d.name}.json")
        assert scn.scenario_id == d.name and len(scn.timestamps_ns) == AV2_NUM_STEPS
        assert scn.city_name in ("austin", "boston", "dearborn", "miami", "palo-alto",
                                 "pittsburgh", "washington-dc")
        assert {t.track_id for t in scn.tracks} >= {scn.focal_track_id, AV_TRACK_ID}
        lanes = amap.vector_lane_segments
        assert len(lanes) >= 12 and len(amap.vector_pedestrian_crossings) >= 3
        for lane in lanes.values():  # the lane graph is closed and symmetric
            for s in lane.successors:
                assert lane.id in lanes[s].predecessors
            for n in (lane.left_neighbor_id, lane.right_neighbor_id):
                assert n is None or n in lanes
        assert any(l.is_intersection for l in lanes.values())
        marks = {l.left_mark_type.value for l in lanes.values()}
        assert "DOUBLE_SOLID_YELLOW" in marks
        # the focal's position at the last observed step lies on a lane (the av2 centreline)
        focal = next(t for t in scn.tracks if t.track_id == scn.focal_track_id)
        p = np.array(focal.object_states[AV2_NUM_HISTORY - 1].position)
        dmin = min(_dist_to_polyline(p, amap.get_lane_segment_centerline(k)[:, :2]) for k in lanes)
        assert dmin < 0.5


def _dist_to_polyline(p: np.ndarray, line: np.ndarray) -> float:
    a, ab = line[:-1], np.diff(line, axis=0)
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
    return float(np.linalg.norm(a + t[:, None] * ab - p, axis=1).min())


def _hash_tree(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_byte_identical_for_same_seed_and_any_workers(tmp_path):
    generate_dataset(tmp_path / "a", 3, seed=11, workers=1, progress=False)
    generate_dataset(tmp_path / "b", 3, seed=11, workers=2, progress=False)
    generate_dataset(tmp_path / "c", 3, seed=12, workers=1, progress=False)
    generate_dataset(tmp_path / "d", 2, seed=11, workers=1, index_offset=1, progress=False)
    a, b, c, d = (_hash_tree(tmp_path / x) for x in "abcd")
    assert len(a) == 9 and a == b
    assert not set(a.values()) & set(c.values())
    assert set(d.items()) <= set(a.items())  # index k is the same scene whatever the offset


def test_categories(synth_dir):
    for d in _dirs(synth_dir):
        df = _tracks(d)
        assert (df.observed == (df.timestep < AV2_NUM_HISTORY)).all()
        cats = df.groupby("track_id").object_category.first()
        steps = df.groupby("track_id").timestep.agg(["count", "min", "max"])
        focal = cats.index[cats == TrackCategory.FOCAL_TRACK]
        assert list(focal) == [df.focal_track_id.iloc[0]]
        full = steps["count"] == AV2_NUM_STEPS
        assert full[focal[0]] and full[AV_TRACK_ID] and cats[AV_TRACK_ID] == TrackCategory.UNSCORED_TRACK
        assert full[cats.index[cats >= TrackCategory.UNSCORED_TRACK]].all()
        assert not full[cats.index[cats == TrackCategory.TRACK_FRAGMENT]].any()
        assert (df.groupby("track_id").timestep.apply(lambda s: s.is_monotonic_increasing)).all()
    all_cats = np.concatenate([_tracks(d).object_category.unique() for d in _dirs(synth_dir)])
    assert set(all_cats) == {0, 1, 2, 3}


def test_physical_plausibility(synth_dir):
    for d in _dirs(synth_dir):
        for tid, g in _tracks(d).groupby("track_id"):
            g = g.sort_values("timestep")
            if len(g) < 3:
                continue
            xy = g[["position_x", "position_y"]].to_numpy()
            vel = g[["velocity_x", "velocity_y"]].to_numpy()
            contiguous = np.diff(g.timestep.to_numpy()) == 1
            speed_fd = np.linalg.norm(np.diff(xy, axis=0), axis=1)[contiguous] * 10
            speed = np.linalg.norm(vel, axis=1)
            assert speed_fd.max() < 16.0 and speed.max() < 15.0, f"{d.name}/{tid} too fast"
            assert np.abs(np.diff(speed) * 10).max() < 8.0, f"{d.name}/{tid} accelerates too hard"
            # reported speed agrees with displacement (2 cm noise -> sigma 0.3 m/s at 10 Hz)
            assert np.abs(speed_fd - (speed[1:] + speed[:-1])[contiguous] / 2).max() < 2.0
            moving = speed > 2.0
            if g.object_type.iloc[0] not in ("pedestrian",) and moving.any():
                dirn = np.arctan2(vel[moving, 1], vel[moving, 0])
                err = np.abs((dirn - g.heading.to_numpy()[moving] + np.pi) % (2 * np.pi) - np.pi)
                assert err.max() < 0.1, f"{d.name}/{tid} heading disagrees with velocity"


def test_map_geometry_is_connected_and_vehicles_stay_on_it(synth_dir):
    import orjson
    from matplotlib.path import Path as Polygon

    close, rows = 0, 0
    for d in _dirs(synth_dir)[:8]:
        m = orjson.loads((d / f"log_map_archive_{d.name}.json").read_bytes())
        lanes = m["lane_segments"]
        xy = lambda pts: np.array([[p["x"], p["y"]] for p in pts])  # noqa: E731
        for lane in lanes.values():  # consecutive lanes meet end to start
            for s in lane["successors"]:
                gap = np.linalg.norm(xy(lane["centerline"])[-1] - xy(lanes[str(s)]["centerline"])[0])
                assert gap < 0.05, f"{d.name}: lane {lane['id']} -> {s} jumps {gap:.2f} m"
        areas = [Polygon(xy(a["area_boundary"])) for a in m["drivable_areas"].values()]
        df = _tracks(d)
        veh = df[df.object_type == "vehicle"]
        pts = veh[["position_x", "position_y"]].to_numpy()
        inside = np.any([a.contains_points(pts) for a in areas], axis=0)
        assert inside.mean() > 0.999, f"{d.name}: vehicles off the drivable area"
        for _, g in veh.groupby("timestep"):  # vehicles (almost) never overlap
            p = g[["position_x", "position_y"]].to_numpy()
            dist = np.linalg.norm(p[:, None] - p[None], axis=-1)[np.triu_indices(len(p), 1)]
            close += int((dist < 2.0).sum())
            rows += len(p)
    assert close / rows < 0.005


def test_sidecar_taken_route_is_ground_truth(synth_dir):
    for d in _dirs(synth_dir):
        df = _tracks(d)
        side = read_sidecar(d)
        cats = df.groupby("track_id").object_category.first()
        expected = set(cats.index[cats >= TrackCategory.SCORED_TRACK])
        assert set(side) == expected
        for tid, alt in side.items():
            assert alt.futures.shape[1:] == (60, 2) and alt.futures.dtype == np.float64
            assert np.isclose(alt.probabilities.sum(), 1.0) and (alt.probabilities > 0).all()
            assert 0 <= alt.taken < len(alt.probabilities)
            gt = df[df.track_id == tid].sort_values("timestep")[["position_x", "position_y"]].to_numpy()
            err = np.abs(alt.futures[alt.taken] - gt[AV2_NUM_HISTORY:])
            assert err.max() < 0.2 and err.mean() < 0.03  # only the 2 cm measurement noise
            # every alternative continues from the same state: close at the first future step
            assert np.linalg.norm(alt.futures[:, 0] - gt[AV2_NUM_HISTORY - 1], axis=1).max() < 2.0


def test_focal_route_is_uncertain(synth_dir):
    stats = dataset_stats(synth_dir)
    assert stats["scenes"] == NUM_SCENES
    assert stats["focal_multi_route_share"] >= 0.9
    assert stats["focal_route_entropy_bits_mean"] > 0.6
    assert stats["focal_branch_after_history_share"] >= 0.9
    assert stats["tracks_by_category"]["focal_track"] == NUM_SCENES
    spread = []
    for d in _dirs(synth_dir):
        focal = _tracks(d).focal_track_id.iloc[0]
        alt = read_sidecar(d)[focal]
        ends = alt.futures[:, -1]
        spread.append(np.linalg.norm(ends[:, None] - ends[None], axis=-1).max())
    assert np.median(spread) > 5.0  # the routes really lead to different places


def test_entropy_and_turn_helpers():
    assert entropy_bits(np.array([0.5, 0.5])) == pytest.approx(1.0)
    assert entropy_bits(np.array([1.0])) == 0.0
    assert entropy_bits(np.full(4, 0.25)) == pytest.approx(2.0)
    # arm at 0 rad (east) into the arm at pi/2 (north): coming westwards, turning right
    assert classify_turn(0.0, np.pi / 2) == "right"
    assert classify_turn(0.0, -np.pi / 2) == "left"
    assert classify_turn(0.0, np.pi) == "straight"


def test_read_sidecar_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no route sidecar"):
        read_sidecar(tmp_path)
    (tmp_path / f"routes_{tmp_path.name}.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a route sidecar"):
        read_sidecar(tmp_path)


def test_cli_writes_and_reports(tmp_path, capsys):
    from imr.cli import main

    assert main(["synth", "--out", str(tmp_path), "--num", "2", "--seed", "5", "--stats"]) == 0
    assert "focal_route_entropy_bits_mean" in capsys.readouterr().out
    assert len(_dirs(tmp_path)) == 2
    assert main(["synth", "--stats", str(tmp_path / "missing")]) == 2


@pytest.mark.skipif(importlib.util.find_spec("imr.data.av2") is None, reason="imr.data.av2 not written yet")
def test_project_reader_reads_synth(synth_dir):
    from imr.data.av2 import read_scenario

    for d in _dirs(synth_dir)[:5]:
        scene = read_scenario(d)
        df = _tracks(d)
        assert scene.scenario_id == d.name
        assert scene.agents.num_agents == df.track_id.nunique()
        assert scene.agents.track_id[scene.focal_index] == df.focal_track_id.iloc[0]
        assert scene.agents.track_id[scene.av_index] == AV_TRACK_ID
        assert scene.agents.valid[scene.focal_index].all()
        assert scene.map.num_polygons > 0
