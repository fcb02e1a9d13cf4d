"""Angles, frames and relative poses, written once for numpy and torch alike.

Every frame change in the project goes through these functions. A *local frame* is given
by an origin ``(x0, y0)`` and a heading ``theta``: local = R(-theta) @ (global - origin).
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np
import torch

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)


def _lib(x):
    return torch if isinstance(x, torch.Tensor) else np


def wrap_angle(angle: ArrayT) -> ArrayT:
    """Wrap angles to [-pi, pi). Any shape."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def rotate(xy: ArrayT, theta: ArrayT) -> ArrayT:
    """Rotate vectors ``xy [..., 2]`` by ``theta`` (broadcast against ``xy[..., 0]``)."""
    c, s = _lib(xy).cos(theta), _lib(xy).sin(theta)
    x, y = xy[..., 0], xy[..., 1]
    return _lib(xy).stack([c * x - s * y, s * x + c * y], -1)


def to_local(xy: ArrayT, origin: ArrayT, theta: ArrayT) -> ArrayT:
    """Global points ``xy [..., 2]`` into the frame at ``origin [..., 2]``, ``theta [...]``.

    ``origin`` and ``theta`` broadcast against the leading dims of ``xy``.
    """
    return rotate(xy - origin, -theta)


def to_global(xy: ArrayT, origin: ArrayT, theta: ArrayT) -> ArrayT:
    """Inverse of :func:`to_local`."""
    return rotate(xy, theta) + origin


def angle_between(ctr: ArrayT, nbr: ArrayT) -> ArrayT:
    """Signed angle from 2-D vector ``ctr [..., 2]`` to ``nbr [..., 2]``, in [-pi, pi]."""
    lib = _lib(ctr)
    cross = ctr[..., 0] * nbr[..., 1] - ctr[..., 1] * nbr[..., 0]
    dot = (ctr * nbr).sum(-1)
    return lib.arctan2(cross, dot) if lib is np else torch.atan2(cross, dot)


_SMALL_YAW_RATE = 1e-6  # rad/s below which the straight-line limit of M is used


def turn_rollout(v: torch.Tensor, speed_scale: torch.Tensor, yaw_rate: torch.Tensor, num_future: int, dt: float) -> torch.Tensor:
    """Positions of constant-yaw-rate motion from the origin.

    ``v [B, A, 2]`` initial velocity, ``speed_scale [K]``, ``yaw_rate [K]`` (rad/s) ->
    ``[B, A, K, T_f, 2]`` float64 positions at ``t = dt, 2 dt, ..., T_f dt``.
    """
    t = torch.arange(1, num_future + 1, dtype=torch.float64, device=v.device) * dt  # [T_f]
    w = yaw_rate.double().to(v.device)[:, None]  # [K, 1]
    wt = w * t  # [K, T_f]
    straight = w.abs() < _SMALL_YAW_RATE  # [K, 1]
    w_safe = torch.where(straight, torch.ones_like(w), w)
    a = torch.where(straight, t.expand_as(wt), torch.sin(wt) / w_safe)  # [K, T_f] M[0, 0] = M[1, 1]
    b = torch.where(straight, torch.zeros_like(wt), (1.0 - torch.cos(wt)) / w_safe)  # [K, T_f] M[1, 0] = -M[0, 1]
    vx, vy = v.double()[..., 0, None, None], v.double()[..., 1, None, None]  # [B, A, 1, 1]
    s = speed_scale.double().to(v.device)[:, None]  # [K, 1]
    x = s * (a * vx - b * vy)  # [B, A, K, T_f]
    y = s * (b * vx + a * vy)
    return torch.stack([x, y], -1)
