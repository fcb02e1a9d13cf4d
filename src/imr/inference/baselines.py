"""Model-free baselines that emit a `Prediction`, so every table can carry a baseline row that
goes through exactly the same code (`from_model_output`, predictions file, metrics) as IMR.

- `constant_velocity`: each agent keeps its last observed velocity (``Batch.agent_velocity`` at
  ``t = T_h - 1``, rotated into its agent frame) for the whole horizon; ``K = 1`` world with
  probability 1.
- `constant_velocity_multi`: ``K`` fixed hypotheses, each a (speed scale, yaw rate) pair applied
  to the last observed velocity: the velocity vector turns at a constant yaw rate ``omega`` while
  its length is scaled by ``s``. Positions are the exact integral of that motion,
  ``p(t) = s * M(omega, t) @ v`` with ``M = [[sin(wt)/w, (cos(wt)-1)/w], [(1-cos(wt))/w, sin(wt)/w]]``
  (``t * I`` at ``omega = 0``). World ``k`` moves every agent with hypothesis ``k``; world and
  mode probabilities are the hand-set `MULTI_HYPOTHESES` probabilities, renormalised over the
  first ``num_modes`` hypotheses. The set (first = plain constant velocity):

  ====  ===========  ============  ===========  ====================================
  k     speed scale  yaw rate      probability  meaning
  ====  ===========  ============  ===========  ====================================
  0     1.0          0.0 rad/s     0.35         constant velocity
  1     0.5          0.0           0.15         slowing down
  2     0.8          +0.25         0.15         left turn (~ 86 deg in 6 s)
  3     0.8          -0.25         0.15         right turn
  4     1.3          0.0           0.10         speeding up
  5     0.0          0.0           0.10         stopping (stays at the last position)
  ====  ===========  ============  ===========  ====================================

- `lane_following` (``lane``): each road vehicle along its lane-graph paths under hand-set
  speed profiles (`imr.model.lanes`, the same hypotheses as ``model.anchor: lane``), everyone
  else and any world left over as `constant_velocity_multi`, with its probabilities.

``dt`` is the step length (``1 / AV2_FREQ_HZ`` by default; ``1 / ETH_UCY_FREQ_HZ`` for ETH/UCY).
Agents that are padding or not valid at ``T_h - 1`` get zeros. The Laplace ``scale`` is 1.
Wrap either function in `Baseline` to get an object with the model's call signature.
"""

from __future__ import annotations

import math

import torch

from imr import geometry
from imr.geometry import turn_rollout
from imr.batch import Batch, Prediction
from imr.constants import AV2_FREQ_HZ
from imr.model.lanes import lane_hypotheses

# (speed scale, yaw rate [rad/s], probability); see the module docstring
MULTI_HYPOTHESES: tuple[tuple[float, float, float], ...] = (
    (1.0, 0.0, 0.35),
    (0.5, 0.0, 0.15),
    (0.8, 0.25, 0.15),
    (0.8, -0.25, 0.15),
    (1.3, 0.0, 0.10),
    (0.0, 0.0, 0.10),
)
BASELINES = ("constant_velocity", "cv_multi", "lane")


def last_velocity_local(batch: Batch) -> torch.Tensor:
    """``[B, A, 2]`` float64: each agent's velocity at ``t = T_h - 1`` in its own agent frame."""
    v = batch.agent_velocity[:, :, -1].double()  # [B, A, 2] scene frame (= global orientation)
    now = batch.agent_valid[:, :, -1] & batch.agent_mask  # [B, A]
    v_local = geometry.rotate(v, -batch.agent_theta.double())  # [B, A, 2]
    return torch.where(now[..., None], v_local, torch.zeros_like(v_local))


def _prediction(loc: torch.Tensor, prob: torch.Tensor, batch: Batch) -> Prediction:
    """`Prediction` with one iteration from agent-frame ``loc [B, A, K, T_f, 2]`` and ``prob [K]``."""
    B, A, K = loc.shape[:3]
    loc = loc.float().unsqueeze(0)  # [1, B, A, K, T_f, 2]
    logits = torch.log(prob.double()).float().to(loc.device)  # [K]
    return Prediction(
        loc=loc,
        scale=torch.ones_like(loc),
        world_logits=logits.expand(B, K).clone(),  # [B, K]
        mode_logits=logits.expand(B, A, K).clone(),  # [B, A, K]
    )


def constant_velocity(batch: Batch, num_future: int, dt: float = 1.0 / AV2_FREQ_HZ) -> Prediction:
    """Constant-velocity extrapolation: ``loc [1, B, A, 1, T_f, 2]``, one world of probability 1."""
    v = last_velocity_local(batch)  # [B, A, 2]
    one, zero = torch.ones(1, dtype=torch.float64), torch.zeros(1, dtype=torch.float64)
    loc = turn_rollout(v, one, zero, num_future, dt)  # [B, A, 1, T_f, 2]
    return _prediction(loc, one, batch)


def constant_velocity_multi(batch: Batch, num_future: int, num_modes: int = 6, dt: float = 1.0 / AV2_FREQ_HZ) -> Prediction:
    """The first ``num_modes`` of `MULTI_HYPOTHESES`: ``loc [1, B, A, K, T_f, 2]``, K = num_modes."""
    if not 1 <= num_modes <= len(MULTI_HYPOTHESES):
        raise ValueError(f"constant_velocity_multi: num_modes={num_modes} must be in [1, {len(MULTI_HYPOTHESES)}]")
    hyp = torch.tensor(MULTI_HYPOTHESES[:num_modes], dtype=torch.float64)  # [K, 3]
    prob = hyp[:, 2] / hyp[:, 2].sum()  # [K]
    loc = turn_rollout(last_velocity_local(batch), hyp[:, 0], hyp[:, 1], num_future, dt)  # [B, A, K, T_f, 2]
    return _prediction(loc, prob, batch)


def lane_following(batch: Batch, num_future: int, num_modes: int = 6, dt: float = 1.0 / AV2_FREQ_HZ) -> Prediction:
    """Road vehicles along the lane graph (`imr.model.lanes.lane_hypotheses`: their paths under
    the ease / keep / brake / accelerate / stop profiles of `imr.model.lanes.PROFILES`), everyone else and any world left over as
    `constant_velocity_multi`; the world and mode probabilities are cv_multi's, by world index."""
    fan = constant_velocity_multi(batch, num_future, num_modes, dt)
    loc, _ = lane_hypotheses(batch, fan.loc[0].double(), num_future, dt)  # [B, A, K, T_f, 2]
    prob = torch.softmax(fan.world_logits[0].double(), 0)  # [K]
    return _prediction(loc, prob, batch)


class Baseline:
    """A baseline with the model's call signature: ``Baseline(name, T_f)(batch) -> Prediction``.

    ``name``: ``"constant_velocity"``, ``"cv_multi"`` or ``"lane"`` (`BASELINES`). ``iterations`` is
    accepted and ignored (a baseline has one).
    """

    max_iterations = 1

    def __init__(self, name: str, num_future: int, num_modes: int = 6, dt: float = 1.0 / AV2_FREQ_HZ) -> None:
        if name not in BASELINES:
            raise ValueError(f"unknown baseline {name!r}; choose one of {list(BASELINES)}")
        if num_future < 1 or not math.isfinite(dt) or dt <= 0:
            raise ValueError(f"baseline {name}: num_future={num_future} and dt={dt} must be positive")
        self.name, self.num_future, self.num_modes, self.dt = name, num_future, num_modes, dt

    def __call__(self, batch: Batch, iterations: int | None = None) -> Prediction:
        if self.name == "constant_velocity":
            return constant_velocity(batch, self.num_future, self.dt)
        if self.name == "lane":
            return lane_following(batch, self.num_future, self.num_modes, self.dt)
        return constant_velocity_multi(batch, self.num_future, self.num_modes, self.dt)

    def __repr__(self) -> str:
        k = 1 if self.name == "constant_velocity" else self.num_modes
        return f"baseline:{self.name}(K={k}, T_f={self.num_future}, dt={self.dt:g})"
