"""AV2 submission files: round trip through the official reader, and every refusal."""

from __future__ import annotations

import numpy as np
import pytest

from imr.data.scene import Agents, MapFeatures, Scene
from imr.inference.predictions import PredictionSet, ScenePrediction
from imr.inference.submission import SubmissionError, check_with_av2, required_tracks, write_submission

pytest.importorskip("av2.datasets.motion_forecasting.eval.submission")

T = 60
pytestmark = pytest.mark.filterwarnings("ignore:The inplace keyword")  # inside av2's own reader


def _pset(rng, num_scenes=5, K=6, tie_scene=True) -> PredictionSet:
    scenes = []
    for s in range(num_scenes):
        A = int(rng.integers(2, 6))
        cat = np.array([3] + [int(c) for c in rng.integers(0, 3, A - 1)])
        cat[1] = 2
        w = rng.random(K) if not (tie_scene and s % 3 == 0) else np.ones(K)  # every third scene: worlds tie
        m = rng.random((A, K))
        scenes.append(ScenePrediction(
            f"scene-{s}", np.array([f"{100 + a}" for a in range(A)], object), cat,
            rng.normal(size=(A, K, T, 2)) * 30 + 5000.0, w / w.sum(), m / m.sum(-1, keepdims=True)))
    return PredictionSet(scenes, num_worlds=K, num_future=T)


def _assert_aligned(sub, pset, benchmark):
    assert set(sub.predictions) == set(pset.scenario_ids)
    for s in pset:
        probs, trajs = sub.predictions[s.scenario_id]
        want = np.isin(s.category, [2, 3]) if benchmark == "multi" else s.category == 3
        assert sorted(trajs) == sorted(s.track_id[want])
        for tid, got in trajs.items():
            (a,) = s.agent_index([tid])
            p = s.world_probability if benchmark == "multi" else s.mode_probability[a]
            np.testing.assert_allclose(probs, np.sort(p)[::-1], atol=1e-8)
            # each submitted world k must be one of this track's predictions with probability probs[k]
            for k in range(len(probs)):
                j = np.flatnonzero(np.abs(p - probs[k]) < 1e-8)
                assert any(np.allclose(got[k], s.trajectory[a, jj]) for jj in j)
        if benchmark == "multi":  # worlds aligned: world k of every track comes from the same source world
            src = [[int(np.flatnonzero([np.allclose(got[k], s.trajectory[s.agent_index([t])[0], j]) for j in range(len(probs))])[0])
                    for k in range(len(probs))] for t, got in trajs.items()]
            assert all(x == src[0] for x in src)


def test_multi_round_trip_through_av2(tmp_path):
    # 30 scenes: enough rows for the official reader's unstable sort to scramble tied worlds
    pset = _pset(np.random.default_rng(0), num_scenes=30)
    path = write_submission(pset, "multi", tmp_path / "sub.parquet")
    _assert_aligned(check_with_av2(path), pset, "multi")
    assert not list(tmp_path.glob("*.tmp"))


def test_single_round_trip_through_av2(tmp_path):
    pset = _pset(np.random.default_rng(1))
    path = write_submission(pset, "single", tmp_path / "sub.parquet")
    _assert_aligned(check_with_av2(path), pset, "single")


def test_tiny_float_error_is_renormalised(tmp_path):
    pset = _pset(np.random.default_rng(2), tie_scene=False)
    pset.scenes[0].world_probability = pset.scenes[0].world_probability * (1 + 5e-4)
    path = write_submission(pset, "multi", tmp_path / "sub.parquet")
    probs, _ = check_with_av2(path).predictions["scene-0"]
    assert probs.sum() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize(
    "breakage, match",
    [
        (lambda p: p.scenes[1].trajectory.__setitem__((0, 2, 5, 1), np.inf), "scene-1.*NaN or inf"),
        (lambda p: setattr(p.scenes[2], "world_probability", p.scenes[2].world_probability * 1.01), "scene-2.*sum to"),
        (lambda p: setattr(p.scenes[0], "world_probability", np.array([1.2, -0.2, 0, 0, 0, 0])), "scene-0.*>= 0"),
    ],
)
def test_refusals(tmp_path, breakage, match):
    pset = _pset(np.random.default_rng(3))
    breakage(pset)
    with pytest.raises(SubmissionError, match=match):
        write_submission(pset, "multi", tmp_path / "sub.parquet")
    assert not (tmp_path / "sub.parquet").exists()


def test_refuses_more_than_six_worlds_and_other_horizons(tmp_path):
    with pytest.raises(SubmissionError, match="at most 6"):
        write_submission(_pset(np.random.default_rng(4), K=7), "multi", tmp_path / "s.parquet")
    p = _pset(np.random.default_rng(4))
    p.num_future = 30
    with pytest.raises(SubmissionError, match="expects 60"):
        write_submission(p, "single", tmp_path / "s.parquet")


def test_required_tracks_and_scenes(tmp_path):
    pset = _pset(np.random.default_rng(5))
    required = {s.scenario_id: list(s.track_id[np.isin(s.category, [2, 3])]) for s in pset}
    write_submission(pset, "multi", tmp_path / "ok.parquet", required=required)
    required["scene-3"] = required["scene-3"] + ["999"]
    with pytest.raises(SubmissionError, match=r"scene-3.*\['999'\] have no prediction"):
        write_submission(pset, "multi", tmp_path / "s.parquet", required=required)
    del required["scene-3"]
    with pytest.raises(SubmissionError, match="not in the split"):
        write_submission(pset, "multi", tmp_path / "s.parquet", required=required)
    # from Scenes: the categories of the ground truth decide, not those in the predictions
    s0 = pset.scenes[0]
    A = s0.num_agents
    agents = Agents(s0.track_id.copy(), np.zeros(A, np.int64), np.full(A, 2), np.zeros((A, 50, 2)),
                    np.zeros((A, 50)), np.zeros((A, 50, 2)), np.ones((A, 50), bool))
    agents.category[0] = 3
    scene = Scene("scene-0", "x", agents, MapFeatures.empty(), focal_index=0, av_index=-1, num_history=50)
    assert required_tracks([scene], "single") == {"scene-0": [s0.track_id[0]]}
    one = PredictionSet([s0], 6, T)
    sub = check_with_av2(write_submission(one, "multi", tmp_path / "s0.parquet", scenes=[scene]))
    assert sorted(sub.predictions["scene-0"][1]) == sorted(s0.track_id)


def test_real_test_split_scene(shared_data, tmp_path):
    from imr.data.av2 import read_scenario

    (folder,) = sorted((shared_data / "av2" / "test").iterdir())
    scene = read_scenario(folder)
    A = scene.agents.num_agents
    last = scene.agents.position[:, -1]  # [A, 2] constant-position guess
    traj = np.repeat(np.repeat(last[:, None, None], T, 2), 6, 1) + np.arange(6)[None, :, None, None]
    w = np.array([0.3, 0.2, 0.2, 0.1, 0.1, 0.1])
    pset = PredictionSet([ScenePrediction(scene.scenario_id, scene.agents.track_id.copy(), scene.agents.category.copy(),
                                          traj, w, np.tile(w, (A, 1)))], 6, T)
    for benchmark in ("multi", "single"):
        sub = check_with_av2(write_submission(pset, benchmark, tmp_path / f"{benchmark}.parquet", scenes=[scene]))
        probs, trajs = sub.predictions[scene.scenario_id]
        assert sorted(trajs) == sorted(required_tracks([scene], benchmark)[scene.scenario_id])
        for tid, got in trajs.items():  # world order follows the probabilities (ties untied, stable)
            (a,) = pset.scenes[0].agent_index([tid])
            np.testing.assert_allclose(got, traj[a], atol=1e-12)
    assert 1 <= len(required_tracks([scene], "multi")[scene.scenario_id]) < A
