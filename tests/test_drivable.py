"""Drivable-area compliance and path smoothness: hand-made polygons, a point-in-polygon
reference (matplotlib's Path) on the real AV2 maps, and the plausibility group of `evaluate`."""

from __future__ import annotations

import numpy as np
import pytest

from imr.evaluation.drivable import (
    MIN_RATIO_DISPLACEMENT_M, drivable_compliance, heading_change, inside_drivable_area, path_ratio,
)

SQUARE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0], [0.0, 0.0]])
# an L-shaped (concave) polygon, given open (not closed)
ELL = np.array([[20.0, 0.0], [30.0, 0.0], [30.0, 4.0], [24.0, 4.0], [24.0, 10.0], [20.0, 10.0]])


def test_points_inside_a_square_and_a_concave_polygon():
    pts = np.array([[5.0, 5.0], [-1.0, 5.0], [10.5, 5.0], [22.0, 8.0], [27.0, 8.0], [27.0, 2.0],
                    [15.0, 5.0]])
    assert inside_drivable_area(pts, [SQUARE, ELL]).tolist() == [
        True, False, False, True, False, True, False]
    assert not inside_drivable_area(pts, []).any()  # no drivable area: nothing inside
    assert inside_drivable_area(pts.reshape(7, 1, 2), [SQUARE]).shape == (7, 1)


def test_compliance_all_steps_and_end_point():
    # agent 0: world 0 inside throughout, world 1 leaves mid-way and comes back, world 2 ends off
    t = np.linspace(1.0, 9.0, 5)
    inside = np.stack([t, np.full(5, 5.0)], -1)
    excursion = inside.copy()
    excursion[2] = [5.0, 12.0]
    ends_off = inside.copy()
    ends_off[-1] = [11.0, 5.0]
    traj = np.stack([inside, excursion, ends_off])[None]  # [1, 3, 5, 2]
    ok, off = drivable_compliance(traj, [SQUARE])
    assert ok.tolist() == [[True, False, False]]
    assert off.tolist() == [[False, False, True]]
    # only valid steps are checked: hiding the off-road steps makes worlds 1 and 2 compliant
    valid = np.array([[True, True, False, True, False]])
    ok, off = drivable_compliance(traj, [SQUARE], valid)
    assert ok.tolist() == [[True, True, True]] and not off.any()


def test_path_ratio_straight_zigzag_and_still():
    start = np.zeros((3, 2))
    straight = np.stack([np.linspace(1, 20, 20), np.zeros(20)], -1)
    zigzag = straight.copy()
    zigzag[::2, 1] = 1.0  # 1 m side steps at every other step
    still = np.full((20, 2), 0.1)
    r = path_ratio(np.stack([straight, zigzag, still])[:, None], start)
    assert r[0, 0] == pytest.approx(1.0)
    expected = (np.hypot(1.0, 1.0) * 20) / 20.0  # every step 1 m forward and 1 m sideways
    assert r[1, 0] == pytest.approx(expected, rel=1e-2)
    assert np.isnan(r[2, 0]) and np.linalg.norm(still[-1]) < MIN_RATIO_DISPLACEMENT_M


def test_heading_change_tells_a_turn_from_a_wiggle():
    start = np.zeros((4, 2))
    straight = np.stack([np.linspace(1, 20, 20), np.zeros(20)], -1)
    zigzag = straight.copy()
    zigzag[::2, 1] = 1.0  # every step turns by 90 degrees (+45, -45, ...)
    phi = np.linspace(0, np.pi / 2, 21)[1:]  # a quarter circle of radius 20 m in 20 steps from (0, 0)
    arc = np.stack([20 * np.sin(phi), 20 * (1 - np.cos(phi))], -1)
    still = np.full((20, 2), 0.1)
    h = heading_change(np.stack([straight, zigzag, arc, still])[:, None], start)  # [4, 1]
    assert h[0, 0] == pytest.approx(0.0, abs=1e-9)
    assert h[1, 0] == pytest.approx(90.0)
    assert h[2, 0] == pytest.approx(90.0 / 20)  # the chord turns by the arc's step angle
    assert np.isnan(h[3, 0])
    # the same quarter circle has a path ratio well above 1: heading change is what tells them apart
    assert path_ratio(arc[None, None], start[:1])[0, 0] > 1.1
    # invariant to turning and moving the scene
    c, s_ = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, -s_], [s_, c]])
    moved = np.stack([straight, zigzag, arc, still]) @ rot.T + np.array([30.0, -12.0])
    h2 = heading_change(moved[:, None], start @ rot.T + np.array([30.0, -12.0]))
    np.testing.assert_allclose(h2, h, atol=1e-9)


def test_heading_change_skips_steps_too_short_to_have_a_direction():
    start = np.zeros((1, 2))
    x = np.linspace(1, 20, 20)
    traj = np.stack([x, np.zeros(20)], -1)
    traj[10:] -= [0.99, 0.0]  # step 10 moves 1 cm (no direction): pairs with it are left out
    traj[10:, 1] += 0.005  # and a 5 mm side step in it would read as a ~30-degree turn otherwise
    assert heading_change(traj[None, None], start)[0, 0] == pytest.approx(0.0, abs=1e-9)


def test_inside_matches_matplotlib_path_on_the_real_av2_maps(av2_dirs):
    from matplotlib.path import Path as MplPath

    from imr.data.av2 import read_scenario

    if not av2_dirs:
        pytest.skip("no AV2 scenario folders in the shared data")
    rng = np.random.default_rng(0)
    checked = 0
    for d in av2_dirs:
        scene = read_scenario(d)
        areas = scene.map.drivable_areas
        assert areas, f"{d}: the AV2 map has no drivable areas"
        allpts = np.concatenate(areas)
        lo, hi = allpts.min(0) - 5.0, allpts.max(0) + 5.0
        pts = rng.uniform(lo, hi, size=(4000, 2))
        # plus the agents' own positions: real points near lane boundaries
        pos = scene.agents.position[scene.agents.valid]
        pts = np.concatenate([pts, pos])
        ref = np.zeros(len(pts), dtype=bool)
        for a in areas:
            ref |= MplPath(a).contains_points(pts)
        ours = inside_drivable_area(pts, areas)
        # points within float rounding of an edge may fall either way in both tests
        assert (ours != ref).mean() < 1e-3, (d, int((ours != ref).sum()))
        assert 0.05 < ours.mean() < 0.95
        checked += 1
    assert checked >= 1


def test_evaluate_reports_plausibility_on_synthetic_folders(tmp_path):
    """Ground truth as predictions: its DAC equals the gt reference and its path ratio the gt's;
    a prediction thrown 500 m away is off the drivable area everywhere."""
    from imr.constants import SCORED_CATEGORIES
    from imr.data.synth import generate_dataset
    from imr.evaluation.evaluate import evaluate, load_ground_truth
    from imr.inference.predictions import PredictionSet, ScenePrediction

    generate_dataset(tmp_path / "raw", num=3, seed=0, progress=False)
    gt = list(load_ground_truth(tmp_path / "raw"))
    def pset(shift: float) -> PredictionSet:
        scenes = []
        for scene, _ in gt:
            h = scene.num_history
            idx = np.flatnonzero(np.isin(scene.agents.category, SCORED_CATEGORIES))
            fut = scene.agents.position[idx, h:][:, None] + shift  # [M, 1, T_f, 2]
            scenes.append(ScenePrediction(scene.scenario_id, scene.agents.track_id[idx].astype(object),
                                          scene.agents.category[idx], np.repeat(fut, 2, 1),
                                          np.array([0.5, 0.5]), np.full((len(idx), 2), 0.5)))
        return PredictionSet(scenes, num_worlds=2, num_future=gt[0][0].num_future)
    same = evaluate(pset(0.0), gt)["plausibility"]
    assert same["num_road_vehicles"] > 0
    assert same["dac"] == pytest.approx(same["gt_dac"]) and same["gt_dac"] > 0.8
    assert same["path_ratio"] == pytest.approx(same["gt_path_ratio"])
    assert same["heading_change"] == pytest.approx(same["gt_heading_change"]) and same["gt_heading_change"] > 0
    away = evaluate(pset(500.0), gt)["plausibility"]
    assert away["dac"] == 0.0 and away["offroad_end_weighted"] == pytest.approx(1.0)
