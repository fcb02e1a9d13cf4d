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
    """One track. ``kind``: 'vehicle' (moving), 'parked' or 'pedestrian'."""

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
        ds = np.clip(s[None, :] - s[:, None], 0.0, None)  # [n, n] distance ahead
        ahead = s[None, :] >= s[:, None]
        lim = np.where(ahead, np.sqrt(v_curve[None, :] ** 2 + 2 * CURVE_DECEL * ds), np.inf)
        v_allow = lim.min(axis=1)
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


def simulate(actors: list[Actor], conflict: np.ndarray, conn_index: dict[int, int], steps: int,
             t0: int = 0, replay: Record | None = None, active: list[int] | None = None,
             swap: dict[int, Actor] | None = None) -> Record:
    """Run steps ``t0..steps-1``. With ``replay``, only ``active`` actors move (the rest are
    read from it) and ``swap`` may replace an active actor (same state, another route)."""
    m = len(actors)
    acts = list(actors)
    for i, a in (swap or {}).items():
        acts[i] = a
    active = list(range(m)) if active is None else active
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
    moving = [i for i in active if acts[i].kind == "vehicle"]
    peds = [i for i in active if acts[i].kind == "pedestrian"]
    for t in range(t0, steps):
        for i in active:  # state -> record
            a = acts[i]
            if not spawned[i] and t >= t_spawn[i]:
                p0, _ = a.pose(a.s0)
                others = rec.present[t] & (np.arange(m) != i)
                if t > t_spawn[i] and others.any():
                    near = np.hypot(*(rec.pos[t, others] - p0).T).min() < 8.0
                else:
                    near = False
                spawned[i] = not near
            alive = spawned[i] and s[i] <= a.length
            rec.present[t, i] = alive
            rec.s[t, i], rec.v[t, i] = s[i], v[i]
            rec.pos[t, i], rec.heading[t, i] = a.pose(s[i])
            if a.route is not None:
                r = a.route
                rec.d_stop[t, i] = r.branch_s - s[i] if s[i] < r.branch_s else np.nan
                rec.on_conn[t, i] = r.branch_s <= s[i] < r.exit_s
                rec.conn[t, i] = conn_index[r.connector]
                if rec.d_stop[t, i] < PRIORITY_ZONE_M:  # first come, first served
                    rec.zone_t[t, i] = min(t, rec.zone_t[t - 1, i]) if t > 0 else t
                else:
                    rec.zone_t[t, i] = np.inf
        if t == steps - 1:
            break
        acc = _vehicle_accel(acts, moving, t, rec, conflict)
        for i, a_i in zip(moving, acc):
            if rec.present[t, i]:
                v_new = max(0.0, v[i] + a_i * DT)
                s[i] += 0.5 * (v[i] + v_new) * DT
                v[i] = v_new
        for i in peds:
            if rec.present[t, i]:
                target = 0.0 if _ped_blocked(i, t, rec, acts) else acts[i].v_des
                v_new = v[i] + float(np.clip((target - v[i]) / DT, -3.0, 1.5)) * DT
                s[i] += 0.5 * (v[i] + v_new) * DT
                v[i] = v_new
    return rec


def _ped_blocked(i: int, t: int, rec: Record, acts: list[Actor]) -> bool:
    """A vehicle within 2 m of the point 1.2 m ahead of walker ``i``."""
    h = rec.heading[t, i]
    ahead = rec.pos[t, i] + 1.2 * np.array([math.cos(h), math.sin(h)])
    veh = np.array([a.kind != "pedestrian" for a in acts]) & rec.present[t]
    if not veh.any():
        return False
    d = rec.pos[t, veh] - ahead
    return bool((d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]).min() < 4.0)


def _vehicle_accel(acts: list[Actor], moving: list[int], t: int, rec: Record,
                   conflict: np.ndarray) -> np.ndarray:
    """IDM accelerations ``[len(moving)]`` at step ``t`` given every actor's recorded state.

    Only present vehicles get a value (the rest 0); obstacles are the present actors ``J``.
    """
    acc = np.zeros(len(moving))
    present = rec.present[t]
    q_idx = [q for q, i in enumerate(moving) if present[i]]
    if not q_idx:
        return acc
    ii = np.array([moving[q] for q in q_idx])  # [I]
    jj = np.nonzero(present)[0]  # [J]
    pos, head, speed = rec.pos[t, jj], rec.heading[t, jj], rec.v[t, jj]  # [J, 2], [J], [J]
    size = np.array([acts[j].size for j in jj])
    is_ped = np.array([acts[j].kind == "pedestrian" for j in jj])
    s_i, v_i = rec.s[t, ii], rec.v[t, ii]
    k0 = np.floor(s_i / PATH_SPACING_M).astype(np.int64)  # [I]
    k0 = np.minimum(k0, np.array([len(acts[i].points) - LOOKAHEAD_M - 1 for i in ii]))
    # every second point of the path ahead: 2 m chords are exact enough for these curves
    win = np.stack([acts[i].points[k: k + LOOKAHEAD_M + 1: 2] for i, k in zip(ii, k0)])  # [I, W+1, 2]
    a_pts, ab = win[:, :-1], win[:, 1:] - win[:, :-1]  # [I, W, 2]
    rel = pos[None, :, None, :] - a_pts[:, None]  # [I, J, W, 2]
    ab2 = ab[..., 0] * ab[..., 0] + ab[..., 1] * ab[..., 1]  # [I, W]
    tt = (rel[..., 0] * ab[:, None, :, 0] + rel[..., 1] * ab[:, None, :, 1]) / ab2[:, None]
    tt = np.clip(tt, 0.0, 1.0)  # [I, J, W]
    dx = rel[..., 0] - tt * ab[:, None, :, 0]
    dy = rel[..., 1] - tt * ab[:, None, :, 1]
    d2 = dx * dx + dy * dy
    kbest = d2.argmin(axis=2)  # [I, J]
    lat = np.sqrt(np.take_along_axis(d2, kbest[..., None], 2)[..., 0])
    tbest = np.take_along_axis(tt, kbest[..., None], 2)[..., 0]
    ahead = (k0[:, None] + 2 * (kbest + tbest)) * PATH_SPACING_M - s_i[:, None]  # [I, J]
    seg_head = np.arctan2(ab[..., 1], ab[..., 0])  # [I, W]
    dh = wrap_angle(head[None, :] - np.take_along_axis(seg_head, kbest, 1))  # [I, J]
    valid = jj[None, :] != ii[:, None]
    aligned = (np.abs(dh) < math.pi / 4) & ~is_ped[None, :]
    half = (np.array([acts[i].size for i in ii]) / 2)[:, None]  # [I, 1]
    before = np.array([acts[i].route is None or rec.s[t, i] < acts[i].route.branch_s for i in ii])
    lead = valid & aligned & (lat < 1.6) & (ahead > 0)
    cross = valid & ~aligned & (lat < np.where(is_ped, 2.5, 2.0)[None, :]) & (ahead > half)
    cross &= (ahead <= 30.0) & (is_ped[None, :] | before[:, None])
    gap = np.where(lead, ahead - half - size[None, :] / 2, np.where(cross, ahead - half - 1.5, np.inf))
    v_lead = np.where(lead, speed[None, :] * np.cos(dh), 0.0)  # [I, J]
    # entrance rule: wait at the line while a conflicting vehicle is inside or came first
    d_stop, conn, zone = rec.d_stop[t, jj], rec.conn[t, jj], rec.zone_t[t, jj]  # [J]
    eta = d_stop / np.maximum(speed, 0.5)
    stop_gap = np.full(len(ii), np.inf)
    for q, i in enumerate(ii):
        d, ci = rec.d_stop[t, i], rec.conn[t, i]
        if not (d <= YIELD_ZONE_M) or ci < 0 or v_i[q] ** 2 / (2 * 5.0) >= d - 0.5:
            continue
        conf = valid[q] & (conn >= 0) & conflict[ci, np.maximum(conn, 0)]
        if not conf.any():
            continue
        eta_i, zone_i = d / max(v_i[q], 0.5), rec.zone_t[t, i]
        first = (zone < zone_i) | ((zone == zone_i) & ((eta < eta_i) | ((eta == eta_i) & (jj < i))))
        if (conf & rec.on_conn[t, jj]).any() or (conf & (d_stop < PRIORITY_ZONE_M) & first).any():
            stop_gap[q] = d - half[q, 0] - 0.5
    gaps = np.concatenate([gap, stop_gap[:, None]], 1)  # [I, J + 1]
    v_leads = np.concatenate([v_lead, np.zeros((len(ii), 1))], 1)
    v_t = np.array([np.interp(s / PATH_SPACING_M, np.arange(len(acts[i].v_allow)), acts[i].v_allow)
                    for i, s in zip(ii, s_i)])
    dv = v_i[:, None] - v_leads
    s_star = IDM_S0 + v_i[:, None] * IDM_T + v_i[:, None] * dv / (2 * math.sqrt(IDM_A * IDM_B))
    inter = np.where(np.isfinite(gaps), (np.maximum(s_star, 0.0) / np.maximum(gaps, 0.1)) ** 2, 0.0)
    a = IDM_A * (1 - (v_i / np.maximum(v_t, 0.1)) ** 4 - inter.max(axis=1))
    acc[q_idx] = np.clip(a, -MAX_DECEL, IDM_A)
    return acc
