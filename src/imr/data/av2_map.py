"""AV2 map JSON (``log_map_archive_<id>.json``) → `MapFeatures`, vectorised.

The JSON is parsed once with orjson; every polyline of the map is then flattened into one
``[N, 2]`` coordinate array and the point vectors, types, sides and owners are computed for
all polylines at once by concatenation (no per-point Python). Layout, as in QCNet:

- polygons ``[0, L)``: the ``L`` lane segments, in JSON order; position = first centreline
  point, orientation = heading of the first centreline vector, type from ``lane_type``;
- polygons ``[L, L + C)`` and ``[L + C, L + 2C)``: each of the ``C`` pedestrian crossings
  once per direction (start → end, then end → start; opposite orientations, type
  PEDESTRIAN, intersection flag UNKNOWN);
- points, sorted by polygon: lanes give their left boundary (its mark type, side LEFT), right
  boundary (side RIGHT) and centreline (CENTERLINE, side CENTER); crosswalks give their
  two edges (CROSSWALK, the edge on the left of the walking direction is side LEFT) and the
  centre line between them (CENTERLINE, one vector per ~2 m). A polyline of ``n`` points
  gives ``n - 1`` vectors;
- lane graph: ``edge_index[:, m] = (i, j)`` with ``edge_type[m]`` = relation of lane ``j`` to
  lane ``i`` (j is a PREDECESSOR / SUCCESSOR / LEFT / RIGHT neighbour of i). Ids that are
  not in this map and null neighbours are dropped.

The centreline is the ``centerline`` the file stores; a lane without one gets the centreline
the official API computes (``av2.geometry.interpolate.compute_midpoint_line`` on the 3-D
boundaries with 10 points), re-implemented in :func:`midpoint_line`.
"""

from __future__ import annotations

import math
from itertools import chain
from operator import itemgetter
from pathlib import Path
from typing import Sequence

import numpy as np
import orjson

from imr.constants import (
    LANE_TYPE_BY_NAME,
    MARK_TYPE_BY_NAME,
    IntersectionFlag,
    PointSide,
    PointType,
    PolygonRelation,
    PolygonType,
)
from imr.data.scene import MapFeatures, SceneError

NUM_CENTERLINE_INTERP_PTS = 10  # av2.geometry.interpolate.NUM_CENTERLINE_INTERP_PTS
CROSSWALK_CENTERLINE_STEP_M = 2.0  # QCNet: one crosswalk centre-line vector per ~2 m

_LANE_KEYS = (
    "id", "lane_type", "left_lane_mark_type", "right_lane_mark_type", "is_intersection",
    "left_lane_boundary", "right_lane_boundary", "predecessors", "successors",
    "left_neighbor_id", "right_neighbor_id",
)  # fmt: skip
_xy = itemgetter("x", "y")
_xyz = itemgetter("x", "y", "z")


def _coords(polylines: list[list[dict]], getter=_xy, dim: int = 2) -> np.ndarray:
    """All points of ``polylines`` (lists of ``{"x", "y", "z"}`` dicts) → ``[N, dim]`` float64."""
    n = sum(map(len, polylines))
    flat = np.fromiter(chain.from_iterable(map(getter, chain.from_iterable(polylines))), np.float64, n * dim)
    return flat.reshape(n, dim)


def interp_arc(num: int, points: np.ndarray) -> np.ndarray:
    """``num`` points equally spaced in chord length along ``points [n, d]`` → ``[num, d]``.

    Same parameterisation as ``av2.geometry.interpolate.interp_arc`` (chordal, linear).
    """
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)  # [n - 1]
    cum = np.concatenate([[0.0], np.cumsum(seg)]) / max(seg.sum(), np.finfo(np.float64).tiny)  # [n]
    s = np.linspace(0.0, 1.0, num)  # [num]
    k = np.clip(np.digitize(s, cum), 1, len(points) - 1)  # segment (k - 1, k) holding s
    k[s <= 0] = 1
    k[s >= 1] = len(points) - 1
    frac = (s - cum[k - 1]) / np.maximum(cum[k] - cum[k - 1], np.finfo(np.float64).tiny)
    return points[k - 1] + (points[k] - points[k - 1]) * frac[:, None]


def midpoint_line(left: np.ndarray, right: np.ndarray, num: int = NUM_CENTERLINE_INTERP_PTS) -> np.ndarray:
    """Centre line between boundaries ``left [m, d]`` and ``right [n, d]`` → ``[num or max(m,n), d]``.

    As ``av2.geometry.interpolate.compute_midpoint_line``: a one-point boundary (cul-de-sac)
    pivots around that point; otherwise both boundaries are resampled to ``num`` points.
    """
    if len(left) == 1:
        return (left + right) / 2.0
    if len(right) == 1:
        return (right + left) / 2.0
    return (interp_arc(num, left) + interp_arc(num, right)) / 2.0


def _lookup(sorted_ids: np.ndarray, order: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index of each ``query`` id in the original id array, -1 where absent."""
    pos = np.clip(np.searchsorted(sorted_ids, query), 0, max(len(sorted_ids) - 1, 0))
    if len(sorted_ids) == 0:
        return np.full(len(query), -1, np.int64)
    return np.where(sorted_ids[pos] == query, order[pos], -1)


def _lane_graph(cols: dict[str, tuple], lane_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lane-graph edges → ``edge_index [2, M]``, ``edge_type [M]`` (relation of dst to src).

    ``cols``: the lanes' JSON fields by name (one tuple per field, ``L`` values each).
    """
    L = len(lane_ids)
    order = np.argsort(lane_ids, kind="stable")
    sorted_ids = lane_ids[order]
    src, dst, rel = [], [], []
    for key, relation in (("predecessors", PolygonRelation.PREDECESSOR), ("successors", PolygonRelation.SUCCESSOR)):
        lists = [x or () for x in cols[key]]
        counts = np.fromiter(map(len, lists), np.int64, L)
        ids = np.fromiter(chain.from_iterable(lists), np.int64, int(counts.sum()))
        src.append(np.repeat(np.arange(L), counts))
        dst.append(_lookup(sorted_ids, order, ids))
        rel.append(np.full(len(ids), int(relation), np.int64))
    for key, relation in (("left_neighbor_id", PolygonRelation.LEFT), ("right_neighbor_id", PolygonRelation.RIGHT)):
        ids = np.array([-1 if x is None else x for x in cols[key]], np.int64).reshape(L)
        src.append(np.arange(L))
        dst.append(np.where(ids < 0, -1, _lookup(sorted_ids, order, ids)))
        rel.append(np.full(L, int(relation), np.int64))
    src_a, dst_a, rel_a = np.concatenate(src), np.concatenate(dst), np.concatenate(rel)
    keep = dst_a >= 0
    return np.stack([src_a[keep], dst_a[keep]]).astype(np.int64), rel_a[keep]


def _crosswalk_geometry(e1: np.ndarray, e2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One crosswalk's edges ``[n, 3]`` → (left edge, right edge, centre line, start→end ``[3]``).

    As QCNet: start/end = midpoints of the edges' first/last points; the edge whose midpoint is
    on the left of start → end is the left one; the centre line has one vector per ~2 m.
    """
    start, end = (e1[0] + e2[0]) / 2.0, (e1[-1] + e2[-1]) / 2.0  # [3]
    d = end - start
    mid1 = (e1[0] + e1[-1]) / 2.0
    e1_left = d[0] * (mid1[1] - start[1]) - d[1] * (mid1[0] - start[0]) > 0  # side_to_directed_lineseg
    left, right = (e1, e2) if e1_left else (e2, e1)
    num_vectors = math.ceil(float(np.hypot(d[0], d[1])) / CROSSWALK_CENTERLINE_STEP_M)
    return left, right, midpoint_line(left, right, num_vectors + 1), d


def _crosswalk_polylines(crossings: list[dict]) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Crosswalks → polylines of both directions, polygon positions ``[2C, 2]``, orientations ``[2C]``.

    Polylines come as ``[fwd_0: left, right, centre, ..., fwd_C-1, bwd_0: left, right, centre, ...]``;
    the backward direction walks the right edge reversed (side LEFT), the left edge reversed
    (side RIGHT) and the centre line reversed. Crosswalks whose edges both have two points
    (all of the released maps) are done at once; others one by one.
    """
    C = len(crossings)
    if C == 0:
        return [], np.zeros((0, 2)), np.zeros(0)
    e1s = [cw["edge1"] for cw in crossings]
    e2s = [cw["edge2"] for cw in crossings]
    fwd, bwd = [None] * C, [None] * C
    pos, dirs = np.zeros((C, 2, 2)), np.zeros((C, 2))
    simple = np.array([len(a) == 2 and len(b) == 2 for a, b in zip(e1s, e2s)])
    idx = np.flatnonzero(simple)
    if len(idx):
        e1 = _coords([e1s[i] for i in idx]).reshape(-1, 2, 2)  # [c, 2, 2]
        e2 = _coords([e2s[i] for i in idx]).reshape(-1, 2, 2)
        start, end = (e1[:, 0] + e2[:, 0]) / 2.0, (e1[:, 1] + e2[:, 1]) / 2.0  # [c, 2]
        d = end - start
        mid1 = e1.mean(1)
        e1_left = (d[:, 0] * (mid1[:, 1] - start[:, 1]) - d[:, 1] * (mid1[:, 0] - start[:, 0]) > 0)[:, None, None]
        left, right = np.where(e1_left, e1, e2), np.where(e1_left, e2, e1)  # [c, 2, 2]
        n_pts = np.ceil(np.hypot(d[:, 0], d[:, 1]) / CROSSWALK_CENTERLINE_STEP_M).astype(np.int64) + 1  # [c]
        offs = np.cumsum(n_pts) - n_pts
        k = np.arange(int(n_pts.sum())) - np.repeat(offs, n_pts)
        s = k / np.maximum(np.repeat(n_pts - 1, n_pts), 1)  # [sum n_pts] in [0, 1]
        centre = np.repeat(start, n_pts, 0) + s[:, None] * np.repeat(d, n_pts, 0)  # two-point edges: linear
        centres = np.split(centre, offs[1:])
        for c, i in enumerate(idx):
            fwd[i] = (left[c], right[c], centres[c])
        pos[idx, 0], pos[idx, 1], dirs[idx] = start, end, d
    for i in np.flatnonzero(~simple):
        left, right, centre, d = _crosswalk_geometry(_coords([e1s[i]], _xyz, 3), _coords([e2s[i]], _xyz, 3))
        fwd[i] = (left[:, :2], right[:, :2], centre[:, :2])
        pos[i, 0], pos[i, 1] = left[0, :2] / 2 + right[0, :2] / 2, left[-1, :2] / 2 + right[-1, :2] / 2
        dirs[i] = d[:2]
    for i, (left, right, centre) in enumerate(fwd):
        bwd[i] = (right[::-1], left[::-1], centre[::-1])
    orient = np.arctan2(dirs[:, 1], dirs[:, 0])  # [C]
    lines = [pl for tri in fwd + bwd for pl in tri]
    return lines, np.concatenate([pos[:, 0], pos[:, 1]]), np.concatenate([orient, np.arctan2(-dirs[:, 1], -dirs[:, 0])])


def _lane_centerlines(lanes: list[dict], path: Path) -> list:
    """Each lane's centreline as stored, or computed as av2 does where the key is missing."""
    out = []
    for ls in lanes:
        cl = ls.get("centerline")
        if cl is None:
            left = _coords([ls["left_lane_boundary"]], _xyz, 3)
            right = _coords([ls["right_lane_boundary"]], _xyz, 3)
            cl = [{"x": x, "y": y} for x, y in midpoint_line(left, right)[:, :2].tolist()]
        if len(cl) < 2:
            raise SceneError(f"{path}: lane segment {ls.get('id')} has a centreline of {len(cl)} point(s); need >= 2")
        out.append(cl)
    return out


def _name_codes(names: Sequence[str], table: dict[str, int], what: str, path: Path) -> np.ndarray:
    """Vocabulary codes of ``names``; unknown names raise a SceneError."""
    try:
        return np.fromiter(map(table.__getitem__, names), np.int64, len(names))
    except KeyError as e:
        raise SceneError(f"{path}: unknown {what} {e.args[0]!r}; expected one of {sorted(table)}") from None


def map_from_dict(data: dict, path: Path) -> MapFeatures:
    """Parsed map JSON ``data`` (from file ``path``, for messages) → `MapFeatures`."""
    try:
        lanes = list(data["lane_segments"].values())
        crossings = list(data.get("pedestrian_crossings", {}).values())
        areas = list(data.get("drivable_areas", {}).values())
        cols = dict(zip(_LANE_KEYS, zip(*map(itemgetter(*_LANE_KEYS), lanes)))) if lanes else dict.fromkeys(_LANE_KEYS, ())
        centres = _lane_centerlines(lanes, path)
        lane_ids = np.array(cols["id"], np.int64).reshape(len(lanes))
        lane_type = _name_codes(cols["lane_type"], LANE_TYPE_BY_NAME, "lane_type", path)
        left_type = _name_codes(cols["left_lane_mark_type"], MARK_TYPE_BY_NAME, "lane mark type", path)
        right_type = _name_codes(cols["right_lane_mark_type"], MARK_TYPE_BY_NAME, "lane mark type", path)
        is_inter = np.array(cols["is_intersection"], bool).reshape(len(lanes))
        lane_lines = list(chain.from_iterable(zip(cols["left_lane_boundary"], cols["right_lane_boundary"], centres)))
        lane_xy = _coords(lane_lines)  # [N_lane, 2]
        cw_lines, cw_pos, cw_ori = _crosswalk_polylines(crossings)
        edge_index, edge_type = _lane_graph(cols, lane_ids)
        da = [_coords([a["area_boundary"]]) for a in areas]
        cw_ids = np.fromiter((cw["id"] for cw in crossings), np.int64, len(crossings))
    except (KeyError, TypeError, AttributeError, ValueError) as e:
        if isinstance(e, SceneError):
            raise
        raise SceneError(f"{path}: malformed AV2 map ({type(e).__name__}: {e}); expected lane_segments, "
                         "pedestrian_crossings, drivable_areas as in the released dataset") from None
    L, C = len(lanes), len(crossings)
    # --- polylines in polygon order: lanes (left, right, centre), crosswalks fwd, crosswalks bwd
    xy = np.concatenate([lane_xy] + cw_lines) if cw_lines else lane_xy  # [N, 2]
    lengths = np.concatenate([np.fromiter(map(len, lane_lines), np.int64, len(lane_lines)),
                              np.fromiter(map(len, cw_lines), np.int64, len(cw_lines))])  # [3P]
    line_type = np.concatenate([np.stack([left_type, right_type, np.full(L, int(PointType.CENTERLINE))], 1).ravel(),
                                np.tile([int(PointType.CROSSWALK), int(PointType.CROSSWALK), int(PointType.CENTERLINE)], 2 * C)])
    line_side = np.tile([int(PointSide.LEFT), int(PointSide.RIGHT), int(PointSide.CENTER)], L + 2 * C)  # [3P]
    line_polygon = np.repeat(np.arange(L + 2 * C), 3)  # [3P]
    # --- vectors: every point except the last of its polyline starts one
    ends = np.cumsum(lengths)  # [3P]
    is_start = np.ones(len(xy), bool)
    is_start[ends[lengths > 0] - 1] = False
    start_idx = np.flatnonzero(is_start)  # [V]
    vec = xy[start_idx + 1] - xy[start_idx]  # [V, 2]
    n_vec = np.maximum(lengths - 1, 0)  # [3P]
    # --- lane polygons from the first centreline vector
    cl_first = (ends - lengths)[2::3][:L]  # index of each lane centreline's first point
    lane_vec = xy[cl_first + 1] - xy[cl_first]  # [L, 2]
    return MapFeatures(
        polygon_id=np.concatenate([lane_ids, cw_ids, cw_ids]),
        polygon_position=np.concatenate([xy[cl_first], cw_pos]),
        polygon_orientation=np.concatenate([np.arctan2(lane_vec[:, 1], lane_vec[:, 0]), cw_ori]),
        polygon_type=np.concatenate([lane_type, np.full(2 * C, int(PolygonType.PEDESTRIAN), np.int64)]),
        polygon_is_intersection=np.concatenate([
            np.where(is_inter, int(IntersectionFlag.TRUE), int(IntersectionFlag.FALSE)).astype(np.int64),
            np.full(2 * C, int(IntersectionFlag.UNKNOWN), np.int64)]),
        point_position=xy[start_idx],
        point_orientation=np.arctan2(vec[:, 1], vec[:, 0]),
        point_magnitude=np.hypot(vec[:, 0], vec[:, 1]),
        point_type=np.repeat(line_type, n_vec).astype(np.int64),
        point_side=np.repeat(line_side, n_vec).astype(np.int64),
        point_polygon=np.repeat(line_polygon, n_vec).astype(np.int64),
        edge_index=edge_index,
        edge_type=edge_type,
        drivable_areas=[np.concatenate([a, a[:1]]) for a in da if len(a)],
    )


def read_map(json_path: str | Path) -> MapFeatures:
    """Read an AV2 ``log_map_archive_<id>.json`` → `MapFeatures` (see the module docstring)."""
    path = Path(json_path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise SceneError(f"{path}: cannot read map file ({e.strerror or e})") from None
    try:
        data = orjson.loads(raw)
    except orjson.JSONDecodeError as e:
        raise SceneError(f"{path}: map file is not valid JSON ({e}); re-extract it from the AV2 release") from None
    if not isinstance(data, dict):
        raise SceneError(f"{path}: map JSON must be an object with lane_segments, got {type(data).__name__}")
    return map_from_dict(data, path)
