"""`imr.experiments.eth_metrics` and the published-rows parser: ETH/UCY per-pedestrian metrics
on hand-made windows (both protocols, the three ADE definitions), the bootstrap interval."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest


def _fake_eth(offset: float):
    """Two windows: w0 has two pedestrians walking along x, w1 one pedestrian (the peers score it,
    Social-GAN does not). Worlds: world 0 shifted by ``offset`` in y (p0 only in w0), world 1 exact
    for w0 and shifted by 2 * offset for w1."""
    from imr.constants import TrackCategory

    T_h, T = 8, 12
    t = np.arange(T_h + T, dtype=np.float64)
    scenes, preds = [], {}
    for sid, ys, shifts in (("w0", (0.0, 5.0), ((offset, 0.0), (0.0, 0.0))), ("w1", (9.0,), ((0.0, 2 * offset),))):
        pos = np.stack([np.stack([t, np.full_like(t, y)], -1) for y in ys])  # [A, 20, 2]
        ids = np.array([f"{sid}p{i}" for i in range(len(ys))], object)
        agents = SimpleNamespace(position=pos, valid=np.ones((len(ys), T_h + T), bool), track_id=ids,
                                 velocity=np.broadcast_to([2.5, 0.0], pos.shape),  # 1 m per 0.4 s step
                                 heading=np.zeros(pos.shape[:2]),
                                 category=np.full(len(ys), int(TrackCategory.SCORED_TRACK)))
        scenes.append(SimpleNamespace(scenario_id=sid, num_history=T_h, agents=agents))
        fut = pos[:, T_h:]  # [A, 12, 2]
        dy = np.array(shifts)  # [A, K=2] y shift of each world
        traj = fut[:, None] + np.stack([np.zeros_like(dy), dy], -1)[:, :, None]  # [A, 2, 12, 2]
        lookup = {i: n for n, i in enumerate(ids)}
        preds[sid] = SimpleNamespace(trajectory=traj, mode_probability=np.tile([0.75, 0.25], (len(ys), 1)),
                                     agent_index=lambda q, lookup=lookup: np.array([lookup[i] for i in q]))
    pset = SimpleNamespace(num_future=T, scene=lambda sid: preds[sid])
    return pset, scenes


def test_eth_metrics_by_hand_per_protocol():
    from imr.experiments.eth_metrics import protocol_metrics

    pset, scenes = _fake_eth(offset=3.0)
    m = protocol_metrics(pset, scenes, num_bootstrap=20)
    peers, sgan = m["peers"], m["sgan"]
    assert (peers["num_pedestrians"], peers["num_windows"]) == (3, 2)
    assert (sgan["num_pedestrians"], sgan["num_windows"]) == (2, 1)  # the one-pedestrian window is dropped
    # per pedestrian: p0 of w0 is exact in world 1, p1 in both, w1's walker in world 0
    assert peers["minADE2"] == pytest.approx(0.0) and peers["minFDE2"] == pytest.approx(0.0)
    # most likely world (0): only p0 is off by 3 m
    assert peers["minFDE1"] == pytest.approx(3.0 / 3) and sgan["minFDE1"] == pytest.approx(3.0 / 2)
    # joint: w0's best world is 1 (sum 0), w1's is 0 (0 m): 0; Social-GAN's set likewise
    assert peers["jointFDE2"] == pytest.approx(0.0) and sgan["jointADE2"] == pytest.approx(0.0)
    lo, hi = peers["minFDE1_ci"]
    assert 0.0 <= lo <= peers["minFDE1"] <= hi <= 3.0
    assert m["peers"]["num_worlds"] == 2


def test_eth_metrics_own_ade_av2_ade_and_joint_differ_as_defined():
    from imr.experiments.eth_metrics import errors

    gt = np.zeros((2, 3, 2))  # two pedestrians standing at the origin, 3 steps
    # world 0: near at first, far at the end; world 1: far at first, exact at the end
    w0 = np.array([[0.0, 0.0], [0.0, 0.0], [3.0, 0.0]])
    w1 = np.array([[2.0, 0.0], [2.0, 0.0], [0.0, 0.0]])
    traj = np.stack([np.stack([w0, w1]), np.stack([w1 + [0.0, 1.0], w0])])  # [N=2, K=2, T=3, 2]
    e = errors(traj, gt, np.full((2, 2), 0.5), np.array([0, 0]))
    np.testing.assert_allclose(e["minADE2"], [1.0, 1.0])  # own argmin: world 0 (ped 0), world 1 (ped 1)
    np.testing.assert_allclose(e["minADE2_av2"], [4 / 3, (2 * np.sqrt(5) + 1) / 3])  # ADE at the lowest-FDE world
    np.testing.assert_allclose(e["minFDE2"], [0.0, 1.0])
    # one window: world sums of ADE are 1 + 4/3... world 0: 1 + (2 sqrt5 + 1)/3, world 1: 4/3 + 1 -> world 1
    assert e["jointADE2"].sum() == pytest.approx(4 / 3 + 1.0)
    assert e["jointFDE2"].sum() == pytest.approx(min(3.0 + 1.0, 0.0 + 3.0))


def test_bootstrap_interval_covers_the_mean_and_shrinks_with_n():
    from imr.experiments.eth_metrics import bootstrap_interval

    rng = np.random.default_rng(1)
    small, big = rng.exponential(size=50), rng.exponential(size=5000)
    lo, hi = bootstrap_interval(small, 200)
    assert lo < small.mean() < hi
    blo, bhi = bootstrap_interval(big, 200)
    assert bhi - blo < (hi - lo) / 4  # ~ 1 / sqrt(n)
    assert bootstrap_interval(small, 200, seed=3) == bootstrap_interval(small, 200, seed=3)
    assert all(math.isnan(x) for x in bootstrap_interval(np.array([]), 10))


def _fake_speeds(peds):
    """One window per entry of ``peds``: ``(window, speed, travel, shifts)`` groups pedestrians by
    window id; each stands at the origin with velocity ``(speed, 0)`` and heading 0 at the last
    observed step, then walks in a straight line to ``(travel, 0)``; world k is the truth shifted by
    ``shifts[k]`` metres in y (so its FDE and ADE are ``|shifts[k]|``)."""
    from imr.constants import TrackCategory

    T_h, T = 8, 12
    by_window: dict[str, list] = {}
    for w, speed, travel, shifts in peds:
        by_window.setdefault(w, []).append((speed, travel, shifts))
    scenes, preds = [], {}
    for w, group in by_window.items():
        A = len(group)
        pos = np.zeros((A, T_h + T, 2))
        pos[:, T_h:, 0] = np.array([g[1] for g in group])[:, None] * np.linspace(1 / T, 1, T)
        vel = np.zeros((A, T_h + T, 2))
        vel[:, T_h - 1, 0] = [g[0] for g in group]
        ids = np.array([f"{w}p{i}" for i in range(A)], object)
        agents = SimpleNamespace(position=pos, velocity=vel, heading=np.zeros((A, T_h + T)),
                                 valid=np.ones((A, T_h + T), bool), track_id=ids,
                                 category=np.full(A, int(TrackCategory.SCORED_TRACK)))
        scenes.append(SimpleNamespace(scenario_id=w, num_history=T_h, agents=agents))
        dy = np.array([g[2] for g in group], float)  # [A, K]
        traj = pos[:, None, T_h:] + np.stack([np.zeros_like(dy), dy], -1)[:, :, None]  # [A, K, 12, 2]
        lookup = {i: n for n, i in enumerate(ids)}
        preds[w] = SimpleNamespace(trajectory=traj, mode_probability=np.full(dy.shape, 1 / dy.shape[1]),
                                   agent_index=lambda q, lookup=lookup: np.array([lookup[i] for i in q]))
    return SimpleNamespace(num_future=T, scene=lambda sid: preds[sid]), scenes


def test_speed_breakdown_bins_by_hand():
    from imr.experiments.eth_metrics import speed_breakdown

    # w0: a standing pedestrian who stays, one who then walks 3 m, a 1 m/s walker; w1: a fast
    # walker alone (the peers score it, Social-GAN does not). Best-of-2 FDE: 0.1, 0.6, 0.2, 1.0.
    pset, scenes = _fake_speeds([("w0", 0.0, 0.1, (0.1, 0.5)), ("w0", 0.1, 3.0, (2.0, -0.6)),
                                 ("w0", 1.0, 4.0, (0.2, 0.3)), ("w1", 2.0, 8.0, (1.0, 1.5))])
    rows = speed_breakdown(pset, scenes, edges=(0.2, 0.8, 1.5))
    assert [r["label"] for r in rows] == ["< 0.2 m/s", "0.2-0.8 m/s", "0.8-1.5 m/s", ">= 1.5 m/s",
                                          "< 0.2 m/s, then moves > 1 m", "all"]
    assert [r["num"] for r in rows] == [2, 0, 1, 1, 1, 4]
    assert rows[5]["minFDE2"] == pytest.approx((0.1 + 0.6 + 0.2 + 1.0) / 4) and rows[5]["fde_share"] == pytest.approx(1.0)
    total = 0.1 + 0.6 + 0.2 + 1.0
    np.testing.assert_allclose([rows[i]["minFDE2"] for i in (0, 2, 3, 4)], [0.35, 0.2, 1.0, 0.6])
    np.testing.assert_allclose([rows[i]["minADE2"] for i in (0, 2, 3, 4)], [0.35, 0.2, 1.0, 0.6])
    np.testing.assert_allclose([rows[i]["fde_share"] for i in (0, 2, 3, 4)], np.array([0.7, 0.2, 1.0, 0.6]) / total)
    assert sum(r["fde_share"] for r in rows[:4]) == pytest.approx(1.0)  # the speed bins partition the scene
    assert rows[0]["share"] == pytest.approx(0.5) and rows[4]["travel"] == pytest.approx(3.0)
    assert rows[1]["num"] == 0 and math.isnan(rows[1]["minFDE2"]) and rows[1]["fde_share"] == 0.0
    sgan = speed_breakdown(pset, scenes, edges=(0.2, 0.8, 1.5), protocol="sgan")
    assert [r["num"] for r in sgan] == [2, 0, 1, 0, 1, 3]  # the lone fast walker's window is dropped
    with pytest.raises(ValueError, match="increasing"):
        speed_breakdown(pset, scenes, edges=(0.8, 0.2))
    lone, lone_scenes = _fake_speeds([("w1", 2.0, 8.0, (1.0, 1.5))])
    with pytest.raises(ValueError, match="protocol 'sgan'"):
        speed_breakdown(lone, lone_scenes, protocol="sgan")


def test_best_worlds_by_hand():
    from imr.experiments.eth_metrics import best_worlds

    pset, scenes = _fake_speeds([("w0", 0.0, 0.1, (0.1, 0.5)), ("w0", 1.0, 4.0, (0.2, 0.3)),
                                 ("w0", 1.2, 4.0, (0.9, -0.4)), ("w1", 2.0, 8.0, (1.0, 1.5))])
    b = best_worlds(pset, scenes, (0.8, float("inf")))  # the three walkers, along +x, shifted in y
    assert b["num"] == 3
    np.testing.assert_allclose(b["wins"], [2 / 3, 1 / 3])
    assert b["along"] == pytest.approx(0.0) and b["across"] == pytest.approx((0.2 + 0.4 + 1.0) / 3)
    assert b["spread_along"] == pytest.approx(0.0)
    assert b["spread_across"] == pytest.approx((0.05 + 0.65 + 0.25) / 3)
    assert best_worlds(pset, scenes, (0.8, 1.5), protocol="sgan")["num"] == 2  # the lone fast one dropped
    with pytest.raises(ValueError, match="last observed speed"):
        best_worlds(pset, scenes, (5.0, 6.0))


def test_published_rows_parse_the_shared_readme(shared_data):
    from imr.experiments.eth import published_rows

    rows = published_rows(shared_data / "README.md")
    assert len(rows) == 5
    sgan = next(v for k, v in rows.items() if k.startswith("Social-GAN"))
    assert sgan["eth"] == (0.81, 1.52) and sgan["avg"] == (0.58, 1.18)
    for row in rows.values():  # every published average is the mean of its scenes (to the rounding)
        for i in (0, 1):
            assert abs(np.mean([row[s][i] for s in ("eth", "hotel", "univ", "zara1", "zara2")]) - row["avg"][i]) < 0.015
