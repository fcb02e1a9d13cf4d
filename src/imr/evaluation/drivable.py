"""Drivable-area compliance (Argoverse 1's DAC) and path smoothness of trajectories.

- `inside_drivable_area`: which points lie inside the union of a map's drivable-area polygons
  (even-odd ray casting per polygon, with a bounding-box test first; a point on an edge may
  fall either way, as in any float point-in-polygon test).
- `drivable_compliance`: for ``[N, K, T, 2]`` trajectories, whether each one stays inside the
  drivable area at every step (DAC, Chang et al. 2019, Argoverse 1) and whether its end point
  is off it.
- `path_ratio`: path length over straight-line displacement from the start to the end point
  (1 = a straight line; a zig-zag is larger), for trajectories that move at least
  `MIN_RATIO_DISPLACEMENT_M`.
- `heading_change`: mean absolute change of the direction of travel from one step to the next,
  in degrees (a zig-zag is large, a smooth 90-degree turn over 60 steps is 1.5), for the same
  trajectories. It tells a wiggle from a turn, which `path_ratio` cannot: a true route that
  turns has a path ratio above 1 but a small heading change.

Who is counted is decided by the caller (`imr.evaluation.evaluate`): scored road vehicles
(`ROAD_VEHICLE_TYPES`), never pedestrians, who walk off the drivable area by design.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from imr.constants import ObjectType

ROAD_VEHICLE_TYPES: frozenset[int] = frozenset(
    {int(ObjectType.VEHICLE), int(ObjectType.BUS), int(ObjectType.MOTORCYCLIST)})
"""Object types expected to stay on the drivable area (cyclists may ride off it, on paths)."""
MIN_RATIO_DISPLACEMENT_M = 5.0
"""Trajectories that move less than this (start to end) have no meaningful path ratio."""
MIN_HEADING_STEP_M = 0.05
"""Steps shorter than this (0.5 m/s at 10 Hz) have no meaningful direction of travel; they are
left out of `heading_change`."""


def _inside_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """``points [N, 2]``, ``polygon [n, 2]`` (closed or not) -> ``[N]`` bool, even-odd rule."""
    poly = np.asarray(polygon, dtype=np.float64)
    if len(poly) < 3:
        return np.zeros(len(points), dtype=bool)
    if not np.array_equal(poly[0], poly[-1]):
        poly = np.concatenate([poly, poly[:1]])
    a, b = poly[:-1], poly[1:]  # [E, 2] edge ends
    x, y = points[:, 0:1], points[:, 1:2]  # [N, 1]
    straddles = (a[:, 1] > y) != (b[:, 1] > y)  # [N, E]: the horizontal ray can cross the edge
    dy = np.where(b[:, 1] == a[:, 1], 1.0, b[:, 1] - a[:, 1])  # never used where equal
    x_cross = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / dy  # [N, E]
    return (np.count_nonzero(straddles & (x < x_cross), axis=1) % 2) == 1


def inside_drivable_area(points: np.ndarray, polygons: Sequence[np.ndarray]) -> np.ndarray:
    """``points [..., 2]`` -> ``[...]`` bool: inside at least one of ``polygons`` (each ``[n, 2]``).

    A map without drivable areas gives all False; callers skip such scenes.
    """
    pts = np.asarray(points, dtype=np.float64)
    flat = pts.reshape(-1, 2)
    inside = np.zeros(len(flat), dtype=bool)
    for poly in polygons:
        poly = np.asarray(poly, dtype=np.float64)
        if len(poly) < 3:
            continue
        lo, hi = poly.min(0), poly.max(0)
        cand = ~inside & np.all((flat >= lo) & (flat <= hi), axis=1)
        if cand.any():
            inside[cand] = _inside_polygon(flat[cand], poly)
    return inside.reshape(pts.shape[:-1])


def drivable_compliance(traj: np.ndarray, polygons: Sequence[np.ndarray],
                        valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``traj [N, K, T, 2]`` global positions (``valid [N, T]`` steps to check, default all) ->
    ``(compliant [N, K], end_off [N, K])`` bool: every checked step inside the drivable area;
    the last checked step outside it."""
    traj = np.asarray(traj, dtype=np.float64)
    n, k, t, _ = traj.shape
    v = np.ones((n, t), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    inside = inside_drivable_area(traj, polygons)  # [N, K, T]
    compliant = np.all(inside | ~v[:, None, :], axis=-1)
    steps = np.arange(t)
    last = np.where(v, steps, -1).max(-1)  # [N], -1 where nothing is valid
    end_in = np.take_along_axis(inside, np.maximum(last, 0)[:, None, None].repeat(k, 1), -1)[..., 0]
    end_off = ~end_in & (last >= 0)[:, None]
    return compliant, end_off


def path_ratio(traj: np.ndarray, start: np.ndarray) -> np.ndarray:
    """``traj [N, K, T, 2]``, ``start [N, 2]`` (the position at ``T_h - 1``) -> ``[N, K]`` path
    length / displacement, NaN where the displacement is under `MIN_RATIO_DISPLACEMENT_M`."""
    traj = np.asarray(traj, dtype=np.float64)
    path = np.concatenate([np.broadcast_to(start[:, None, None, :], (*traj.shape[:2], 1, 2)), traj], 2)
    length = np.linalg.norm(np.diff(path, axis=2), axis=-1).sum(-1)  # [N, K]
    disp = np.linalg.norm(path[:, :, -1] - path[:, :, 0], axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(disp >= MIN_RATIO_DISPLACEMENT_M, length / disp, np.nan)


def heading_change(traj: np.ndarray, start: np.ndarray) -> np.ndarray:
    """``traj [N, K, T, 2]``, ``start [N, 2]`` -> ``[N, K]`` mean |change of direction| per step
    in degrees, over consecutive step pairs both at least `MIN_HEADING_STEP_M` long; NaN where the
    displacement is under `MIN_RATIO_DISPLACEMENT_M` or no such pair exists."""
    traj = np.asarray(traj, dtype=np.float64)
    path = np.concatenate([np.broadcast_to(start[:, None, None, :], (*traj.shape[:2], 1, 2)), traj], 2)
    step = np.diff(path, axis=2)  # [N, K, T, 2]
    moving = np.linalg.norm(step, axis=-1) >= MIN_HEADING_STEP_M  # [N, K, T]
    theta = np.arctan2(step[..., 1], step[..., 0])
    turn = np.abs(np.angle(np.exp(1j * np.diff(theta, axis=2))))  # [N, K, T - 1], wrapped to [0, pi]
    pair = moving[..., 1:] & moving[..., :-1]
    n = pair.sum(-1)
    disp = np.linalg.norm(path[:, :, -1] - path[:, :, 0], axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.degrees(np.where(pair, turn, 0.0).sum(-1) / n)
    return np.where((disp >= MIN_RATIO_DISPLACEMENT_M) & (n > 0), mean, np.nan)
