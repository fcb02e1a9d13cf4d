"""The oracle baseline (`imr predict --baseline oracle`): exact top-K joint combinations, the
limit it reaches on synthetic data, and clear errors on data without route sidecars."""

from __future__ import annotations

import itertools
import subprocess
import sys

import numpy as np
import pytest

from imr.inference.oracle import MissingSidecarError, predict_oracle, top_joint_combinations


def test_top_joint_combinations_by_hand_and_by_brute_force():
    choices, p = top_joint_combinations([np.array([0.7, 0.3]), np.array([0.6, 0.4])], 3)
    assert choices.tolist() == [[0, 0], [0, 1], [1, 0]]
    np.testing.assert_allclose(p, [0.42, 0.28, 0.18])
    rng = np.random.default_rng(0)
    for _ in range(20):
        probs = [rng.dirichlet(np.ones(rng.integers(1, 4))) for _ in range(rng.integers(1, 5))]
        k = int(rng.integers(1, 8))
        choices, p = top_joint_combinations(probs, k)
        every = sorted((float(np.prod([q[i] for q, i in zip(probs, c)])) for c in
                        itertools.product(*[range(len(q)) for q in probs])), reverse=True)
        np.testing.assert_allclose(p, every[:k])
        np.testing.assert_allclose(p, [np.prod([q[i] for q, i in zip(probs, c)]) for c in choices])
    c, p = top_joint_combinations([], 6)  # no agent with alternatives: one empty combination
    assert c.shape == (1, 0) and p.tolist() == [1.0]


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    from imr.data.synth import generate_dataset

    raw = tmp_path_factory.mktemp("oracle") / "raw"
    generate_dataset(raw, num=4, seed=0, progress=False)
    return raw


def test_oracle_reaches_the_ground_truth_on_synthetic_data(synth, tmp_path):
    from imr.evaluation.evaluate import evaluate, load_ground_truth
    from imr.inference.predict import open_scenes
    from imr.inference.predictions import read_predictions

    single = predict_oracle(open_scenes(synth), tmp_path / "single.parquet", 6, "single")
    multi = predict_oracle(open_scenes(synth), tmp_path / "multi.parquet", 6, "multi")
    assert read_predictions(tmp_path / "multi.parquet").num_worlds == 6
    m_single = evaluate(single, load_ground_truth(synth))
    m_multi = evaluate(multi, load_ground_truth(synth))
    # the taken route is one of the focal agent's alternatives: best of 6 is the sensor noise
    assert m_single["single"]["minFDE6"] < 0.1
    assert m_single["synthetic"]["mode_coverage"] == pytest.approx(1.0)
    # joint: the 6 most probable combinations; the top-1 world is the most probable one
    assert m_multi["multi"]["avgMinFDE6"] <= m_multi["multi"]["avgMinFDE1"]
    for s in multi:
        assert np.all(np.diff(s.world_probability) <= 1e-12)  # most probable first


def test_oracle_refuses_data_without_sidecars(synth, tmp_path, av2_dirs):
    from imr.inference.predict import open_scenes

    if av2_dirs:
        with pytest.raises(MissingSidecarError, match="routes_.*imr synth"):
            predict_oracle(open_scenes(av2_dirs[0]), None)
    from imr.data.cache import prep

    prep("synth", synth, tmp_path / "cache", workers=1, progress=False)
    with pytest.raises(MissingSidecarError, match="not its `imr prep` cache"):
        predict_oracle(open_scenes(tmp_path / "cache"), None)
    r = subprocess.run([sys.executable, "-m", "imr.cli", "predict", "--baseline", "oracle",
                        "--data", str(tmp_path / "cache"), "--out", str(tmp_path / "o.parquet")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "imr prep" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o.parquet").exists()
