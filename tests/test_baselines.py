"""Constant-velocity baselines: exact on constant-velocity scenes, turning hypotheses, shapes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from imr.geometry import turn_rollout
from imr.inference.baselines import MULTI_HYPOTHESES, Baseline, constant_velocity, constant_velocity_multi
from imr.constants import AV2_NUM_FUTURE, AV2_NUM_HISTORY, TrackCategory
from imr.data.dataset import collate
from imr.data.scene import Agents, MapFeatures, Scene
from imr.evaluation.evaluate import evaluate
from imr.inference.predictions import from_model_output

DT = 0.1


def straight_scene(sid: str = "cv", num_agents: int = 3, seed: int = 0, num_future: int = AV2_NUM_FUTURE) -> Scene:
    """Agents at exactly constant velocity in random directions, city-scale offsets."""
    rng = np.random.default_rng(seed)
    T = AV2_NUM_HISTORY + num_future
    t = np.arange(T) * DT  # [T]
    p0 = rng.uniform(-2000, 8000, (num_agents, 2))  # [A, 2]
    speed = rng.uniform(0.5, 15, num_agents)
    yaw = rng.uniform(-math.pi, math.pi, num_agents)
    v = np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], -1)  # [A, 2]
    pos = p0[:, None] + v[:, None] * t[None, :, None]  # [A, T, 2]
    cat = np.full(num_agents, int(TrackCategory.SCORED_TRACK))
    cat[0] = int(TrackCategory.FOCAL_TRACK)
    agents = Agents(
        track_id=np.array([f"t{i}" for i in range(num_agents)], dtype=object),
        type=np.zeros(num_agents, np.int64),
        category=cat.astype(np.int64),
        position=pos,
        heading=np.repeat(yaw[:, None], T, 1),
        velocity=np.repeat(v[:, None], T, 1),
        valid=np.ones((num_agents, T), bool),
    )
    return Scene(sid, "synthetic", agents, MapFeatures.empty(), focal_index=0, av_index=-1, num_history=AV2_NUM_HISTORY)


def test_constant_velocity_scores_zero_on_constant_velocity_scenes():
    scenes = [straight_scene(f"s{i}", seed=i) for i in range(3)]
    batch = collate(scenes)
    pred = constant_velocity(batch, AV2_NUM_FUTURE, DT)
    assert pred.loc.shape == (1, 3, 3, 1, AV2_NUM_FUTURE, 2)
    pset = from_model_output(batch, pred)
    res = evaluate(pset, scenes, "both")
    assert res["multi"]["avgMinFDE1"] < 1e-3 and res["multi"]["avgMinADE1"] < 1e-3
    assert res["single"]["minFDE1"] < 1e-3
    assert res["multi"]["avgBrierMinFDE1"] < 1e-3  # probability 1: no Brier penalty


def test_multi_first_hypothesis_is_constant_velocity_and_probabilities_sum_to_one():
    scenes = [straight_scene(seed=4)]
    batch = collate(scenes)
    pm = constant_velocity_multi(batch, AV2_NUM_FUTURE, 6, DT)
    p1 = constant_velocity(batch, AV2_NUM_FUTURE, DT)
    assert pm.loc.shape == (1, 1, 3, 6, AV2_NUM_FUTURE, 2)
    assert torch.allclose(pm.loc[:, :, :, :1], p1.loc, atol=1e-5)
    prob = torch.softmax(pm.world_logits, -1)
    expected = torch.tensor([h[2] for h in MULTI_HYPOTHESES])
    assert torch.allclose(prob[0], expected / expected.sum(), atol=1e-6)
    assert torch.allclose(torch.softmax(pm.mode_logits, -1)[0, 0], prob[0])
    # fewer modes: renormalised over the first k
    p3 = constant_velocity_multi(batch, AV2_NUM_FUTURE, 3, DT)
    assert torch.softmax(p3.world_logits, -1).sum().item() == pytest.approx(1.0)
    with pytest.raises(ValueError):
        constant_velocity_multi(batch, AV2_NUM_FUTURE, 7, DT)


def test_turn_rollout_straight_and_circle():
    v = torch.tensor([[[10.0, 0.0]]], dtype=torch.float64)  # [1, 1, 2] 10 m/s along x
    w = math.pi / 6  # a quarter circle in 3 s
    loc = turn_rollout(v, torch.tensor([1.0, 1.0, 0.5]), torch.tensor([0.0, w, -w]), 30, 0.1)  # [1, 1, 3, 30, 2]
    straight, left, right = loc[0, 0]
    assert torch.allclose(straight[:, 0], torch.arange(1, 31, dtype=torch.float64))
    assert torch.allclose(straight[:, 1], torch.zeros(30, dtype=torch.float64))
    r = 10.0 / w  # turning radius; centre at (0, r): quarter circle ends at (r, r)
    assert torch.allclose(left[-1], torch.tensor([r, r], dtype=torch.float64), atol=1e-9)
    dist = torch.linalg.vector_norm(left - torch.tensor([0.0, r], dtype=torch.float64), dim=-1)
    assert torch.allclose(dist, torch.full_like(dist, r), atol=1e-9)  # stays on the circle
    assert torch.allclose(right[-1], torch.tensor([r / 2, -r / 2], dtype=torch.float64), atol=1e-9)  # mirrored, half speed
    assert (left[:, 1] > 0).all() and (right[:, 1] < 0).all()  # left turns to +y in the agent frame


def test_agent_frame_rotation_and_invalid_agents():
    scene = straight_scene(seed=2)
    scene.agents.valid[1, AV2_NUM_HISTORY - 1] = False  # not valid now -> zeros, not predicted
    batch = collate([scene])
    pred = constant_velocity(batch, 10, DT)
    speed = np.linalg.norm(scene.agents.velocity[:, 0], axis=-1)
    # heading equals the velocity direction: the agent-frame motion is along +x at its speed
    assert torch.allclose(pred.loc[0, 0, 0, 0, :, 0], torch.arange(1, 11).float() * DT * float(speed[0]), rtol=1e-4)
    assert torch.allclose(pred.loc[0, 0, 0, 0, :, 1], torch.zeros(10), atol=1e-3)
    assert (pred.loc[0, 0, 1] == 0).all()


def test_baseline_wrapper():
    with pytest.raises(ValueError, match="unknown baseline"):
        Baseline("kalman", 60)
    b = Baseline("cv_multi", 12, num_modes=4, dt=0.4)
    pred = b(collate([straight_scene(num_future=12)]), iterations=3)
    assert pred.loc.shape == (1, 1, 3, 4, 12, 2) and pred.num_iterations == 1
