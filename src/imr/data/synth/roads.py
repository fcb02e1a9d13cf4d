"""Procedural 3- and 4-way intersections: lanes, lane graph, crosswalks, drivable areas, routes.

Everything is built in a local frame centred on the intersection (arm ``a`` points along
``u_a``; traffic keeps right) and then moved to a random city pose with `imr.geometry`.
A *route* is one way through the intersection for one inbound lane: the chain of lane
segments inbound arm -> connector -> outbound arm, with its dense centreline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from imr.geometry import to_global, wrap_angle

LANE_WIDTH_M = 3.5
ARM_LENGTH_M = 120.0  # from the stop line outwards
NEAR_SEGMENT_M = 25.0  # the lane segment next to the stop line
PATH_SPACING_M = 1.0  # resampling step of route centrelines
CROSSWALK_WIDTH_M = 3.0
SIDEWALK_WALK_M = 10.0  # pedestrians walk this far along the curb before and after crossing
MANEUVERS = ("straight", "left", "right")
CENTRE_MARKS = ("DOUBLE_SOLID_YELLOW", "SOLID_YELLOW", "DASHED_YELLOW")


@dataclass
class Lane:
    """One AV2 lane segment; polylines ``[n, 2]`` in the current frame."""

    id: int
    centerline: np.ndarray
    left: np.ndarray
    right: np.ndarray
    left_mark: str
    right_mark: str
    is_intersection: bool
    predecessors: list[int] = field(default_factory=list)
    successors: list[int] = field(default_factory=list)
    left_neighbor: int | None = None
    right_neighbor: int | None = None


@dataclass
class Route:
    """A path through the intersection from one inbound lane (arm ``approach``, lane ``lane``)."""

    maneuver: str  # one of MANEUVERS
    approach: int
    lane: int
    lane_ids: list[int]
    connector: int  # lane id of the intersection segment
    points: np.ndarray  # [n, 2] centreline resampled every PATH_SPACING_M
    s: np.ndarray  # [n] arc length of each point
    branch_s: float  # arc length of the stop line (start of the connector)
    exit_s: float  # arc length of the connector's end
    profile: tuple | None = None  # cached (points, heading, curve speed limit, length)


@dataclass
class RoadMap:
    lanes: dict[int, Lane]
    crosswalks: dict[int, tuple[np.ndarray, np.ndarray]]  # id -> (edge1 [2, 2], edge2 [2, 2])
    drivable: dict[int, np.ndarray]  # id -> open polygon [n, 2]
    routes: list[Route]
    walks: list[np.ndarray]  # pedestrian paths [n, 2] along and across the crosswalks
    parking: list[tuple[np.ndarray, float]]  # (position [2], heading) of kerbside slots
    conflicts: set[tuple[int, int]]  # pairs of connector ids whose paths come close
    route_probs: dict[int, dict[str, float]]  # approach arm -> maneuver -> probability
    num_lanes: int
    elevation: float


def _rot90(v: np.ndarray) -> np.ndarray:
    return np.stack([-v[..., 1], v[..., 0]], -1)


def resample(poly: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """``poly [n, 2]`` -> (points [m, 2] every ``spacing`` metres incl. both ends, arc length [m])."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    poly = poly[keep]
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
    m = max(2, int(math.ceil(cum[-1] / spacing)) + 1)
    s = np.linspace(0.0, cum[-1], m)
    pts = np.stack([np.interp(s, cum, poly[:, 0]), np.interp(s, cum, poly[:, 1])], -1)
    return pts, s


def _bezier(p0, d0, p1, d1, num: int = 20) -> np.ndarray:
    """Cubic Bezier ``[num, 2]`` leaving ``p0`` along ``d0`` and reaching ``p1`` along ``d1``."""
    k = 0.4 * float(np.linalg.norm(p1 - p0))
    c0, c1 = p0 + d0 * k, p1 - d1 * k
    t = np.linspace(0.0, 1.0, num)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t**2 * c1 + t**3 * p1


def _offset(centre: np.ndarray, dist: float) -> np.ndarray:
    """Polyline ``[n, 2]`` shifted ``dist`` metres to its left."""
    tan = np.gradient(centre, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    return centre + _rot90(tan) * dist


def classify_turn(from_angle: float, to_angle: float) -> str:
    """Maneuver from the arm at ``from_angle`` into the arm at ``to_angle`` (radians)."""
    turn = float(wrap_angle(np.float64(to_angle - from_angle - math.pi)))
    if abs(turn) < math.pi / 4:
        return "straight"
    return "left" if turn > 0 else "right"


def lane_maneuvers(available: list[str], lane: int, num_lanes: int) -> list[str]:
    """Maneuvers allowed from inbound ``lane`` (0 = next to the centre line)."""
    if num_lanes == 1:
        return list(available)
    allowed = {"left", "straight"} if lane == 0 else {"right", "straight"}
    return [m for m in available if m in allowed]


def build_intersection(rng: np.random.Generator, next_id) -> RoadMap:
    """A random 3- or 4-way intersection in its local frame. ``next_id()`` yields map ids."""
    w = LANE_WIDTH_M
    num_lanes = int(rng.integers(1, 3))
    angles = np.deg2rad(np.array([0.0, 90.0, 180.0, 270.0]) + rng.uniform(-8, 8, 4))
    if rng.random() < 0.4:
        angles = np.delete(angles, int(rng.integers(4)))
    n_arms = len(angles)
    box = num_lanes * w + 2.0  # half size of the intersection box
    r_stop = box + CROSSWALK_WIDTH_M + 1.5
    r_cw = (box + 0.5, box + 0.5 + CROSSWALK_WIDTH_M)
    r_far = r_stop + ARM_LENGTH_M
    breaks = [r_stop, r_stop + NEAR_SEGMENT_M, (r_stop + NEAR_SEGMENT_M + r_far) / 2, r_far]
    u = np.stack([np.cos(angles), np.sin(angles)], -1)  # [n_arms, 2] outward
    n = _rot90(u)
    lanes: dict[int, Lane] = {}
    inbound: dict[tuple[int, int], list[int]] = {}  # (arm, lane) -> segment ids, far to near
    outbound: dict[tuple[int, int], list[int]] = {}  # (arm, lane) -> segment ids, near to far
    for a in range(n_arms):
        centre_far = CENTRE_MARKS[int(rng.integers(len(CENTRE_MARKS)))]
        curb = "SOLID_WHITE" if rng.random() < 0.7 else "NONE"
        for side, store in ((1.0, inbound), (-1.0, outbound)):
            for i in range(num_lanes):
                ids = []
                for k in range(3):  # k = 0 near the stop line
                    # travel direction: inbound towards the centre (-u), outbound away (+u)
                    ra, rb = (breaks[k + 1], breaks[k]) if side > 0 else (breaks[k], breaks[k + 1])
                    off = side * n[a]
                    cl = np.linspace(*_arm_line(u[a], off, ra, rb, (i + 0.5) * w), 6)
                    inner = "DOUBLE_SOLID_YELLOW" if k == 0 else centre_far
                    between = "SOLID_WHITE" if k == 0 else "DASHED_WHITE"
                    lanes_id = next_id()
                    lanes[lanes_id] = Lane(
                        id=lanes_id, centerline=cl, left=_arm_line(u[a], off, ra, rb, i * w),
                        right=_arm_line(u[a], off, ra, rb, (i + 1) * w),
                        left_mark=inner if i == 0 else between,
                        right_mark=curb if i == num_lanes - 1 else between,
                        is_intersection=False,
                    )
                    ids.append(lanes_id)
                store[(a, i)] = ids[::-1] if side > 0 else ids
    # chains along each arm and neighbours (same direction, and across the centre line)
    for (a, i), ids in list(inbound.items()) + list(outbound.items()):
        for p, q in zip(ids[:-1], ids[1:]):
            lanes[p].successors.append(q)
            lanes[q].predecessors.append(p)
    for a in range(n_arms):
        for i in range(num_lanes):
            for k in range(3):
                lin = lanes[inbound[(a, i)][2 - k]]
                lout = lanes[outbound[(a, i)][k]]
                if i > 0:
                    lin.left_neighbor = inbound[(a, i - 1)][2 - k]
                    lout.left_neighbor = outbound[(a, i - 1)][k]
                else:
                    lin.left_neighbor, lout.left_neighbor = lout.id, lin.id
                if i < num_lanes - 1:
                    lin.right_neighbor = inbound[(a, i + 1)][2 - k]
                    lout.right_neighbor = outbound[(a, i + 1)][k]
    # connectors and routes
    routes: list[Route] = []
    route_probs: dict[int, dict[str, float]] = {}
    for a in range(n_arms):
        targets = {}
        for b in range(n_arms):
            if b != a:
                targets.setdefault(classify_turn(angles[a], angles[b]), b)
        avail = [m for m in MANEUVERS if m in targets]
        p = rng.dirichlet(np.full(len(avail), 1.5))
        p = 0.9 * p + 0.1 / len(avail)  # every maneuver happens now and then
        route_probs[a] = {m: float(x) for m, x in zip(avail, p)}
        for i in range(num_lanes):
            for m in lane_maneuvers(avail, i, num_lanes):
                b = targets[m]
                j = {"straight": i, "left": 0, "right": num_lanes - 1}[m]
                j = min(j, num_lanes - 1)
                src, dst = lanes[inbound[(a, i)][-1]], lanes[outbound[(b, j)][0]]
                cl = _bezier(src.centerline[-1], -u[a], dst.centerline[0], u[b])
                cid = next_id()
                lanes[cid] = Lane(
                    id=cid, centerline=cl, left=_offset(cl, w / 2), right=_offset(cl, -w / 2),
                    left_mark="NONE", right_mark="NONE", is_intersection=True,
                    predecessors=[src.id], successors=[dst.id],
                )
                src.successors.append(cid)
                dst.predecessors.append(cid)
                chain = inbound[(a, i)] + [cid] + outbound[(b, j)]
                poly = np.concatenate([lanes[x].centerline for x in chain])
                pts, s = resample(poly, PATH_SPACING_M)
                branch = float(np.sum([_length(lanes[x].centerline) for x in inbound[(a, i)]]))
                routes.append(Route(m, a, i, chain, cid, pts, s, branch, branch + _length(cl)))
    conflicts = _connector_conflicts(lanes, routes)
    # crosswalks, pedestrian walks, drivable areas, parking slots
    crosswalks, walks, drivable, parking = {}, [], {}, []
    hw = num_lanes * w + 3.0
    for a in range(n_arms):
        e1 = np.stack([u[a] * r_cw[0] - n[a] * hw, u[a] * r_cw[0] + n[a] * hw])
        e2 = np.stack([u[a] * r_cw[1] - n[a] * hw, u[a] * r_cw[1] + n[a] * hw])
        crosswalks[next_id()] = (e1, e2)
        rc, side = (r_cw[0] + r_cw[1]) / 2, hw + 0.5
        walk = np.stack([
            u[a] * (rc + SIDEWALK_WALK_M) - n[a] * side, u[a] * rc - n[a] * side,
            u[a] * rc + n[a] * side, u[a] * (rc + SIDEWALK_WALK_M) + n[a] * side,
        ])
        walks += [walk, walk[::-1].copy()]
        dw = num_lanes * w + 2.5
        drivable[next_id()] = np.stack(
            [-n[a] * dw, u[a] * (r_far + 1) - n[a] * dw, u[a] * (r_far + 1) + n[a] * dw, n[a] * dw]
        )
        for side_sign in (1.0, -1.0):
            for r in np.arange(r_stop + 20.0, r_far - 5.0, 7.0):
                heading = math.atan2(-side_sign * u[a][1], -side_sign * u[a][0])
                parking.append((u[a] * r + side_sign * n[a] * (num_lanes * w + 1.2), heading))
    ring = np.linspace(0, 2 * math.pi, 16, endpoint=False)
    drivable[next_id()] = (box + 2.0) * np.stack([np.cos(ring), np.sin(ring)], -1)
    return RoadMap(lanes, crosswalks, drivable, routes, walks, parking, conflicts, route_probs,
                   num_lanes, float(rng.uniform(5.0, 300.0)))


def _arm_line(u: np.ndarray, off: np.ndarray, ra: float, rb: float, o: float) -> np.ndarray:
    """``[2, 2]`` segment from radius ``ra`` to ``rb`` along ``u``, shifted ``o`` along ``off``."""
    return np.stack([u * ra + off * o, u * rb + off * o])


def _length(poly: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum())


def _connector_conflicts(lanes: dict[int, Lane], routes: list[Route]) -> set[tuple[int, int]]:
    """Pairs of connectors from different inbound lanes that pass within 2.2 m of each other."""
    conns = [(r.connector, r.lane_ids[len(r.lane_ids) // 2 - 1]) for r in routes]
    dense = {c: resample(lanes[c].centerline, 0.5)[0] for c, _ in conns}
    out: set[tuple[int, int]] = set()
    for c1, src1 in conns:
        for c2, src2 in conns:
            if c1 < c2 and src1 != src2:
                d = np.linalg.norm(dense[c1][:, None] - dense[c2][None], axis=-1).min()
                if d < 2.2:
                    out |= {(c1, c2), (c2, c1)}
    return out


def place(road: RoadMap, origin: np.ndarray, theta: float) -> RoadMap:
    """Move every geometry of ``road`` from the local frame to the city pose (origin, theta)."""
    g = lambda xy: to_global(np.asarray(xy, np.float64), origin, np.float64(theta))  # noqa: E731
    for lane in road.lanes.values():
        lane.centerline, lane.left, lane.right = g(lane.centerline), g(lane.left), g(lane.right)
    for r in road.routes:
        r.points = g(r.points)
    road.crosswalks = {k: (g(e1), g(e2)) for k, (e1, e2) in road.crosswalks.items()}
    road.drivable = {k: g(p) for k, p in road.drivable.items()}
    road.walks = [g(p) for p in road.walks]
    road.parking = [(g(p), float(wrap_angle(np.float64(h + theta)))) for p, h in road.parking]
    return road
