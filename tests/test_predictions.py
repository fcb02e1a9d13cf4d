"""The prediction file: round trip, clear refusals, and the agent-frame -> global conversion."""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from batch_factory import stub_batch

from imr.batch import Prediction
from imr.inference.predictions import (
    PredictionFormatError,
    PredictionSet,
    ScenePrediction,
    from_model_output,
    read_predictions,
    write_predictions,
)


def random_pset(rng: np.random.Generator, num_scenes=4, K=6, T=60) -> PredictionSet:
    scenes = []
    for s in range(num_scenes):
        A = int(rng.integers(1, 5))
        w = rng.random(K)
        m = rng.random((A, K))
        scenes.append(
            ScenePrediction(
                scenario_id=f"scene-{s}",
                track_id=np.array([f"t{s}_{a}" for a in range(A)], dtype=object),
                category=rng.integers(0, 4, A),
                trajectory=rng.normal(size=(A, K, T, 2)) * 50 + 1000.0,
                world_probability=w / w.sum(),
                mode_probability=m / m.sum(-1, keepdims=True),
            )
        )
    return PredictionSet(scenes, num_worlds=K, num_future=T, iteration=3, source="ckpt/epoch=1.ckpt")


def test_round_trip_is_exact(tmp_path, monkeypatch):
    monkeypatch.setattr("imr.inference.predictions._SCENES_PER_ROW_GROUP", 3)  # several row groups
    pset = random_pset(np.random.default_rng(0), num_scenes=7)
    path = write_predictions(pset, tmp_path / "p.parquet")
    back = read_predictions(path)
    assert (back.num_worlds, back.num_future, back.iteration, back.source) == (6, 60, 3, "ckpt/epoch=1.ckpt")
    assert back.scenario_ids == pset.scenario_ids
    for a, b in zip(pset, back):
        assert list(a.track_id) == list(b.track_id)
        np.testing.assert_array_equal(a.category, b.category)
        np.testing.assert_array_equal(a.trajectory, b.trajectory)
        np.testing.assert_array_equal(a.world_probability, b.world_probability)
        np.testing.assert_array_equal(a.mode_probability, b.mode_probability)
    assert not list(tmp_path.glob("*.tmp"))  # atomic write leaves no temp file
    assert pq.ParquetFile(path).num_row_groups == 3
    empty = read_predictions(write_predictions(PredictionSet([], 6, 60), tmp_path / "e.parquet"))
    assert len(empty) == 0 and empty.num_worlds == 6


def test_rows_of_a_scene_need_not_be_contiguous(tmp_path):
    pset = random_pset(np.random.default_rng(1), num_scenes=3)
    path = write_predictions(pset, tmp_path / "p.parquet")
    table = pq.read_table(path)
    perm = np.random.default_rng(2).permutation(table.num_rows)
    pq.write_table(table.take(pa.array(perm)), path)
    back = read_predictions(path)
    for s in pset:
        b = back.scene(s.scenario_id)
        idx = b.agent_index(s.track_id)
        np.testing.assert_array_equal(b.trajectory[idx], s.trajectory)


def test_missing_file_and_not_parquet(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.parquet"):
        read_predictions(tmp_path / "nope.parquet")
    bad = tmp_path / "bad.parquet"
    bad.write_text("hello")
    with pytest.raises(PredictionFormatError, match="bad.parquet.*parquet"):
        read_predictions(bad)


def test_foreign_parquet_and_missing_column(tmp_path):
    other = tmp_path / "other.parquet"
    pq.write_table(pa.table({"x": [1, 2]}), other)
    with pytest.raises(PredictionFormatError, match="not an IMR prediction file"):
        read_predictions(other)
    path = write_predictions(random_pset(np.random.default_rng(3)), tmp_path / "p.parquet")
    table = pq.read_table(path)
    pq.write_table(table.drop_columns(["mode_probability"]).replace_schema_metadata(table.schema.metadata), path)
    with pytest.raises(PredictionFormatError, match="missing columns.*mode_probability"):
        read_predictions(path)


def test_inconsistent_K_in_metadata(tmp_path):
    path = write_predictions(random_pset(np.random.default_rng(4)), tmp_path / "p.parquet")
    table = pq.read_table(path)
    meta = dict(table.schema.metadata)
    meta[b"imr.num_worlds"] = b"5"
    pq.write_table(table.replace_schema_metadata(meta), path)
    with pytest.raises(PredictionFormatError, match="K=5"):
        read_predictions(path)


def test_refuses_unnormalised_probabilities(tmp_path):
    pset = random_pset(np.random.default_rng(5))
    pset.scenes[1].mode_probability = pset.scenes[1].mode_probability * 1.1
    with pytest.raises(PredictionFormatError, match="scene-1: mode_probability.*sum to"):
        write_predictions(pset, tmp_path / "p.parquet")
    assert not (tmp_path / "p.parquet").exists()
    pset = random_pset(np.random.default_rng(5))
    pset.scenes[0].trajectory[0, 0, 0, 0] = np.nan
    with pytest.raises(PredictionFormatError, match="NaN"):
        write_predictions(pset, tmp_path / "p.parquet")


def _batch(origin, theta, predict, T_f=3):
    """A stub Batch with these agent frames and predict mask (what `from_model_output` reads)."""
    b, a = predict.shape
    return stub_batch(torch.zeros(b, a, T_f, 2), predict_mask=predict, agent_origin=origin,
                      agent_theta=theta)


def test_from_model_output_hand_case():
    # agent at (1000, 2000) heading +90 deg: local (1, 0) is global (1000, 2001), local (0, 2) is (998, 2000)
    origin = torch.tensor([[[1000.0, 2000.0], [0.0, 0.0], [5.0, 5.0]]], dtype=torch.float64)
    theta = torch.tensor([[math.pi / 2, 0.0, 0.0]], dtype=torch.float64)
    predict = torch.tensor([[True, False, True]])
    I, K, T_f = 2, 2, 3
    loc = torch.zeros(I, 1, 3, K, T_f, 2)
    loc[-1, 0, 0, 0, :, 0] = 1.0
    loc[-1, 0, 0, 1, :, 1] = 2.0
    pred = Prediction(loc=loc, scale=torch.ones_like(loc), world_logits=torch.tensor([[0.0, math.log(3.0)]]),
                      mode_logits=torch.zeros(1, 3, K))
    pset = from_model_output(_batch(origin, theta, predict), pred)
    (s,) = pset.scenes
    assert list(s.track_id) == ["0", "2"] and pset.iteration == 1
    np.testing.assert_allclose(s.trajectory[0, 0], [[1000.0, 2001.0]] * 3, atol=1e-12)
    np.testing.assert_allclose(s.trajectory[0, 1], [[998.0, 2000.0]] * 3, atol=1e-12)
    np.testing.assert_allclose(s.trajectory[1], 5.0)  # zero offset -> the agent's origin
    np.testing.assert_allclose(s.world_probability, [0.25, 0.75])
    np.testing.assert_allclose(s.mode_probability, 0.5)
    pset.validate()


def test_from_model_output_picks_the_iteration_and_drops_empty_scenes():
    origin = torch.zeros(2, 3, 2, dtype=torch.float64)
    theta = torch.zeros(2, 3, dtype=torch.float64)
    predict = torch.tensor([[True, True, True], [False, False, False]])
    loc = torch.arange(3.0)[:, None, None, None, None, None].expand(3, 2, 3, 2, 3, 2).clone()
    pred = Prediction(loc=loc, scale=torch.ones_like(loc), world_logits=torch.zeros(2, 2),
                      mode_logits=torch.zeros(2, 3, 2))
    pset = from_model_output(_batch(origin, theta, predict), pred, iteration=0)
    assert pset.scenario_ids == ["s0"] and pset.iteration == 0
    np.testing.assert_array_equal(pset.scenes[0].trajectory, 0.0)
    with pytest.raises(IndexError, match="3 decoder iterations"):
        from_model_output(_batch(origin, theta, predict), pred, iteration=3)
