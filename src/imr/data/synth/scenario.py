"""One synthetic scenario: a placed intersection, its traffic, AV2 categories, route alternatives.

Alternatives (the sidecar): for the focal and every scored agent that has not yet entered the
intersection at the last observed step (49), each route its inbound lane allows is
re-simulated from its state at step 49 with every other actor *replayed* as recorded (they do
not react); its probability is P(route | inbound lane) from the approach's route
probabilities. Agents already past their branch point, and pedestrians, get one alternative
(their actual future) with probability 1.
"""

from __future__ import annotations

import hashlib
import math
import uuid
from dataclasses import dataclass

import numpy as np

from imr.constants import AV2_NUM_HISTORY, AV2_NUM_STEPS, AV_TRACK_ID, TrackCategory
from imr.data.synth.roads import PATH_SPACING_M, RoadMap, Route, build_intersection, place
from imr.data.synth.traffic import Actor, Record, make_path, simulate, with_ghosts

CITIES = ("austin", "boston", "dearborn", "miami", "palo-alto", "pittsburgh", "washington-dc")
POS_NOISE_M, HEADING_NOISE_RAD, VEL_NOISE_MPS = 0.02, 0.005, 0.03
MAX_SCORED = 5
# (AV2 object type, share of non-focal road users, desired speed range, length range)
ROAD_USERS = (("bus", 0.05, (7.0, 10.0), (10.0, 12.0)), ("cyclist", 0.06, (4.0, 6.5), (1.7, 1.9)),
              ("motorcyclist", 0.03, (8.0, 13.0), (2.0, 2.3)))
STATIC_TYPES = ("static", "background", "construction", "riderless_bicycle", "unknown")
FOCAL_LATEST_BRANCH = 100  # the focal enters the intersection by this step (futures diverge)
ALTERNATIVES_METHOD = (
    "each route allowed from the agent's inbound lane re-simulated from step 49 with all other "
    "actors replayed as recorded; probability = P(route | inbound lane)"
)


@dataclass
class SynthScenario:
    scenario_id: str
    city: str
    columns: dict[str, np.ndarray]  # the 16 AV2 parquet columns, one row per (track, step)
    road: RoadMap
    alternatives: dict[str, dict]  # track id -> routes, probabilities, taken, futures, branch_step


def scenario_id(seed: int, index: int) -> str:
    """Deterministic UUID-like id of scenario ``index`` of dataset ``seed``."""
    digest = hashlib.sha256(f"imr-synth:{seed}:{index}".encode()).digest()
    return str(uuid.UUID(bytes=digest[:16], version=4))


def lane_posterior(road: RoadMap, approach: int, lane: int) -> dict[str, float]:
    """P(maneuver | inbound lane): approach probabilities over lanes allowing each maneuver."""
    by_lane = [r for r in road.routes if r.approach == approach]
    count = {m: sum(r.maneuver == m for r in by_lane) for m in road.route_probs[approach]}
    w = {r.maneuver: road.route_probs[approach][r.maneuver] / count[r.maneuver]
         for r in by_lane if r.lane == lane}
    z = sum(w.values())
    return {m: x / z for m, x in w.items()}


def _vehicle(route: Route, s0: float, v_des: float, v0: float, t_spawn: int, size: float,
             object_type: str = "vehicle") -> Actor:
    if route.profile is None:
        route.profile = make_path(route.points, PATH_SPACING_M, math.inf, curves=True)
    pts, head, v_curve, length = route.profile
    v_allow = np.minimum(v_curve, v_des)
    return Actor("vehicle", pts, head, v_allow, length, s0, v0, v_des, t_spawn, size, route,
                 object_type=object_type)


def _reroute(a: Actor, route: Route) -> Actor:
    return _vehicle(route, a.s0, a.v_des, a.v0, a.t_spawn, a.size, a.object_type)


def _road_user(rng: np.random.Generator) -> tuple[str, float, float]:
    """(AV2 object type, desired speed m/s, length m) of a random road user other than the focal."""
    u = rng.random()
    for name, share, v_range, size_range in ROAD_USERS:
        if u < share:
            return name, float(rng.uniform(*v_range)), float(rng.uniform(*size_range))
        u -= share
    return "vehicle", float(rng.uniform(7.0, 13.0)), float(rng.uniform(4.0, 5.5))


def generate_scenario(seed: int, index: int) -> SynthScenario:
    """Scenario ``index`` of the dataset with ``seed``; same arguments, same scenario."""
    rng = np.random.default_rng([seed, index])
    sid = scenario_id(seed, index)
    for _ in range(30):
        out = _attempt(rng, sid)
        if out is not None:
            return out
    raise RuntimeError(f"synth: scenario {index} (seed {seed}) found no valid focal agent in 30 tries")


def _attempt(rng: np.random.Generator, sid: str) -> SynthScenario | None:
    counter = iter(range(int(rng.integers(10_000_000, 400_000_000)), 10**10))
    road = build_intersection(rng, lambda: next(counter))
    road = place(road, rng.uniform(500.0, 9000.0, 2), float(rng.uniform(-math.pi, math.pi)))
    conns = sorted({r.connector for r in road.routes})
    conn_index = {c: k for k, c in enumerate(conns)}
    conflict = np.zeros((len(conns), len(conns)), bool)
    for c1, c2 in road.conflicts:
        conflict[conn_index[c1], conn_index[c2]] = True
    lanes = sorted({(r.approach, r.lane) for r in road.routes})
    by_lane = {k: [r for r in road.routes if (r.approach, r.lane) == k] for k in lanes}

    def pick(key) -> Route:
        post = lane_posterior(road, *key)
        names = sorted(post)
        m = names[int(rng.choice(len(names), p=[post[n] for n in names]))]
        return next(r for r in by_lane[key] if r.maneuver == m)

    actors: list[Actor] = []

    def free(route: Route, s0: float, gap: float = 9.0) -> bool:
        idx = min(int(s0 / PATH_SPACING_M), len(route.points) - 1)
        q = route.points[idx]
        return all(np.hypot(*(a.pose(a.s0)[0] - q)) >= gap for a in actors if a.t_spawn == 0)

    # focal: a lane with >= 2 routes, reaching its stop line a few seconds after the history
    multi = [k for k in lanes if len(by_lane[k]) >= 2]
    key = multi[int(rng.integers(len(multi)))]
    route = pick(key)
    v_des = float(rng.uniform(8.0, 13.0))
    v0 = v_des * float(rng.uniform(0.9, 1.0))
    s0 = max(0.0, route.branch_s - float(rng.uniform(15.0, 35.0)) - v0 * (AV2_NUM_HISTORY - 1) / 10)
    actors.append(_vehicle(route, s0, v_des, v0, 0, float(rng.uniform(4.2, 5.0))))
    # ego (AV): enters from another lane near the start of its arm
    others = [k for k in lanes if k != key]
    route = pick(others[int(rng.integers(len(others)))])
    s0 = float(rng.uniform(0.0, 40.0))
    if free(route, s0):
        v_des = float(rng.uniform(8.0, 12.0))
        actors.append(_vehicle(route, s0, v_des, v_des * 0.9, 0, 4.8))
    else:
        return None
    # other vehicles already on the road, then vehicles entering later
    for k in lanes:
        for _ in range(int(rng.poisson(1.6))):
            route = pick(k)
            s0 = float(rng.uniform(0.0, route.s[-1] - 10.0))
            if free(route, s0):
                kind, v_des, size = _road_user(rng)
                v0 = v_des * float(rng.uniform(0.5, 1.0))
                actors.append(_vehicle(route, s0, v_des, v0, 0, size, kind))
    for k in lanes:
        for _ in range(int(rng.poisson(0.8))):
            kind, v_des, size = _road_user(rng)
            actors.append(_vehicle(pick(k), 0.0, v_des, v_des * 0.8, int(rng.integers(1, 100)), size, kind))
    # pedestrians on the crosswalks, parked vehicles at the kerb
    for walk in road.walks:
        for _ in range(int(rng.poisson(0.45))):
            v_des = float(rng.uniform(1.0, 1.6))
            pts, head, v_allow, length = make_path(walk, 0.5, v_des, curves=False)
            t = int(rng.integers(-200, 100))
            s0 = max(0.0, -t * v_des / 10)
            if s0 < length - 1.0:
                actors.append(Actor("pedestrian", pts, head, v_allow, length, s0, v_des, v_des,
                                    max(t, 0), 0.6, spacing=0.5, object_type="pedestrian"))
    slots = rng.permutation(len(road.parking))[: int(rng.integers(0, 4))]
    for k in slots:
        p, h = road.parking[int(k)]
        line = np.stack([p, p + np.array([math.cos(h), math.sin(h)])])
        pts, head, v_allow, _ = make_path(line, 0.5, 0.0, curves=False)
        actors.append(Actor("parked", pts, head, v_allow, 1e9, 0.0, 0.0, 0.0, 0, 4.6, spacing=0.5))
    for _ in range(int(rng.integers(0, 3))):  # clutter beyond the sidewalk, seen for a while
        walk = road.walks[int(rng.integers(len(road.walks)))]
        out = walk[0] + (walk[0] - walk[1]) / np.linalg.norm(walk[0] - walk[1]) * 3.0
        line = np.stack([out, out + (walk[1] - walk[0]) / np.linalg.norm(walk[1] - walk[0])])
        pts, head, v_allow, _ = make_path(line, 0.5, 0.0, curves=False)
        t_on = int(rng.integers(0, 90))
        actors.append(Actor("static", pts, head, v_allow, 1e9, 0.0, 0.0, 0.0, t_on, 1.0, spacing=0.5,
                            object_type=STATIC_TYPES[int(rng.integers(len(STATIC_TYPES)))],
                            t_end=t_on + int(rng.integers(10, 60))))
    rec = simulate(actors, conflict, conn_index, AV2_NUM_STEPS)
    focal = actors[0]
    h = AV2_NUM_HISTORY - 1
    if not rec.present[:, :2].all() or rec.s[h, 0] >= focal.route.branch_s:
        return None
    if rec.s[h, 0] - rec.s[0, 0] < 10.0 or rec.s[FOCAL_LATEST_BRANCH, 0] < focal.route.branch_s:
        return None  # the focal must move in the history and enter the intersection in time
    return _finish(rng, sid, road, actors, rec, conflict, conn_index, by_lane)


def _finish(rng, sid, road, actors, rec: Record, conflict, conn_index, by_lane) -> SynthScenario:
    m, h = len(actors), AV2_NUM_HISTORY - 1
    full = rec.present.all(axis=0)
    category = np.where(full, int(TrackCategory.UNSCORED_TRACK), int(TrackCategory.TRACK_FRAGMENT))
    category[0] = int(TrackCategory.FOCAL_TRACK)
    dist = np.hypot(*(rec.pos[h] - rec.pos[h, 0]).T)
    moved = rec.v.max(axis=0) > 1.0
    cand = [i for i in rng.permutation(m) if i >= 2 and full[i] and moved[i] and dist[i] < 60.0]
    category[cand[:MAX_SCORED]] = int(TrackCategory.SCORED_TRACK)
    base = int(rng.integers(10_000, 200_000))
    ids = [str(base + int(k)) for k in rng.permutation(m)]
    ids[1] = AV_TRACK_ID
    alternatives = _alternatives(actors, [0] + [int(c) for c in cand[:MAX_SCORED]], ids, rec,
                                 conflict, conn_index, by_lane, road)
    # rows: every present (track, step), sorted by track id then step, with measurement noise
    rows_t, rows_a = np.nonzero(rec.present.T)[1], np.nonzero(rec.present.T)[0]
    order = np.lexsort((rows_t, np.array(ids)[rows_a]))
    rows_a, rows_t = rows_a[order], rows_t[order]
    n = len(rows_a)
    heading = rec.heading[rows_t, rows_a]
    speed = rec.v[rows_t, rows_a]
    kinds = np.array([a.object_type for a in actors])
    start = float(rng.integers(315_966_000, 316_000_000)) * 1e9
    city = CITIES[int(rng.integers(len(CITIES)))]
    columns = {
        "observed": rows_t < AV2_NUM_HISTORY,
        "track_id": np.array(ids, dtype=object)[rows_a],
        "object_type": kinds[rows_a].astype(object),
        "object_category": category[rows_a].astype(np.int64),
        "timestep": rows_t.astype(np.int64),
        "position_x": rec.pos[rows_t, rows_a, 0] + rng.normal(0, POS_NOISE_M, n),
        "position_y": rec.pos[rows_t, rows_a, 1] + rng.normal(0, POS_NOISE_M, n),
        "heading": heading + rng.normal(0, HEADING_NOISE_RAD, n),
        "velocity_x": speed * np.cos(heading) + rng.normal(0, VEL_NOISE_MPS, n),
        "velocity_y": speed * np.sin(heading) + rng.normal(0, VEL_NOISE_MPS, n),
        "scenario_id": np.full(n, sid, dtype=object),
        "start_timestamp": np.full(n, start),
        "end_timestamp": np.full(n, start + (AV2_NUM_STEPS - 1) * 1e8),
        "num_timestamps": np.full(n, AV2_NUM_STEPS, np.int64),
        "focal_track_id": np.full(n, ids[0], dtype=object),
        "city": np.full(n, city, dtype=object),
    }
    return SynthScenario(sid, city, columns, road, alternatives)


def _alternatives(actors, agents, ids, rec: Record, conflict, conn_index, by_lane, road) -> dict:
    """{track id: routes, probabilities, taken, futures [R, 60, 2], branch_step} of ``agents``.

    All alternatives are re-simulated together as ghosts: each sees the replayed actors only.
    """
    h, m = AV2_NUM_HISTORY - 1, len(actors)
    ghosts, origins, plan = [], [], {}
    for i in agents:
        r = actors[i].route
        if r is None or rec.s[h, i] >= r.branch_s:
            continue
        plan[i] = sorted(by_lane[(r.approach, r.lane)], key=lambda x: x.maneuver)
        for alt in plan[i]:
            ghosts.append(_reroute(actors[i], alt))
            origins.append(i)
    if ghosts:
        gmap = {m + k: o for k, o in enumerate(origins)}
        sim = simulate(actors + ghosts, conflict, conn_index, AV2_NUM_STEPS, t0=h,
                       replay=with_ghosts(rec, origins), active=list(gmap), ghosts=gmap)
    out, col = {}, m
    for i in agents:
        r = actors[i].route
        branch = -1
        if r is not None and (rec.s[:, i] >= r.branch_s).any():
            branch = int(np.argmax(rec.s[:, i] >= r.branch_s))
        if i not in plan:
            out[ids[i]] = {"routes": [r.maneuver if r else "walk"], "probabilities": [1.0], "taken": 0,
                           "futures": [rec.pos[AV2_NUM_HISTORY:, i].tolist()], "branch_step": branch}
            continue
        post = lane_posterior(road, r.approach, r.lane)
        alts = plan[i]
        futures = [sim.pos[AV2_NUM_HISTORY:, col + k].tolist() for k in range(len(alts))]
        col += len(alts)
        out[ids[i]] = {"routes": [x.maneuver for x in alts],
                       "probabilities": [post[x.maneuver] for x in alts],
                       "taken": [x.maneuver for x in alts].index(r.maneuver), "futures": futures,
                       "branch_step": branch}
    return out
