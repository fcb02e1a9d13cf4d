"""`imr experiment`: seed aggregation by hand, ETH/UCY per-pedestrian metrics by hand, the
published-rows parser, and every experiment end to end at budget ``tiny`` (with reuse)."""

from __future__ import annotations

import json
import math
import time
from types import SimpleNamespace

import numpy as np
import pytest

from imr.experiments.tables import aggregate, cell, markdown_table, mean_std

# --- tables -------------------------------------------------------------------------------


def test_mean_std_is_sample_std_over_finite_values():
    s = mean_std([1.0, 2.0, 6.0, float("nan")])
    assert s["n"] == 3
    assert s["mean"] == pytest.approx(3.0)
    assert s["std"] == pytest.approx(math.sqrt(((1 - 3) ** 2 + (2 - 3) ** 2 + (6 - 3) ** 2) / 2))
    one = mean_std([4.0])
    assert one["mean"] == 4.0 and math.isnan(one["std"])
    assert mean_std([])["n"] == 0


def test_aggregate_fake_seed_jsons(tmp_path):
    runs = [{"multi": {"avgMinFDE6": 1.0, "num_scenes": 10}, "single": {"minFDE6": 2.0}},
            {"multi": {"avgMinFDE6": 3.0, "num_scenes": 10}, "single": {"minFDE6": 2.0}},
            {"multi": {"avgMinFDE6": 5.0, "num_scenes": 10}}]
    for i, r in enumerate(runs):  # as the runner caches them
        (tmp_path / f"{i}.json").write_text(json.dumps(r))
    agg = aggregate(json.loads((tmp_path / f"{i}.json").read_text()) for i in range(3))
    assert agg["multi/avgMinFDE6"]["mean"] == pytest.approx(3.0)
    assert agg["multi/avgMinFDE6"]["std"] == pytest.approx(2.0)  # sqrt((4 + 0 + 4) / 2)
    assert agg["single/minFDE6"]["n"] == 2 and agg["single/minFDE6"]["std"] == pytest.approx(0.0)
    assert agg["multi/avgMinFDE6"]["values"] == [1.0, 3.0, 5.0]
    assert cell(agg["multi/avgMinFDE6"]) == "3.000 ± 2.000"


def test_markdown_table_rows_columns_and_missing_cells():
    rows = {"a": aggregate([{"multi": {"x": 1.0}}, {"multi": {"x": 2.0}}]), "b": aggregate([{"multi": {"y": 0.5}}])}
    text = markdown_table(rows, ["multi/x", "multi/y"]).splitlines()
    assert text[0] == "| | x | y |"
    assert text[2].startswith("| a | 1.500 ± 0.707 | — |")
    assert text[3] == "| b | — | 0.500 |"


# --- ETH/UCY ------------------------------------------------------------------------------


def _fake_eth(offset: float):
    """One window, two pedestrians walking along x; worlds: exact, and shifted by ``offset`` in y."""
    from imr.constants import TrackCategory

    T_h, T = 8, 12
    t = np.arange(T_h + T, dtype=np.float64)
    pos = np.stack([np.stack([t, np.zeros_like(t)], -1), np.stack([t, np.full_like(t, 5.0)], -1)])  # [2, 20, 2]
    agents = SimpleNamespace(position=pos, valid=np.ones((2, T_h + T), bool), track_id=np.array(["p0", "p1"], object),
                             category=np.full(2, int(TrackCategory.SCORED_TRACK)))
    scene = SimpleNamespace(scenario_id="w0", num_history=T_h, agents=agents)
    fut = pos[:, T_h:]  # [2, 12, 2]
    traj = np.stack([fut + [0.0, offset], fut], 1)  # [2, K=2, 12, 2]: world 1 is exact
    pred = SimpleNamespace(trajectory=traj, mode_probability=np.array([[0.75, 0.25], [0.75, 0.25]]),
                           agent_index=lambda ids: np.array([0 if i == "p0" else 1 for i in ids]))
    pset = SimpleNamespace(num_future=T, scene=lambda sid: pred)
    return pset, [scene]


def test_pedestrian_metrics_by_hand():
    from imr.experiments.eth import pedestrian_metrics

    pset, scenes = _fake_eth(offset=3.0)
    m = pedestrian_metrics(pset, scenes)
    assert m["num_pedestrians"] == 2 and m["num_worlds"] == 2
    assert m["minADE2"] == pytest.approx(0.0) and m["minFDE2"] == pytest.approx(0.0)
    assert m["minFDE1"] == pytest.approx(3.0)  # the most likely world is the shifted one
    assert m["brier-minFDE2"] == pytest.approx((1 - 0.25) ** 2)


def test_published_rows_parse_the_shared_readme(shared_data):
    from imr.experiments.eth import published_rows

    rows = published_rows(shared_data / "README.md")
    assert len(rows) == 5
    sgan = next(v for k, v in rows.items() if k.startswith("Social-GAN"))
    assert sgan["eth"] == (0.81, 1.52) and sgan["avg"] == (0.58, 1.18)
    for row in rows.values():  # every published average is the mean of its scenes (to the rounding)
        for i in (0, 1):
            assert abs(np.mean([row[s][i] for s in ("eth", "hotel", "univ", "zara1", "zara2")]) - row["avg"][i]) < 0.015


# --- end to end (budget tiny) -------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory, shared_data):
    from imr.experiments import EXPERIMENTS, run_experiment

    out = tmp_path_factory.mktemp("experiments")
    reports = {name: run_experiment(name, out, "tiny", log=open(out / f"{name}.log", "w")) for name in EXPERIMENTS}
    return out, reports


def _results(out, name) -> dict:
    return json.loads((out / name / "results.json").read_text())


def test_loss_ablation_table_and_figure(tiny_runs):
    out, reports = tiny_runs
    md = reports["loss_ablation"].read_text()
    for row in ("IMR, L_mode", "IMR, L_world", "IMR, L_mode_world", "constant velocity (K=1)"):
        assert f"| {row} |" in md
    for col in ("avgBrierMinFDE6", "actorCR6", "minFDE6", "brier-minFDE6", "MR1", "coverage", "collision rate"):
        assert col in md
    r = _results(out, "loss_ablation")
    assert set(r["per_seed"]) == {"mode", "world", "mode_world"}
    row = r["rows"]["IMR, L_mode_world"]["multi/avgMinFDE6"]
    assert row["mean"] == pytest.approx(np.mean([s["multi"]["avgMinFDE6"] for s in r["per_seed"]["mode_world"]]))
    assert (out / "loss_ablation" / "loss_ablation_scenes.png").stat().st_size > 10_000
    assert "imr experiment loss_ablation" in md and "usable cores" in md


def test_decoder_ablation_sweep_and_shared_run(tiny_runs):
    out, reports = tiny_runs
    r = _results(out, "decoder_ablation")
    assert {"IMR, iterative decoder", "IMR, propose_refine decoder",
            "IMR, iterative decoder, 3-step trajectory tokens"} <= set(r["rows"])
    assert {x["decoder"] for x in r["iterations"]} == {"iterative", "propose_refine", "iterative_patch3"}
    its = [x["iterations"] for x in r["iterations"] if x["decoder"] == "iterative"]
    assert its == list(range(1, len(its) + 1)) and len(its) >= 2
    assert all(x["latency_ms"] > 0 for x in r["iterations"])
    # the iterative run is the loss ablation's mode_world run (same config, trained once)
    la = _results(out, "loss_ablation")
    assert r["per_seed"]["iterative"][0]["multi"] == la["per_seed"]["mode_world"][0]["multi"]
    assert (out / "decoder_ablation" / "decoder_iterations.png").is_file()


def test_ensemble_rows(tiny_runs):
    out, reports = tiny_runs
    r = _results(out, "ensemble")
    assert len(r["members"]) >= 2
    names = list(r["rows"])
    assert any(n.startswith("ensemble of") for n in names) and any(n.startswith("best member") for n in names)
    best = min(m["multi"]["avgBrierMinFDE6"] for m in r["members"])
    best_row = next(v for k, v in r["rows"].items() if k.startswith("best member"))
    assert best_row["multi/avgBrierMinFDE6"]["mean"] == pytest.approx(best)


def test_anchor_ablation_rows_and_shared_default_run(tiny_runs):
    out, reports = tiny_runs
    r = _results(out, "anchor_ablation")
    assert set(r["per_seed"]) == {"none", "kinematic"}
    assert "| IMR, anchor=none (paper form) |" in reports["anchor_ablation"].read_text()
    # the kinematic run is the shared IMR default (trained once for every experiment)
    la = _results(out, "loss_ablation")
    assert r["per_seed"]["kinematic"][0]["multi"] == la["per_seed"]["mode_world"][0]["multi"]
    assert r["per_seed"]["none"][0]["multi"] != r["per_seed"]["kinematic"][0]["multi"]


def test_eth_ucy_k20_rows(tiny_runs):
    out, reports = tiny_runs
    r = _results(out, "eth_ucy")
    (scene,) = r["per_scene"]
    imr = r["per_scene"][scene]["imr"]
    assert imr["num_worlds"] == 20 and "minADE20" in imr and "minFDE20" in imr
    # best of 20 never loses to the most likely one (ADE: at its own argmin; minADE20 is read at the minFDE mode)
    assert imr["minADE20_own"] <= imr["minADE1"] + 1e-9 and imr["minFDE20"] <= imr["minFDE1"] + 1e-9
    md = reports["eth_ucy"].read_text()
    assert "| IMR (this project, K=20) |" in md and "EqMotion" in md and "train s" in md


def test_second_run_reuses_every_sub_run(tiny_runs, monkeypatch):
    import imr.training.train
    from imr.experiments import run_experiment

    out, _ = tiny_runs
    before = _results(out, "loss_ablation")["rows"]

    def no_training(*a, **k):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(imr.training.train, "train", no_training)
    t0 = time.perf_counter()
    run_experiment("loss_ablation", out, "tiny", log=open(out / "again.log", "w"))
    assert time.perf_counter() - t0 < 30
    assert _results(out, "loss_ablation")["rows"] == before


def test_bad_names_are_errors(tmp_path):
    from imr.experiments import run_experiment

    with pytest.raises(ValueError, match="unknown experiment"):
        run_experiment("nope", tmp_path, "tiny")
    with pytest.raises(ValueError, match="unknown budget"):
        run_experiment("loss_ablation", tmp_path, "huge")


def test_eth_scene_subset_is_checked(tmp_path):
    from imr.experiments import run_experiment

    with pytest.raises(ValueError, match="subset"):
        run_experiment("eth_ucy", tmp_path, "tiny", scenes=["atlantis"])
    with pytest.raises(ValueError, match="eth_ucy"):
        run_experiment("loss_ablation", tmp_path, "tiny", scenes=["zara1"])
