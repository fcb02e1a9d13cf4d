"""Fitted kinematic anchors (`imr.training.anchor_fit`, ``ModelConfig.anchor_hypotheses``): a
fitted pair rolls out to its centre, a fit recovers the hypotheses that made its data and does
not move with the scene, the model uses the given set, bad sets are refused, and the ETH/UCY
experiment fits each scene's set on its training windows and keeps it."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from batch_factory import random_batch, transform_batch
from model_helpers import T_F, T_H, model, tiny

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_each_fitted_pair_rolls_out_to_its_centre_ahead_or_behind():
    from imr.geometry import turn_rollout
    from imr.training.anchor_fit import hypotheses_of_centres

    T = 12
    centres = np.array([[1.0, 0.0], [0.8, 0.3], [0.5, -0.6], [0.0, 0.0], [-0.4, 0.1], [-0.3, -0.5], [0.05, 0.9]])
    hyp = np.array(hypotheses_of_centres(centres))  # [K, 2]
    assert (hyp[:4, 0] >= 0).all() and (hyp[4:6, 0] < 0).all() and (np.abs(hyp[:, 1]) <= math.pi).all()
    step = torch.tensor([[[0.4, 0.0]]], dtype=torch.float64)  # one agent, a 0.4 m step along x
    end = turn_rollout(step, torch.tensor(hyp[:, 0]), torch.tensor(hyp[:, 1]) / T, T, 1.0)[0, 0, :, -1]  # [K, 2]
    np.testing.assert_allclose(end.numpy() / (0.4 * T), centres, atol=1e-3)  # rounding to 4 decimals


def _made_by(hyps, min_step=0.2, seed=0):
    """A random batch whose every agent's future is the anchor of one of ``hyps`` (cycled), with
    a little noise: the data a fit should recover ``hyps`` from."""
    from imr.model.anchors import anchor_trajectories

    batch = random_batch(b=6, a=8, t_h=T_H, t_f=T_F, dtype=torch.float64, seed=seed)
    anchors = anchor_trajectories(batch, "kinematic", len(hyps), T_F, min_step, hyps)  # [B, A, K, T_f, 2]
    B, A = batch.agent_mask.shape
    pick = torch.arange(B * A).view(B, A) % len(hyps)
    g = torch.Generator().manual_seed(seed)
    target = anchors.gather(2, pick[..., None, None, None].expand(B, A, 1, T_F, 2))[:, :, 0]
    target = target + 1e-3 * torch.randn(target.shape, generator=g, dtype=target.dtype)
    return dataclasses.replace(batch, target=target.float(), target_valid=torch.ones_like(batch.target_valid),
                               score_mask=batch.agent_mask.clone())


def test_a_fit_recovers_the_hypotheses_that_made_its_data_and_ignores_the_scene_pose():
    from imr.training.anchor_fit import fit_hypotheses

    truth = ((1.0, 0.0), (0.6, 0.8), (1.3, -0.5))
    batches = [_made_by(truth, seed=s) for s in range(3)]
    fitted = fit_hypotheses(batches, 3, 0.2)
    np.testing.assert_allclose(sorted(fitted), sorted(truth), atol=0.02)
    moved = [transform_batch(b, 2.2, (30.0, -70.0)) for b in batches]
    np.testing.assert_allclose(sorted(fit_hypotheses(moved, 3, 0.2)), sorted(fitted), atol=1e-3)
    with pytest.raises(ValueError, match="training agents"):
        fit_hypotheses(batches[:1], 500, 0.2)


def test_anchor_end_errors_are_small_for_the_set_that_made_the_data_only():
    from imr.model.anchors import HYPOTHESES
    from imr.training.anchor_fit import anchor_end_errors

    truth = ((1.0, 0.0), (0.6, 0.8), (1.3, -0.5))
    batch = _made_by(truth)
    own = anchor_end_errors(batch, truth, 3, 0.2)
    assert own.shape == (int(batch.agent_mask.sum()),) and own.max() < 0.01  # the 1 mm noise
    assert anchor_end_errors(batch, HYPOTHESES, 3, 0.2).mean() > 10 * own.mean()


def test_the_model_anchors_its_worlds_on_the_given_set_and_refuses_bad_sets():
    from imr.model.anchors import HYPOTHESES, anchor_trajectories

    batch = random_batch(t_h=T_H, t_f=T_F, dtype=torch.float64)
    own = ((0.9, 0.2), (1.1, -0.3), (-0.5, 0.1))
    untrained = model(tiny(anchor="kinematic", anchor_hypotheses=own), torch.float64)(batch)
    expect = anchor_trajectories(batch, "kinematic", 3, T_F, 0.0, own)  # zero-initialised offsets
    torch.testing.assert_close(untrained.loc, expect[None].expand_as(untrained.loc), atol=0, rtol=0)
    default = model(tiny(anchor="kinematic"), torch.float64)(batch)
    spelled = model(tiny(anchor="kinematic", anchor_hypotheses=HYPOTHESES[:3]), torch.float64)(batch)
    torch.testing.assert_close(spelled.loc, default.loc, atol=0, rtol=0)
    assert not torch.allclose(untrained.loc, default.loc)
    for bad, match in [(dict(anchor_hypotheses=own), "anchor 'none'"),
                       (dict(anchor="kinematic", anchor_hypotheses=own[:2]), "one \\(speed scale, turn\\) pair"),
                       (dict(anchor="kinematic", anchor_hypotheses=own[:2] + ((math.nan, 0.0),)), "finite")]:
        with pytest.raises(ValueError, match=match):
            tiny(**bad)


def test_eth_fits_each_scenes_anchors_on_its_training_windows_once(tmp_path, shared_data, monkeypatch):
    import io

    import imr.experiments.eth as eth
    from imr.experiments.budgets import get_budget
    from imr.experiments.eth_ablation import VARIANTS
    from imr.experiments.runner import Workspace
    from imr.pipeline.stages import train_key

    budget = dataclasses.replace(get_budget("tiny"), eth_overrides=VARIANTS["anchor=fitted"])
    ws = Workspace(tmp_path / "work", budget, log=io.StringIO())
    caches = {split: eth.eth_cache(ws, "zara1", split)[0] for split in ("train", "val", "test")}
    cfg = eth.eth_config(ws, "zara1", caches, 0)
    hyp = cfg.model.anchor_hypotheses
    assert cfg.model.anchor == "kinematic" and len(hyp) == cfg.model.num_modes == 20
    assert sum(1 for s, _ in hyp if 0.6 <= s <= 1.4) >= 8  # most of the worlds walk on at about their speed
    (kept,) = [p for p in (tmp_path / "work" / "eth_ucy" / "anchors").glob("*.json") if "done" not in p.name]
    assert [tuple(h) for h in json.loads(kept.read_text())["hypotheses"]] == list(hyp)

    def no_fit(*a, **k):
        raise AssertionError("the anchors were fitted again")

    monkeypatch.setattr(eth, "fit_hypotheses_to_scenes", no_fit)
    again = eth.eth_config(ws, "zara1", caches, 1)
    assert again.model.anchor_hypotheses == hyp
    plain = eth.eth_config(Workspace(ws.root, get_budget("tiny"), log=io.StringIO()), "zara1", caches, 0)
    marker = {"key": "k"}
    assert train_key(plain, marker, marker) != train_key(cfg, marker, marker)
    eth.check_overrides(VARIANTS["anchor=fitted"])  # "fit" is checked as an empty set
