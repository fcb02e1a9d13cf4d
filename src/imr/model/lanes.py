"""Lane-following hypotheses: where an agent goes if it drives along the map's lane graph.

For every road vehicle (`LANE_FOLLOWER_TYPES`) of a `Batch`, `lane_hypotheses` finds the
lanes it is on (a centreline segment within ``max_distance`` metres whose direction is within
``max_heading`` of the agent's heading), walks the lane graph's successors from there until a
path is long enough for the horizon (or ends), and rolls each path out under a few
longitudinal profiles (`PROFILES`: ease off, keep the speed, brake, accelerate, stop). The ``K``
hypotheses of an agent are its (path, profile) pairs in a fixed order: profiles outer, paths
inner (paths by increasing total heading change, so world 0 is the straightest path at the
first profile), so an agent with three paths gets all three easing off and then all three
at constant speed. An agent with no lane, a pedestrian, or one with fewer than ``K`` pairs is filled up
with the constant-turn-rate hypotheses of `imr.model.anchors` (a fallback, flagged in
``on_lane``).

The start of a path is the agent's projection on the centreline; its lateral offset from it
fades out linearly over ``offset_fade`` steps, so the hypotheses start at the agent.
Everything is computed in the scene frame from ``Batch`` tensors (no map files) and returned in
each agent's frame, so it moves and turns with the scene. It is plain NumPy (a graph search per
agent, not a tensor program): tens of agents a scene, a handful of lanes each, yet about a tenth
of the demo's train step (55-60 ms of 620-700 ms for its 8 scenes, one thread). A run that sees
each scene many times (the demo: 9 visits a scene) passes a `LaneCache`, which keeps each scene's
lane part under a digest of exactly the inputs the search reads, so a repeated scene costs a
hash instead of a search and the output is the same array either way.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch

from imr.batch import Batch
from imr.constants import AV2_FREQ_HZ, ObjectType, PointSide, PolygonRelation, PolygonType
from imr.geometry import to_local

# who follows lanes: the AV2 road vehicles (pedestrians and the rest keep the kinematic fan)
LANE_FOLLOWER_TYPES: frozenset[int] = frozenset(
    int(t) for t in (ObjectType.VEHICLE, ObjectType.BUS, ObjectType.MOTORCYCLIST, ObjectType.CYCLIST)
)
# longitudinal profiles: (name, acceleration m/s^2) from the current speed, speed clipped at 0;
# "stop" brakes at 4 m/s^2. The order is what a focal vehicle of the synthetic world does most
# often (it eases off towards the intersection: median distance 0.76 of constant speed's over 6 s)
PROFILES: tuple[tuple[str, float], ...] = (("ease", -0.75), ("keep", 0.0), ("brake", -2.0),
                                           ("accelerate", 1.0), ("stop", -4.0), ("accelerate_hard", 2.0))


@dataclass(frozen=True)
class LaneSearch:
    """Thresholds of the path search (defaults suit AV2 and the synthetic world's 3.5 m lanes)."""

    max_distance: float = 3.0
    """metres from the agent to a centreline for that lane to be a start lane"""
    max_heading: float = 0.8
    """radians between the agent's heading and the centreline's direction at the start"""
    start_slack: float = 1.0
    """start lanes: every lane within this many metres of the nearest one (overlapping lanes)"""
    max_paths: int = 8
    """paths kept per agent, straightest first"""
    max_depth: int = 8
    """lanes per path at most"""
    offset_fade: int = 30
    """steps over which the agent's lateral offset from the centreline fades out"""


def _centrelines(x: dict[str, np.ndarray], b: int) -> dict[int, np.ndarray]:
    """{polygon index: [n, 2] float64 centreline, scene frame} of scene ``b``'s valid lanes
    (``x``: `_search_inputs` of the batch)."""
    pos = x["point_position"][b].astype(np.float64)  # [P, V, 2]
    ori = x["point_orientation"][b].astype(np.float64)  # [P, V]
    mag = x["point_magnitude"][b].astype(np.float64)  # [P, V]
    centre = (x["point_side"][b] == int(PointSide.CENTER)) & x["point_valid"][b]  # [P, V]
    lane = x["polygon_valid"][b] & (x["polygon_type"][b] != int(PolygonType.PEDESTRIAN))  # [P]
    lines: dict[int, np.ndarray] = {}
    for p in np.flatnonzero(lane & centre.any(1)):
        v = np.flatnonzero(centre[p])  # vectors in polyline order
        end = pos[p, v[-1]] + mag[p, v[-1]] * np.array([np.cos(ori[p, v[-1]]), np.sin(ori[p, v[-1]])])
        lines[int(p)] = np.concatenate([pos[p, v], end[None]], 0)  # [n + 1, 2]
    return lines


def _heading_change(path: np.ndarray) -> float:
    d = np.diff(path, axis=0)
    d = d[np.hypot(*d.T) > 1e-6]
    if len(d) < 2:
        return 0.0
    h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    return float(abs(h[-1] - h[0]))


@dataclass(frozen=True)
class _Segments:
    """Every centreline segment of a scene, for one vectorised start search of all its agents."""

    start: np.ndarray  # [S, 2]
    delta: np.ndarray  # [S, 2]
    polygon: np.ndarray  # [S] polygon index
    index: np.ndarray  # [S] segment index within its centreline
    heading: np.ndarray  # [S]

    @staticmethod
    def of(lines: dict[int, np.ndarray]) -> "_Segments":
        start = np.concatenate([ln[:-1] for ln in lines.values()], 0)
        delta = np.concatenate([np.diff(ln, axis=0) for ln in lines.values()], 0)
        polygon = np.concatenate([np.full(len(ln) - 1, p) for p, ln in lines.items()])
        index = np.concatenate([np.arange(len(ln) - 1) for ln in lines.values()])
        return _Segments(start, delta, polygon, index, np.arctan2(delta[:, 1], delta[:, 0]))


def _starts(seg: _Segments, x: np.ndarray, heading: float, cfg: LaneSearch) -> list[tuple[float, int, int, np.ndarray]]:
    """(distance, polygon, segment index, foot point) of the agent's start lanes, nearest first."""
    dd = np.maximum((seg.delta * seg.delta).sum(1), 1e-12)
    u = np.clip(((x - seg.start) * seg.delta).sum(1) / dd, 0.0, 1.0)  # [S]
    foot = seg.start + u[:, None] * seg.delta  # [S, 2]
    dist = np.hypot(*(foot - x).T)  # [S]
    dh = np.abs(np.arctan2(np.sin(seg.heading - heading), np.cos(seg.heading - heading)))
    ok = (dist <= cfg.max_distance) & (dh <= cfg.max_heading)
    if not ok.any():
        return []
    best: dict[int, int] = {}
    for i in np.flatnonzero(ok):  # the nearest segment of each lane
        p = int(seg.polygon[i])
        if p not in best or dist[i] < dist[best[p]]:
            best[p] = int(i)
    nearest = min(dist[i] for i in best.values())
    out = [(float(dist[i]), p, int(seg.index[i]), foot[i]) for p, i in best.items() if dist[i] <= nearest + cfg.start_slack]
    return sorted(out, key=lambda s: s[0])


def _paths(lines: dict[int, np.ndarray], succ: dict[int, list[int]], seg: _Segments, x: np.ndarray,
           heading: float, need: float, cfg: LaneSearch) -> list[np.ndarray]:
    """Polylines ``[n, 2]`` from the agent's projection along the lane graph, straightest first."""
    starts = _starts(seg, x, heading, cfg)
    if not starts:
        return []
    out: list[np.ndarray] = []
    stack = [(np.concatenate([foot[None], lines[p][i + 1:]], 0), p, 1) for _, p, i, foot in starts]
    while stack and len(out) < 4 * cfg.max_paths:
        path, p, depth = stack.pop()
        length = float(np.hypot(*np.diff(path, axis=0).T).sum())
        nxt = [s for s in succ.get(p, ()) if s in lines]
        if length >= need or not nxt or depth >= cfg.max_depth:
            out.append(path)
            continue
        for s in nxt:
            stack.append((np.concatenate([path, lines[s][1:]], 0), s, depth + 1))
    out.sort(key=_heading_change)
    return out[: cfg.max_paths]


def _roll(path: np.ndarray, arc: np.ndarray) -> np.ndarray:
    """Points ``[..., 2]`` at arc lengths ``arc [...]`` along ``path [n, 2]``, straight on past its end."""
    seg = np.hypot(*np.diff(path, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-6])
    path, seg = path[keep], seg[seg > 1e-6]
    if len(path) < 2:
        return np.broadcast_to(path[0], (*arc.shape, 2)).copy()
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    pts = np.stack([np.interp(arc, cum, path[:, 0]), np.interp(arc, cum, path[:, 1])], -1)  # [..., 2]
    beyond = arc > cum[-1]
    tail = (path[-1] - path[-2]) / seg[-1]
    pts[beyond] = path[-1] + (arc[beyond] - cum[-1])[:, None] * tail
    return pts


def arc_lengths(speed: float, num_future: int, dt: float) -> np.ndarray:
    """``[len(PROFILES), T_f]`` distance travelled at each step under each profile from ``speed``
    (m/s), the speed clipped at 0 (a braking profile stops and stays)."""
    t = np.arange(1, num_future + 1) * dt  # [T_f]
    out = []
    for _, acc in PROFILES:
        tt = np.minimum(t, speed / -acc) if acc < 0 else t  # a braking profile stops at v = 0
        out.append(speed * tt + 0.5 * acc * tt * tt)
    return np.stack(out)


LANE_CACHE_BYTES = 256 * 2**20
"""`LaneCache`'s default bound: a synthetic scene's lane part takes about 65 KB (8 demo
scenes: 0.52 MB), so the demo's 1000 scenes about 65 MB."""

SceneLanes = list[tuple[int, np.ndarray]]
"""One scene's lane part: ``(agent index, [n, T_f, 2] agent-frame points of its first n worlds)``."""


class LaneCache:
    """Least-recently-used memo of `lane_hypotheses`' per-scene lane part, bounded in bytes.

    A key is a digest of everything the search reads for one scene (its map arrays and its
    agents' last positions, headings, velocities, types and masks, with the batch's padding cut
    off) and of the search's arguments, so a scene seen again in another batch, padded to other
    sizes, hits; a changed scene (a mirror image, a replayed window) is another key. A memo, not
    model state: outputs are the same with or without it (`tests/test_lanes.py`).
    """

    def __init__(self, max_bytes: int = LANE_CACHE_BYTES) -> None:
        self.max_bytes = max_bytes
        self.bytes = 0
        self.hits = 0
        self.misses = 0
        self._items: OrderedDict[bytes, tuple[SceneLanes, int]] = OrderedDict()

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key: bytes) -> SceneLanes | None:
        if (item := self._items.get(key)) is None:
            self.misses += 1
            return None
        self._items.move_to_end(key)
        self.hits += 1
        return item[0]

    def put(self, key: bytes, lanes: SceneLanes) -> None:
        size = sum(pts.nbytes for _, pts in lanes) + 64
        if key in self._items or size > self.max_bytes:
            return
        self._items[key] = (lanes, size)
        self.bytes += size
        while self.bytes > self.max_bytes:
            _, (_, old) = self._items.popitem(last=False)
            self.bytes -= old


def _count(valid: np.ndarray) -> int:
    """Length of ``valid [N]`` up to its last True (0 if none): a scene's own extent in a padded axis."""
    nz = np.flatnonzero(valid)
    return int(nz[-1]) + 1 if len(nz) else 0


def _scene_key(arrays: dict[str, np.ndarray], b: int, args: tuple) -> bytes:
    """Digest of scene ``b``'s search inputs (``arrays`` of the whole batch) and ``args``."""
    p = _count(arrays["polygon_valid"][b])
    v = _count(arrays["point_valid"][b, :p].any(0)) if p else 0
    a = _count(arrays["agent_mask"][b])
    h = hashlib.blake2b(repr((args, p, v, a)).encode(), digest_size=16)
    for name, x in arrays.items():  # each field cut to the scene's own agents, polygons, points
        if name.startswith("agent"):
            part = x[b, :a]
        elif name.startswith("point"):
            part = x[b, :p, :v]
        else:  # polygon fields; the relation is [P, P]
            part = x[b, :p, :p] if name == "polygon_relation" else x[b, :p]
        h.update(np.ascontiguousarray(part).tobytes())
    return h.digest()


def _search_inputs(batch: Batch) -> dict[str, np.ndarray]:
    """The `Batch` fields the lane search reads, as NumPy (agents at ``t = T_h - 1``)."""
    return {
        "agent_mask": batch.agent_mask.cpu().numpy(), "agent_valid": batch.agent_valid[:, :, -1].cpu().numpy(),
        "agent_type": batch.agent_type.cpu().numpy(), "agent_position": batch.agent_position[:, :, -1].cpu().numpy(),
        "agent_theta": batch.agent_theta.cpu().numpy(), "agent_velocity": batch.agent_velocity[:, :, -1].cpu().numpy(),
        "polygon_valid": batch.polygon_valid.cpu().numpy(), "polygon_type": batch.polygon_type.cpu().numpy(),
        "polygon_relation": batch.polygon_relation.cpu().numpy(),
        **{f"point_{k}": getattr(batch, f"point_{k}").cpu().numpy()
           for k in ("position", "orientation", "magnitude", "side", "valid")},
    }


def _scene_lanes(x: dict[str, np.ndarray], b: int, follower: np.ndarray, num_worlds: int,
                 num_future: int, dt: float, cfg: LaneSearch) -> SceneLanes:
    """The lane part of scene ``b`` (``x``: `_search_inputs` of the batch): each lane follower's
    first (path, profile) pairs."""
    lines = _centrelines(x, b)
    if not lines:
        return []
    rel = x["polygon_relation"][b]
    succ = {i: [int(j) for j in np.flatnonzero(rel[i] == int(PolygonRelation.SUCCESSOR))] for i in lines}
    seg = _Segments.of(lines)
    fade = np.clip(1.0 - np.arange(1, num_future + 1) / max(cfg.offset_fade, 1), 0.0, None)[:, None]  # [T_f, 1]
    out: SceneLanes = []
    for a in np.flatnonzero(follower):
        x_now = x["agent_position"][b, a].astype(np.float64)  # [2]
        theta = float(x["agent_theta"][b, a])
        speed = float(np.hypot(*x["agent_velocity"][b, a].astype(np.float64)))
        arcs = arc_lengths(speed, num_future, dt)  # [R, T_f]
        paths = _paths(lines, succ, seg, x_now, theta, float(arcs.max()) + 1.0, cfg)
        if not paths:
            continue
        offset = x_now - paths[0][0]  # [2] lateral offset from the straightest path's foot
        pairs = [(r, q) for r in range(len(PROFILES)) for q in range(len(paths))][:num_worlds]
        profile, path_of = np.array(pairs).T  # [n] each: world k = (profile, path) pairs[k]
        pts = np.empty((len(pairs), num_future, 2))  # [n, T_f, 2] scene frame
        for q in np.unique(path_of):  # each path rolled once, under all its profiles
            pts[path_of == q] = _roll(paths[q], arcs[profile[path_of == q]])
        out.append((int(a), to_local(pts + fade * offset, x_now, theta)))
    return out


def lane_hypotheses(batch: Batch, fallback: torch.Tensor, num_future: int, dt: float = 1.0 / AV2_FREQ_HZ,
                    cfg: LaneSearch = LaneSearch(), cache: LaneCache | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """``fallback [B, A, K, T_f, 2]`` agent-frame hypotheses (the kinematic fan) with every lane
    follower's first (path, profile) pairs put in its first worlds; ``cache`` (optional) reuses
    the lane part of scenes searched before (`LaneCache`: the same numbers).

    Returns ``loc [B, A, K, T_f, 2]`` (agent frame, ``fallback``'s dtype and device) and
    ``on_lane [B, A, K]`` bool (True where a world follows a lane path).
    """
    B, A, K = fallback.shape[:3]
    loc = fallback.detach().double().cpu().numpy().copy()
    on_lane = np.zeros((B, A, K), dtype=bool)
    x = _search_inputs(batch)
    follower = x["agent_mask"] & x["agent_valid"] & np.isin(x["agent_type"], list(LANE_FOLLOWER_TYPES))  # [B, A]
    for b in range(B):
        if not follower[b].any():
            continue
        key = None if cache is None else _scene_key(x, b, (K, num_future, dt, cfg))
        lanes = None if key is None else cache.get(key)
        if lanes is None:
            lanes = _scene_lanes(x, b, follower[b], K, num_future, dt, cfg)
            if cache is not None:
                cache.put(key, lanes)
        for a, pts in lanes:
            loc[b, a, : len(pts)] = pts
            on_lane[b, a, : len(pts)] = True
    out = torch.from_numpy(loc).to(device=fallback.device, dtype=fallback.dtype)
    return out, torch.from_numpy(on_lane).to(fallback.device)
