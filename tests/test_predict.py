"""`imr.inference.predict`: batching, early exit, per-iteration files, data sources, the CLI with weights."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from imr.inference.baselines import Baseline
from imr.cli import main
from imr.config import to_dict
from imr.constants import AV2_NUM_HISTORY, TrackCategory
from imr.data.scene import Agents, MapFeatures, Scene
from imr.model.config import ModelConfig
from imr.model.imr import IMR
from imr.inference.predict import PredictError, iteration_path, open_scenes, predict
from imr.inference.predictions import read_predictions
from imr.training.model_size import TINY_MODEL

T_F = 12  # a short horizon keeps the tiny model fast


def tiny_model(num_iterations: int = 3) -> IMR:
    cfg = ModelConfig(**TINY_MODEL.fields() | dict(
        num_future=T_F, num_iterations=num_iterations, pl2pl_neighbors=4, pl2a_neighbors=4, a2a_neighbors=4,
        pl2m_neighbors=4, a2m_neighbors=4, dropout=0.0))
    torch.manual_seed(0)
    return IMR(cfg).eval()


def moving_scene(sid: str, num_agents: int, seed: int) -> Scene:
    """Map-less scene of agents on gentle arcs, far from the city origin."""
    rng = np.random.default_rng(seed)
    T = AV2_NUM_HISTORY + T_F
    t = np.arange(T) * 0.1
    yaw = rng.uniform(-math.pi, math.pi, (num_agents, 1)) + 0.05 * t  # [A, T]
    speed = rng.uniform(1, 10, (num_agents, 1))
    v = np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], -1)  # [A, T, 2]
    pos = rng.uniform(-5000, 5000, (num_agents, 1, 2)) + np.cumsum(v * 0.1, axis=1)
    cat = np.full(num_agents, int(TrackCategory.SCORED_TRACK), np.int64)
    cat[0] = int(TrackCategory.FOCAL_TRACK)
    pos[:, :, :] += np.arange(num_agents)[:, None, None] * 8.0
    agents = Agents(np.array([f"a{i}" for i in range(num_agents)], object), np.zeros(num_agents, np.int64), cat,
                    pos, yaw, v, np.ones((num_agents, T), bool))
    return Scene(sid, "synthetic", agents, MapFeatures.empty(), 0, -1, AV2_NUM_HISTORY)


@pytest.fixture(scope="module")
def scenes():
    return [moving_scene(f"s{i}", 2 + 2 * i, seed=i) for i in range(2)]


def test_predict_writes_one_forward_and_is_batch_size_invariant(scenes, tmp_path):
    model = tiny_model()
    pset = predict(model, scenes, tmp_path / "p.parquet", batch_size=2, progress=False)  # one forward of both
    assert pset.iteration == 2 and pset.num_future == T_F and pset.scenario_ids == ["s0", "s1"]
    back = read_predictions(tmp_path / "p.parquet")
    assert back.iteration == 2 and back.scenario_ids == pset.scenario_ids
    one = predict(model, scenes, None, batch_size=1, progress=False)  # padding differs: 2 vs 4 agents
    for a, b, c in zip(back, one, pset):
        assert list(a.track_id) == list(b.track_id) == [f"a{i}" for i in range(a.num_agents)]
        np.testing.assert_array_equal(a.trajectory, c.trajectory)
        np.testing.assert_allclose(b.trajectory, a.trajectory, atol=1e-3)  # padding must not leak between scenes
        np.testing.assert_allclose(b.world_probability, a.world_probability, atol=1e-5)
        np.testing.assert_allclose(b.mode_probability, a.mode_probability, atol=1e-5)


def test_early_exit_and_per_iteration_files(scenes, tmp_path):
    model = tiny_model(num_iterations=3)
    out = tmp_path / "pred.parquet"
    pset = predict(model, scenes, out, batch_size=3, iterations=2, all_iterations=True, progress=False)
    assert pset.iteration == 1
    files = sorted(p.name for p in tmp_path.glob("pred.iter*.parquet"))
    assert files == ["pred.iter0.parquet", "pred.iter1.parquet"]
    assert iteration_path(out, 1).name == "pred.iter1.parquet"
    it0, it1 = read_predictions(iteration_path(out, 0)), read_predictions(iteration_path(out, 1))
    assert (it0.iteration, it1.iteration) == (0, 1)
    final = read_predictions(out)
    for f, i in zip(final, it1):
        np.testing.assert_array_equal(f.trajectory, i.trajectory)
    assert any(not np.allclose(a.trajectory, b.trajectory) for a, b in zip(it0, it1))  # iterations differ
    with pytest.raises(ValueError, match="iterations"):
        predict(model, scenes, None, iterations=4, progress=False)


def test_predict_reads_cache_and_scenario_folders_alike(av2_dirs, tmp_path):
    from imr.data.cache import prep

    train = av2_dirs[0].parent
    prep("av2", train, tmp_path / "cache", workers=1, progress=False)
    model = Baseline("cv_multi", 60)
    a = predict(model, train, None, progress=False)
    b = predict(model, tmp_path / "cache", None, progress=False)
    c = predict(model, av2_dirs[0], None, progress=False)  # one scenario folder
    assert a.scenario_ids == b.scenario_ids and c.scenario_ids == [av2_dirs[0].name]
    for x, y in zip(a, b):
        assert list(x.track_id) == list(y.track_id)
        np.testing.assert_allclose(x.trajectory, y.trajectory, atol=1e-6)
    assert len(open_scenes(train)) == len(a)
    assert predict(model, train, None, limit=1, progress=False).scenario_ids == a.scenario_ids[:1]


def test_predict_refuses_bad_data(tmp_path):
    with pytest.raises(FileNotFoundError):
        open_scenes(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(PredictError, match="no scenario folders"):
        open_scenes(tmp_path / "empty")
    (tmp_path / "f.txt").write_text("x")
    with pytest.raises(PredictError, match="is a file"):
        open_scenes(tmp_path / "f.txt")
    with pytest.raises(PredictError, match="batch_size"):
        predict(Baseline("constant_velocity", 60), [], None, batch_size=0)


def test_cli_predict_with_exported_weights(av2_dirs, tmp_path):
    """``imr predict --ckpt W.safetensors`` loads the weights and records the iteration used."""
    from safetensors.torch import save_file

    cfg = to_dict(tiny_model(num_iterations=1).cfg) | {"num_future": 60}  # AV2 horizon for the real scenes
    model = IMR(ModelConfig(**cfg)).eval()
    weights = tmp_path / "w.safetensors"
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(weights))
    (tmp_path / "w.json").write_text(json.dumps({"model": cfg}))
    out = tmp_path / "p.parquet"
    rc = main(["predict", "--ckpt", str(weights), "--data", str(av2_dirs[0]), "--out", str(out), "--iterations", "1",
               "--device", "cpu", "--no-progress"])
    assert rc == 0
    pset = read_predictions(out)
    assert pset.iteration == 0 and pset.num_worlds == 6 and pset.num_future == 60 and "w.safetensors" in pset.source


def test_mirror_views_of_a_reflection_equivariant_model_agree_and_of_imr_do_not(scenes):
    # constant velocity commutes with a reflection: its predictions on the mirror images, reflected
    # back, are its plain predictions (frames, angles and the reflection back all agree)
    base = Baseline("constant_velocity", T_F, 1, 0.1)
    plain, mirrored = predict(base, scenes, progress=False), predict(base, scenes, progress=False, mirror=True)
    assert mirrored.scenario_ids == plain.scenario_ids and mirrored.source.endswith("[mirror]")
    for a, b in zip(plain.scenes, mirrored.scenes):
        np.testing.assert_allclose(b.trajectory, a.trajectory, atol=1e-6, rtol=0)
        assert list(b.track_id) == list(a.track_id)
    # the encoder sees relative angles change sign, so IMR's second view is another prediction
    model = tiny_model()
    plain, mirrored = predict(model, scenes, progress=False), predict(model, scenes, progress=False, mirror=True)
    diff = max(np.abs(a.trajectory - b.trajectory).max() for a, b in zip(plain.scenes, mirrored.scenes))
    assert diff > 1e-3 and all(np.isfinite(s.trajectory).all() for s in mirrored.scenes)
    # ... but near its plain one: both are predictions of the same scenes (metres off, not kilometres)
    assert diff < 100.0
    assert len(predict(model, scenes, progress=False, mirror=True, limit=1)) == 1


def test_cli_predict_mirror(av2_dirs, tmp_path):
    """``imr predict --mirror``: constant velocity's mirror view is its plain one; the oracle refuses."""
    args = ["predict", "--baseline", "constant_velocity", "--num-modes", "1", "--data", str(av2_dirs[0]), "--no-progress"]
    assert main(args + ["--out", str(tmp_path / "p.parquet")]) == 0
    assert main(args + ["--out", str(tmp_path / "m.parquet"), "--mirror"]) == 0
    plain, mirrored = read_predictions(tmp_path / "p.parquet"), read_predictions(tmp_path / "m.parquet")
    assert mirrored.source.endswith("[mirror]") and mirrored.scenario_ids == plain.scenario_ids
    # AV2 city coordinates are kilometres from the origin: the reflection back must be exact to float64
    np.testing.assert_allclose(mirrored.scenes[0].trajectory, plain.scenes[0].trajectory, atol=1e-6, rtol=0)
    oracle = ["predict", "--baseline", "oracle", "--data", str(av2_dirs[0]), "--out", str(tmp_path / "o.parquet")]
    assert main(oracle + ["--mirror"]) == 2 and not (tmp_path / "o.parquet").exists()
