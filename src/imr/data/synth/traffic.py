"""Rule-based traffic along fixed paths: IDM car-following, yielding at the stop line, walkers.

Every actor moves along its own path by arc length ``s``. One step computes, for all moving
vehicles at once, the obstacles on their path ahead (leaders, crossing actors, a blocked stop
line) and the IDM acceleration; pedestrians walk and wait while a vehicle is in their way.
`simulate` can also *replay*: actors outside ``active`` follow recorded states, which is how
the alternative futures of one agent are re-simulated with everybody else fixed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from imr.constants import AV2_FREQ_HZ
from imr.data.synth.roads import PATH_SPACING_M, Route, resample
from imr.geometry import wrap_angle

DT = 1.0 / AV2_FREQ_HZ
LOOKAHEAD_M = 50  # window of the path searched for obstacles (in PATH_SPACING_M steps)
EXTEND_M = 80.0  # paths are extrapolated this far past their end (windows never run out)
LAT_ACCEL = 2.5  # m/s^2 allowed in curves
CURVE_DECEL = 3.0  # m/s^2 used to slow down ahead of a curve
IDM_A, IDM_B, IDM_T, IDM_S0 = 1.5, 2.0, 1.4, 2.0
MAX_DECEL = 6.0
YIELD_ZONE_M = 25.0  # vehicles this close to their stop line obey the entrance rule
PRIORITY_ZONE_M = 20.0  # approaching vehicles this close compete by arrival time


@dataclass
class Actor:
    """One track. ``kind``: 'vehicle' (follows a route), 'parked', 'static' or 'pedestrian'."""

    kind: str
    points: np.ndarray  # [n, 2] path every PATH_SPACING_M (vehicles) or 0.5 m, extrapolated
    heading: np.ndarray  # [n] tangent angle at each point (unwrapped)
    v_allow: np.ndarray  # [n] speed limit from curves ahead and the desired speed
    length: float  # path length before the extrapolation; the actor leaves there
    s0: float
    v0: float
    v_des: float
    t_spawn: int
    size: float  # vehicle length (m)
    route: Route | None = None
    spacing: float = PATH_SPACING_M
    object_type: str = "vehicle"  # the AV2 ``object_type`` string
    t_end: int = 10**6  # the track disappears at this step (static clutter)

    def pose(self, s: float) -> tuple[np.ndarray, float]:
        """Position [2] and heading at arc length ``s``."""
        k = min(max(s / self.spacing, 0.0), len(self.points) - 1.0)
        k0 = min(int(k), len(self.points) - 2)
        f = k - k0
        p = self.points[k0] * (1.0 - f) + self.points[k0 + 1] * f
        h = self.heading[k0] * (1.0 - f) + self.heading[k0 + 1] * f
        return p, (h + math.pi) % (2 * math.pi) - math.pi


def make_path(poly: np.ndarray, spacing: float, v_des: float, curves: bool):
    """(points, heading, v_allow, length) for a path through ``poly [n, 2]``."""
    d = poly[-1] - poly[-2]
    ext = poly[-1] + d / np.linalg.norm(d) * EXTEND_M
    length = float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum())
    pts, s = resample(np.concatenate([poly, ext[None]]), spacing)
    pts, s = pts[:-1], s[:-1]  # every point now sits exactly at k * spacing
    tan = np.gradient(pts, axis=0)
    heading = np.unwrap(np.arctan2(tan[:, 1], tan[:, 0]))
    v_allow = np.full(len(pts), v_des)
    if curves:  # v_allow[k] = min over points j ahead of sqrt(v_curve[j]^2 + 2 b (s_j - s_k))
        kappa = np.abs(np.gradient(heading)) / spacing
        kappa = np.convolve(np.pad(kappa, 2, mode="edge"), np.ones(5) / 5, mode="valid")
        v_curve = np.minimum(np.sqrt(LAT_ACCEL / np.maximum(kappa, 1e-6)), v_des)
        out, nxt = [0.0] * len(pts), math.inf  # backward pass, same as the min over j
        for k in range(len(pts) - 1, -1, -1):
            nxt = min(float(v_curve[k]), math.sqrt(nxt * nxt + 2 * CURVE_DECEL * spacing))
            out[k] = nxt
        v_allow = np.array(out)
    return pts, heading, v_allow, length


@dataclass
class Record:
    """What one run produced, ``[T, M]`` over steps and actors (every actor, every step)."""

    s: np.ndarray
    v: np.ndarray
    pos: np.ndarray  # [T, M, 2]
    heading: np.ndarray
    present: np.ndarray
    d_stop: np.ndarray  # distance to the stop line (nan: past it or no route)
    on_conn: np.ndarray  # inside the intersection
    conn: np.ndarray  # connector index in the conflict matrix (-1: none)
    zone_t: np.ndarray  # step at which the actor entered the priority zone (inf: not in it)


class _Static:
    """Per-run constant arrays of the actors (padded paths, sizes, kinds, routes)."""

    def __init__(self, acts: list[Actor], conn_index: dict[int, int]):
        n = max(len(a.points) for a in acts)
        self.points = np.zeros((len(acts), n, 2))  # [M, L, 2] paths, padded with their last point
        self.v_allow = np.zeros((len(acts), n))  # [M, L]
        self.heading = np.zeros((len(acts), n))  # [M, L]
        for k, a in enumerate(acts):
            self.points[k, : len(a.points)], self.points[k, len(a.points):] = a.points, a.points[-1]
            self.heading[k, : len(a.heading)], self.heading[k, len(a.heading):] = a.heading, a.heading[-1]
            self.v_allow[k, : len(a.v_allow)], self.v_allow[k, len(a.v_allow):] = a.v_allow, a.v_allow[-1]
        self.num_points = np.array([len(a.points) for a in acts])
        self.spacing = np.array([a.spacing for a in acts])
        self.size = np.array([a.size for a in acts])
        self.is_ped = np.array([a.kind == "pedestrian" for a in acts])
        self.mobile = np.array([a.kind in ("vehicle", "pedestrian") for a in acts])
        self.branch_s = np.array([a.route.branch_s if a.route else np.inf for a in acts])
        self.exit_s = np.array([a.route.exit_s if a.route else np.inf for a in acts])
        self.conn = np.array([conn_index[a.route.connector] if a.route else -1 for a in acts])


def simulate(actors: list[Actor], conflict: np.ndarray, conn_index: dict[int, int], steps: int,
             t0: int = 0, replay: Record | None = None, active: list[int] | None = None,
             ghosts: dict[int, int] | None = None) -> Record:
    """Run steps ``t0..steps-1``. With ``replay``, only ``active`` actors move (the rest are
    read from it). ``ghosts`` maps actor -> the actor it stands in for: a ghost sees everybody
    but its original and the other ghosts, and nobody sees it (one re-simulated alternative)."""
    m = len(actors)
    acts = list(actors)
    st = _Static(acts, conn_index)
    st.origin = np.arange(m)
    st.ghost = np.zeros(m, bool)
    for g, o in (ghosts or {}).items():
        st.origin[g], st.ghost[g] = o, True
    active = np.arange(m) if active is None else np.asarray(active)
    rec = Record(
        s=np.zeros((steps, m)), v=np.zeros((steps, m)), pos=np.zeros((steps, m, 2)),
        heading=np.zeros((steps, m)), present=np.zeros((steps, m), bool),
        d_stop=np.full((steps, m), np.nan), on_conn=np.zeros((steps, m), bool),
        conn=np.full((steps, m), -1, np.int64), zone_t=np.full((steps, m), np.inf),
    )
    if replay is not None:
        for name in ("s", "v", "pos", "heading", "present", "d_stop", "on_conn", "conn", "zone_t"):
            getattr(rec, name)[:] = getattr(replay, name)
        s, v = replay.s[t0].copy(), replay.v[t0].copy()
        spawned = replay.present[t0].copy() | (replay.s[t0] > 0)
    else:
        s = np.array([a.s0 for a in acts])
        v = np.array([a.v0 for a in acts])
        spawned = np.zeros(m, bool)
    t_spawn = np.array([a.t_spawn for a in acts])
    length = np.array([a.length for a in acts])
    t_end = np.array([a.t_end for a in acts])
    moving = active[[acts[i].kind == "vehicle" for i in active]]
    peds = active[[acts[i].kind == "pedestrian" for i in active]]
    has_route = active[st.conn[active] >= 0]
    for t in range(t0, steps):
        for i in active[~spawned[active] & (t >= t_spawn[active])]:
            # late entries wait while their entry point is occupied
            near = False
            others = rec.present[t - 1] & st.mobile & ~st.ghost if t > 0 else None
            if t_spawn[i] > 0 and t > 0 and acts[i].kind != "static" and others.any():
                p0, _ = acts[i].pose(acts[i].s0)
                d = rec.pos[t - 1, others] - p0
                near = bool((d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]).min() < 64.0)
            spawned[i] = not near
        rec.present[t, active] = spawned[active] & (s[active] <= length[active]) & (t < t_end[active])
        rec.s[t, active], rec.v[t, active] = s[active], v[active]
        rec.pos[t, active], rec.heading[t, active] = _poses(st, active, s[active])
        r = has_route
        rec.d_stop[t, r] = np.where(s[r] < st.branch_s[r], st.branch_s[r] - s[r], np.nan)
        rec.on_conn[t, r] = (st.branch_s[r] <= s[r]) & (s[r] < st.exit_s[r])
        rec.conn[t, r] = st.conn[r]
        prev = rec.zone_t[t - 1, r] if t > 0 else np.full(len(r), np.inf)
        rec.zone_t[t, r] = np.where(rec.d_stop[t, r] < PRIORITY_ZONE_M, np.minimum(prev, t), np.inf)
        if t == steps - 1:
            break
        go = moving[rec.present[t, moving]]
        if len(go):
            acc = _vehicle_accel(st, go, t, rec, conflict)
            v_new = np.maximum(0.0, v[go] + acc * DT)
            s[go] += 0.5 * (v[go] + v_new) * DT
            v[go] = v_new
        walk = peds[rec.present[t, peds]]
        if len(walk):
            target = np.where(_peds_blocked(st, walk, t, rec), 0.0, [acts[i].v_des for i in walk])
            v_new = v[walk] + np.clip((target - v[walk]) / DT, -3.0, 1.5) * DT
            s[walk] += 0.5 * (v[walk] + v_new) * DT
            v[walk] = v_new
    return rec


def _poses(st: _Static, idx: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``[K, 2]`` and headings ``[K]`` of actors ``idx`` at arc lengths ``s [K]``."""
    k = np.clip(s / st.spacing[idx], 0.0, st.num_points[idx] - 1.0)
    k0 = np.minimum(k.astype(np.int64), st.num_points[idx] - 2)
    f = k - k0
    p = st.points[idx, k0] * (1 - f)[:, None] + st.points[idx, k0 + 1] * f[:, None]
    h = st.heading[idx, k0] * (1 - f) + st.heading[idx, k0 + 1] * f
    return p, (h + math.pi) % (2 * math.pi) - math.pi


def _peds_blocked(st: _Static, walk: np.ndarray, t: int, rec: Record) -> np.ndarray:
    """``[P]`` bool: a vehicle within 2 m of the point 1.2 m ahead of each walker."""
    veh = ~st.is_ped & rec.present[t] & ~st.ghost
    if not veh.any():
        return np.zeros(len(walk), bool)
    h = rec.heading[t, walk]
    ahead = rec.pos[t, walk] + 1.2 * np.stack([np.cos(h), np.sin(h)], -1)  # [P, 2]
    d = rec.pos[t, veh][None] - ahead[:, None]  # [P, V, 2]
    return (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]).min(axis=1) < 4.0


def _vehicle_accel(st: _Static, ii: np.ndarray, t: int, rec: Record, conflict: np.ndarray) -> np.ndarray:
    """IDM accelerations ``[I]`` of the present vehicles ``ii`` at step ``t``.

    Obstacles are all present actors ``J``, read from the record at step ``t``.
    """
    jj = np.nonzero(rec.present[t] & ~st.ghost)[0]  # [J]
    pos, head, speed = rec.pos[t, jj], rec.heading[t, jj], rec.v[t, jj]  # [J, 2], [J], [J]
    size, is_ped = st.size[jj], st.is_ped[jj]
    s_i, v_i = rec.s[t, ii], rec.v[t, ii]  # [I]
    k0 = np.minimum(np.floor(s_i / PATH_SPACING_M).astype(np.int64), st.num_points[ii] - LOOKAHEAD_M - 1)
    # every second point of the path ahead: 2 m chords are exact enough for these curves
    win = st.points[ii[:, None], k0[:, None] + np.arange(0, LOOKAHEAD_M + 1, 2)]  # [I, W+1, 2]
    a_pts, ab = win[:, :-1], win[:, 1:] - win[:, :-1]  # [I, W, 2]
    # only pairs (i, j) with j near the window are projected onto i's path
    mid = win[:, LOOKAHEAD_M // 4][:, None, :]  # [I, 1, 2] middle of the window
    near = np.abs(pos[None, :, :] - mid).max(-1) < LOOKAHEAD_M / 2 + 3  # [I, J]
    pi, pj = np.nonzero(near)  # [P]
    rel = pos[pj][:, None, :] - a_pts[pi]  # [P, W, 2]
    abp = ab[pi]  # [P, W, 2]
    ab2 = abp[..., 0] * abp[..., 0] + abp[..., 1] * abp[..., 1]  # [P, W]
    tt = np.clip((rel[..., 0] * abp[..., 0] + rel[..., 1] * abp[..., 1]) / ab2, 0.0, 1.0)
    dx = rel[..., 0] - tt * abp[..., 0]
    dy = rel[..., 1] - tt * abp[..., 1]
    d2 = dx * dx + dy * dy  # [P, W]
    kb = d2.argmin(axis=1)  # [P]
    rows = np.arange(len(pi))
    lat = np.full(near.shape, np.inf)  # [I, J]
    lat[pi, pj] = np.sqrt(d2[rows, kb])
    ahead = np.full(near.shape, -np.inf)
    ahead[pi, pj] = (k0[pi] + 2 * (kb + tt[rows, kb])) * PATH_SPACING_M - s_i[pi]
    dh = np.zeros(near.shape)
    dh[pi, pj] = wrap_angle(head[pj] - np.arctan2(abp[rows, kb, 1], abp[rows, kb, 0]))
    valid = (jj[None, :] != ii[:, None]) & (jj[None, :] != st.origin[ii][:, None])
    aligned = (np.abs(dh) < math.pi / 4) & ~is_ped[None, :]
    half = st.size[ii][:, None] / 2  # [I, 1]
    before = s_i < st.branch_s[ii]  # [I] not yet inside the intersection
    lead = valid & aligned & (lat < 1.6) & (ahead > 0)
    cross = valid & ~aligned & (lat < np.where(is_ped, 2.5, 2.0)[None, :]) & (ahead > half)
    cross &= (ahead <= 30.0) & (is_ped[None, :] | before[:, None])
    gap = np.where(lead, ahead - half - size[None, :] / 2, np.where(cross, ahead - half - 1.5, np.inf))
    v_lead = np.where(lead, speed[None, :] * np.cos(dh), 0.0)  # [I, J]
    # entrance rule: wait at the line while a conflicting vehicle is inside or came first
    d_stop, conn, zone = rec.d_stop[t, jj], rec.conn[t, jj], rec.zone_t[t, jj]  # [J]
    d_i, c_i, zone_i = rec.d_stop[t, ii], rec.conn[t, ii], rec.zone_t[t, ii]  # [I]
    obey = (d_i <= YIELD_ZONE_M) & (c_i >= 0) & (v_i * v_i / (2 * 5.0) < d_i - 0.5)  # [I]
    conf = valid & (conn >= 0)[None, :] & conflict[np.maximum(c_i, 0)[:, None], np.maximum(conn, 0)[None, :]]
    eta = (d_stop / np.maximum(speed, 0.5))[None, :]
    eta_i = (d_i / np.maximum(v_i, 0.5))[:, None]
    first = (zone[None, :] < zone_i[:, None]) | (
        (zone[None, :] == zone_i[:, None]) & ((eta < eta_i) | ((eta == eta_i) & (jj[None, :] < ii[:, None]))))
    wait = conf & (rec.on_conn[t, jj][None, :] | ((d_stop < PRIORITY_ZONE_M)[None, :] & first))
    stop_gap = np.where(obey & wait.any(axis=1), d_i - half[:, 0] - 0.5, np.inf)  # [I]
    gaps = np.concatenate([gap, stop_gap[:, None]], 1)  # [I, J + 1]
    v_leads = np.concatenate([v_lead, np.zeros((len(ii), 1))], 1)
    kf = s_i / PATH_SPACING_M
    kk = np.minimum(kf.astype(np.int64), st.v_allow.shape[1] - 2)
    frac = kf - kk
    v_t = st.v_allow[ii, kk] * (1 - frac) + st.v_allow[ii, kk + 1] * frac  # [I]
    dv = v_i[:, None] - v_leads
    s_star = IDM_S0 + v_i[:, None] * IDM_T + v_i[:, None] * dv / (2 * math.sqrt(IDM_A * IDM_B))
    inter = np.where(np.isfinite(gaps), (np.maximum(s_star, 0.0) / np.maximum(gaps, 0.1)) ** 2, 0.0)
    acc = IDM_A * (1 - (v_i / np.maximum(v_t, 0.1)) ** 4 - inter.max(axis=1))
    return np.clip(acc, -MAX_DECEL, IDM_A)


def with_ghosts(rec: Record, origins: list[int]) -> Record:
    """``rec`` with one more column per entry of ``origins``, a copy of that actor's column."""
    idx = np.concatenate([np.arange(rec.s.shape[1]), np.asarray(origins, np.int64)])
    return Record(**{k: getattr(rec, k)[:, idx] for k in
                     ("s", "v", "pos", "heading", "present", "d_stop", "on_conn", "conn", "zone_t")})
