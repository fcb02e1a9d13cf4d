"""Parity of `imr.data.av2` with the official ``av2`` loaders on every shared AV2 scenario."""

from __future__ import annotations

import math
import shutil

import numpy as np
import orjson
import pytest

from imr.constants import (
    AV2_NUM_HISTORY,
    LANE_TYPE_BY_NAME,
    MARK_TYPE_BY_NAME,
    OBJECT_TYPE_BY_NAME,
    IntersectionFlag,
    PointSide,
    PointType,
    PolygonRelation,
    PolygonType,
)
from imr.data.av2 import find_scenario_files, read_map, read_scenario

av2_sf = pytest.importorskip("av2.datasets.motion_forecasting.scenario_serialization")
av2_map_api = pytest.importorskip("av2.map.map_api")
av2_interp = pytest.importorskip("av2.geometry.interpolate")


def _polyline(m, polygon: int, side: PointSide) -> tuple[np.ndarray, np.ndarray]:
    """Rebuild polygon's polyline on ``side`` from its vectors → (points [n, 2], vector types [n-1])."""
    sel = (m.point_polygon == polygon) & (m.point_side == side)
    start = m.point_position[sel]
    ang, mag = m.point_orientation[sel], m.point_magnitude[sel]
    last = start[-1] + mag[-1] * np.array([math.cos(ang[-1]), math.sin(ang[-1])])
    ends = start + mag[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    np.testing.assert_allclose(ends[:-1], start[1:], atol=1e-9)  # vectors chain head to tail
    return np.concatenate([start, last[None]]), m.point_type[sel]


def test_every_shared_scenario_is_found(av2_dirs):
    assert len(av2_dirs) >= 3
    for d in av2_dirs:
        parquet, json = find_scenario_files(d)
        assert parquet.name == f"scenario_{d.name}.parquet" and json.name == f"log_map_archive_{d.name}.json"


def test_tracks_match_official_loader(av2_dirs):
    for d in av2_dirs:
        parquet, _ = find_scenario_files(d)
        ref = av2_sf.load_argoverse_scenario_parquet(parquet)
        scene = read_scenario(d)
        ag = scene.agents
        assert scene.scenario_id == ref.scenario_id and scene.city == ref.city_name
        assert list(ag.track_id) == [t.track_id for t in ref.tracks]  # same order: sorted ids
        assert ag.track_id[scene.focal_index] == ref.focal_track_id
        assert ag.track_id[scene.av_index] == "AV"
        for a, track in enumerate(ref.tracks):
            assert ag.type[a] == OBJECT_TYPE_BY_NAME[track.object_type.value]
            assert ag.category[a] == track.category.value
            steps = np.array([s.timestep for s in track.object_states])
            expect_valid = np.zeros(ag.num_steps, bool)
            expect_valid[steps] = True
            np.testing.assert_array_equal(ag.valid[a], expect_valid, err_msg=f"{d.name} track {track.track_id}")
            np.testing.assert_array_equal(ag.position[a, steps], [s.position for s in track.object_states])
            np.testing.assert_array_equal(ag.heading[a, steps], [s.heading for s in track.object_states])
            np.testing.assert_array_equal(ag.velocity[a, steps], [s.velocity for s in track.object_states])
            assert not ag.position[a, ~expect_valid].any() and not ag.heading[a, ~expect_valid].any()
        assert ag.position.dtype == np.float64 and ag.valid.dtype == bool


def test_steps_per_split(av2_dirs):
    for d in av2_dirs:
        scene = read_scenario(d)
        assert scene.num_history == AV2_NUM_HISTORY
        if d.parent.name == "test":
            assert scene.agents.num_steps == AV2_NUM_HISTORY and scene.num_future == 0
        else:
            assert scene.agents.num_steps == 110 and scene.num_future == 60
            assert scene.agents.valid[scene.focal_index].all()  # the focal track spans the scenario


def official_maps(av2_dirs):
    """``(map JSON path, the official av2 ArgoverseStaticMap, our read_map)`` of every shared scenario."""
    for d in av2_dirs:
        _, json = find_scenario_files(d)
        yield json, av2_map_api.ArgoverseStaticMap.from_json(json), read_map(json)


def test_lanes_match_official_map(av2_dirs):
    for json, ref, m in official_maps(av2_dirs):
        raw = orjson.loads(json.read_bytes())["lane_segments"]
        lanes = np.flatnonzero(m.polygon_type != PolygonType.PEDESTRIAN)
        assert sorted(m.polygon_id[lanes]) == sorted(ref.vector_lane_segments)
        for p in lanes:
            ls = ref.vector_lane_segments[int(m.polygon_id[p])]
            left, left_t = _polyline(m, p, PointSide.LEFT)
            right, right_t = _polyline(m, p, PointSide.RIGHT)
            centre, centre_t = _polyline(m, p, PointSide.CENTER)
            np.testing.assert_allclose(left, ls.left_lane_boundary.xyz[:, :2], atol=1e-9)
            np.testing.assert_allclose(right, ls.right_lane_boundary.xyz[:, :2], atol=1e-9)
            assert set(left_t) == {MARK_TYPE_BY_NAME[ls.left_mark_type.value]}
            assert set(right_t) == {MARK_TYPE_BY_NAME[ls.right_mark_type.value]}
            assert set(centre_t) == {PointType.CENTERLINE}
            stored = np.array([[q["x"], q["y"]] for q in raw[str(ls.id)]["centerline"]])
            np.testing.assert_allclose(centre, stored, atol=1e-9)
            computed = ref.get_lane_segment_centerline(ls.id)[:, :2]  # stored and computed agree at the ends (1 cm rounding)
            assert np.abs(centre[[0, -1]] - computed[[0, -1]]).max() < 0.02
            assert m.polygon_type[p] == LANE_TYPE_BY_NAME[ls.lane_type.value]
            flag = IntersectionFlag.TRUE if ls.is_intersection else IntersectionFlag.FALSE
            assert m.polygon_is_intersection[p] == flag
            np.testing.assert_allclose(m.polygon_position[p], centre[0])
            v = centre[1] - centre[0]
            assert abs(m.polygon_orientation[p] - math.atan2(v[1], v[0])) < 1e-12


def test_lane_graph_matches_official_map(av2_dirs):
    for json, ref, m in official_maps(av2_dirs):
        ids = [int(i) for i in m.polygon_id]
        expect = set()
        for lid, ls in ref.vector_lane_segments.items():
            rels = [(j, PolygonRelation.PREDECESSOR) for j in ls.predecessors]
            rels += [(j, PolygonRelation.SUCCESSOR) for j in ls.successors]
            rels += [(ls.left_neighbor_id, PolygonRelation.LEFT), (ls.right_neighbor_id, PolygonRelation.RIGHT)]
            expect |= {(lid, j, int(r)) for j, r in rels if j is not None and j in ref.vector_lane_segments}
        got = {(ids[i], ids[j], int(r)) for (i, j), r in zip(m.edge_index.T, m.edge_type)}
        assert got == expect and len(got) == m.edge_index.shape[1]
        assert len(expect) > 0


def test_crosswalks_match_official_map(av2_dirs):
    for json, ref, m in official_maps(av2_dirs):
        cw = np.flatnonzero(m.polygon_type == PolygonType.PEDESTRIAN)
        assert len(cw) == 2 * len(ref.vector_pedestrian_crossings)
        for pid, pc in ref.vector_pedestrian_crossings.items():
            fwd, bwd = cw[m.polygon_id[cw] == pid]  # both directions present, forward first
            e1, e2 = pc.edge1.xyz[:, :2], pc.edge2.xyz[:, :2]
            left, lt = _polyline(m, fwd, PointSide.LEFT)
            right, rt = _polyline(m, fwd, PointSide.RIGHT)
            assert {lt.tobytes(), rt.tobytes()} == {np.full(len(e1) - 1, int(PointType.CROSSWALK)).tobytes()}
            pair = (left, right)
            assert any(np.allclose(a, x) and np.allclose(b, y) for (a, b) in (pair,) for x, y in ((e1, e2), (e2, e1)))
            # QCNet's centre line: av2's midpoint line with one vector per ~2 m
            start, end = (e1[0] + e2[0]) / 2, (e1[-1] + e2[-1]) / 2
            n = math.ceil(np.linalg.norm(end - start) / 2.0) + 1
            expect_c = av2_interp.compute_midpoint_line(left, right, n)[0]
            centre, ct = _polyline(m, fwd, PointSide.CENTER)
            np.testing.assert_allclose(centre, expect_c, atol=1e-9)
            assert set(ct) == {PointType.CENTERLINE}
            # the walking direction's left edge is on the left of start -> end
            dvec, mid = end - start, left.mean(0) - start
            assert dvec[0] * mid[1] - dvec[1] * mid[0] > 0
            # the other direction: same edges and centre reversed, orientation opposite
            np.testing.assert_allclose(_polyline(m, bwd, PointSide.LEFT)[0], right[::-1])
            np.testing.assert_allclose(_polyline(m, bwd, PointSide.RIGHT)[0], left[::-1])
            np.testing.assert_allclose(_polyline(m, bwd, PointSide.CENTER)[0], centre[::-1], atol=1e-9)
            np.testing.assert_allclose(m.polygon_position[[fwd, bwd]], [start, end])
            diff = (m.polygon_orientation[fwd] - m.polygon_orientation[bwd]) % (2 * math.pi)
            assert abs(diff - math.pi) < 1e-9
            assert (m.polygon_is_intersection[[fwd, bwd]] == IntersectionFlag.UNKNOWN).all()


def test_drivable_areas_closed(av2_dirs):
    for json, ref, m in official_maps(av2_dirs):
        raw = orjson.loads(json.read_bytes())["drivable_areas"].values()
        expect = [da.xyz[:, :2] for da in ref.vector_drivable_areas.values()]  # av2 closes them too
        assert len(m.drivable_areas) == len(expect) == len(raw)
        for got, pts, stored in zip(m.drivable_areas, expect, raw):
            assert len(got) == len(stored["area_boundary"]) + 1  # stored open, returned closed
            np.testing.assert_allclose(got, pts)
            np.testing.assert_array_equal(got[0], got[-1])


def test_map_arrays_consistent(av2_dirs):
    for d in av2_dirs:
        m = read_scenario(d).map
        P, N = m.num_polygons, len(m.point_position)
        assert all(len(getattr(m, k)) == P for k in ("polygon_id", "polygon_orientation", "polygon_type", "polygon_is_intersection"))
        assert all(len(getattr(m, k)) == N for k in ("point_orientation", "point_magnitude", "point_type", "point_side", "point_polygon"))
        assert (np.diff(m.point_polygon) >= 0).all() and set(m.point_polygon) == set(range(P))
        assert np.isfinite(m.point_position).all() and (m.point_magnitude >= 0).all()
        assert (np.abs(m.polygon_orientation) <= math.pi).all()


def test_missing_centerline_is_computed_as_av2_does(av2_dirs, tmp_path):
    d = av2_dirs[0]
    _, json = find_scenario_files(d)
    data = orjson.loads(json.read_bytes())
    for ls in data["lane_segments"].values():
        del ls["centerline"]
    stripped = tmp_path / json.name
    stripped.write_bytes(orjson.dumps(data))
    ref = av2_map_api.ArgoverseStaticMap.from_json(stripped)
    m = read_map(stripped)
    for p in np.flatnonzero(m.polygon_type != PolygonType.PEDESTRIAN):
        centre, _ = _polyline(m, p, PointSide.CENTER)
        np.testing.assert_allclose(centre, ref.get_lane_segment_centerline(int(m.polygon_id[p]))[:, :2], atol=1e-9)


def test_reader_accepts_folder_without_matching_names(av2_dirs, tmp_path):
    """Files are found by pattern when the folder is not named after the scenario id."""
    src = av2_dirs[0]
    dst = tmp_path / "renamed"
    shutil.copytree(src, dst)
    a, b = read_scenario(src), read_scenario(dst)
    assert a.scenario_id == b.scenario_id
    np.testing.assert_array_equal(a.agents.position, b.agents.position)
    np.testing.assert_array_equal(a.map.point_position, b.map.point_position)


def test_row_order_does_not_matter(av2_dirs, tmp_path):
    """Shuffling the parquet rows gives the same Scene (tracks are indexed, not assumed contiguous)."""
    import pyarrow.parquet as pq

    src = next(d for d in av2_dirs if d.parent.name == "train")
    dst = tmp_path / src.name
    shutil.copytree(src, dst)
    parquet, _ = find_scenario_files(dst)
    table = pq.read_table(parquet)
    pq.write_table(table.take(np.random.default_rng(0).permutation(table.num_rows)), parquet)
    a, b = read_scenario(src), read_scenario(dst)
    assert (a.focal_index, a.av_index) == (b.focal_index, b.av_index)
    for name in ("track_id", "type", "category", "position", "heading", "velocity", "valid"):
        np.testing.assert_array_equal(getattr(a.agents, name), getattr(b.agents, name), err_msg=name)


def test_with_and_without_parquet_statistics(av2_dirs, tmp_path):
    """Per-scenario values come from footer statistics when present, else from the rows: same Scene."""
    import pyarrow.parquet as pq

    for d in av2_dirs:
        dst = tmp_path / d.name
        shutil.copytree(d, dst)
        parquet, _ = find_scenario_files(dst)
        pq.write_table(pq.read_table(parquet), parquet, write_statistics=False)
        assert pq.ParquetFile(parquet).metadata.row_group(0).column(0).statistics is None
        a, b = read_scenario(d), read_scenario(dst)
        assert (a.scenario_id, a.city, a.focal_index, a.av_index) == (b.scenario_id, b.city, b.focal_index, b.av_index)
        assert a.agents.num_steps == b.agents.num_steps
        np.testing.assert_array_equal(a.agents.position, b.agents.position)
