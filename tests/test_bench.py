"""``imr bench neighbors`` and ``imr bench model`` on tiny configs: rows, counts, finite figures."""

from __future__ import annotations

import json
import time
from dataclasses import replace

import numpy as np
import pytest
import torch

from imr.batch import Batch
from imr.bench import model as bench_model
from imr.bench import neighbors as bench_nb
from imr.bench.common import model_config
from imr.cli import main
from imr.model.config import ModelConfig
from imr.training.model_size import TINY_MODEL, model_overrides

# small enough to run the whole model on the real scenes in a second or two
TINY = list(replace(TINY_MODEL, ffn_ratio=1).overrides() + model_overrides(
    num_segments=2, pl2pl_neighbors=8, pl2a_neighbors=8, a2a_neighbors=8, pl2m_neighbors=8, a2m_neighbors=8))
RELATIONS = ["pt2pl", "pl2pl", "temporal", "pl2a", "a2a", "t2m", "pl2m", "a2m"]


def _set_args(overrides: list[str]) -> list[str]:
    return [x for o in overrides for x in ("--set", o)]


def test_set_fit_hand_computed():
    counts = torch.tensor([0, 2, 5, 9])
    fit = bench_nb.set_fit(counts, 4)
    # kept = 0 + 2 + 4 + 4 = 10 of 16 pairs; 2 of 4 receivers truncated; empty = 4 + 2 = 6 of 16
    assert fit["dropped"] == pytest.approx(6 / 16)
    assert fit["truncated"] == pytest.approx(0.5)
    assert fit["padding"] == pytest.approx(6 / 16)
    assert bench_nb.set_fit(counts, 9)["dropped"] == 0.0
    # 8 drops 1/16 (>= 1 %), 16 drops nothing
    assert bench_nb.recommend(counts, max_dropped=0.01, multiple=8) == 16
    assert bench_nb.recommend(counts, max_dropped=0.1, multiple=8) == 8


def _tiny_batch() -> Batch:
    """Two scenes by hand: 3 agents on a line 10 m apart, 2 polygons far apart."""
    t = 4
    pos = torch.zeros(1, 3, t, 2)
    pos[0, 1, :, 0] = 10.0
    pos[0, 2, :, 0] = 20.0
    valid = torch.ones(1, 3, t, dtype=torch.bool)
    valid[0, 2, 0] = False  # agent 2 misses its first step
    fields = {f: None for f in Batch.__dataclass_fields__}
    fields.update(
        agent_position=pos, agent_valid=valid, agent_mask=torch.ones(1, 3, dtype=torch.bool),
        polygon_position=torch.tensor([[[0.0, 0.0], [500.0, 0.0]]]),
        polygon_valid=torch.ones(1, 2, dtype=torch.bool),
        point_valid=torch.tensor([[[True, True, False], [True, False, False]]]),
    )
    return Batch(**fields)


def test_relation_counts_hand_computed():
    cfg = ModelConfig(num_history=4, a2a_radius=15.0, pl2a_radius=50.0, time_span=2,
                      decoder_history_span=3, pl2pl_radius=150.0, a2m_radius=15.0)
    rel = {r.name: r for r in bench_nb.relation_counts(_tiny_batch(), cfg)}
    assert list(rel) == RELATIONS
    assert rel["pt2pl"].counts.tolist() == [2, 1] and rel["pt2pl"].num_neighbors == 3
    assert rel["pl2pl"].counts.tolist() == [0, 0]  # 500 m apart
    # a2a at 15 m: agent 0 sees 1; agent 1 sees 0 and (when valid) 2; agent 2 sees 1
    a2a = rel["a2a"].counts
    assert a2a.numel() == 11 and a2a.sum().item() == 4 * 1 + (1 + 3 * 2) + 3 * 1
    # temporal span 2 per token: steps 0..3 of agents 0, 1 -> 0,1,2,2; agent 2 (steps 1..3) -> 0,1,2
    assert sorted(rel["temporal"].counts.tolist()) == sorted([0, 1, 2, 2] * 2 + [0, 1, 2])
    assert rel["t2m"].counts.tolist() == [3, 3, 3]
    assert rel["pl2a"].counts.tolist() == [1] * 4 + [1] * 4 + [1] * 3  # the polygon at x=0
    assert rel["a2m"].counts.tolist() == [1, 2, 1]


def test_neighbors_cli_real_scenes(av2_dirs, capsys, tmp_path):
    out = tmp_path / "nb.json"
    rc = main(["bench", "neighbors", "--raw", str(av2_dirs[0].parent.parent),
               "--config", "defaults", "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "ModelConfig defaults" in text
    for name in RELATIONS:
        assert f"\n{name} " in text
    rows = json.loads(out.read_text())["real"]["rows"]
    assert [r["relation"] for r in rows] == RELATIONS
    for r in rows:
        assert r["receivers"] > 0 and r["median"] <= r["p90"] <= r["p99"] <= r["max"]
        assert 0.0 <= r["dropped"] < 1.0 and 0.0 <= r["padding"] < 1.0
        if "E_rec" in r:
            assert r["dropped_rec"] < bench_nb.MAX_DROPPED
        else:
            assert r["dropped"] == 0.0  # span relations never drop


def test_model_config_overrides_and_fallback(tmp_path, monkeypatch):
    cfg, where = model_config("defaults", ["model.hidden_dim=16"])
    assert cfg.hidden_dim == 16 and "ModelConfig defaults" in where
    with pytest.raises(FileNotFoundError, match="nope.yaml"):  # a typo is never a fallback
        model_config(tmp_path / "nope.yaml", [])
    monkeypatch.chdir(tmp_path)  # no configs/av2.yaml here: the default falls back, saying so
    cfg, where = model_config(None, [])
    assert cfg.hidden_dim == 128 and "does not exist" in where
    yaml_file = tmp_path / "run.yaml"
    yaml_file.write_text("model:\n  num_iterations: 2\n")
    cfg, where = model_config(yaml_file, ["model.num_heads=2"])
    assert (cfg.num_iterations, cfg.num_heads, where) == (2, 2, str(yaml_file))


def test_fill_batch_repeats_scenes(av2_dirs):
    from imr.data.av2 import read_scenario

    scenes = [read_scenario(d) for d in av2_dirs[:2]]
    b = bench_model.fill_batch(scenes, 5)
    assert b.scenario_id == [scenes[i % 2].scenario_id for i in range(5)]


def test_model_cli_tiny(av2_dirs, capsys, tmp_path):
    out = tmp_path / "model.json"
    train = [d for d in av2_dirs if d.parent.name == "train"]
    rc = main(["bench", "model", "--raw", str(train[0].parent), "--config",
               "defaults", *_set_args(TINY), "--scenes", "1", "--repeat", "1",
               "--warmup", "0", "--batch-size", "2", "--profile", "5", "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    for row in ("parameters", "matmul fp32", "inference (eval, no_grad)",
                "train step (fwd+bwd+AdamW)", "top ops by self time", "sub-module forward time",
                "dispatched aten ops"):
        assert row in text
    r = json.loads(out.read_text())
    assert (r["batch"], r["scenes"]) == (2, 1) and r["params"] > 0
    assert r["fwd_gflop"] > 0 and r["train_gflop"] > r["fwd_gflop"]  # backward costs more
    assert torch.isfinite(torch.tensor(r["loss"]))
    assert r["infer_s"] > 0 and r["train_s"] > 0 and r["matmul_gflops_fp32"] > 0
    assert r["infer_cpu_s"] > 0 and r["train_cpu_s"] > 0 and r["matmul_gflops_fp32_end"] > 0
    assert r["train_mem_gb"] >= r["infer_mem_gb"] >= r["rss_before_gb"] > 0
    assert r["train_scenes_per_s"] == pytest.approx(2 / r["train_s"])
    assert "scenes/s" in text


def test_read_scenes_takes_a_scene_cache(av2_dirs, tmp_path):
    """``--raw`` may be an ``imr prep`` cache (any source): the same scenes as the raw folders."""
    from imr.bench.common import read_scenes
    from imr.data.cache import prep

    train = av2_dirs[0].parent
    prep("av2", train, tmp_path / "cache", workers=1, progress=False)
    raw, cached = read_scenes(train), read_scenes(tmp_path / "cache")
    assert sorted(s.scenario_id for s in cached) == sorted(s.scenario_id for s in raw)
    by_id = {s.scenario_id: s for s in raw}
    for s in cached:
        np.testing.assert_allclose(s.agents.position, by_id[s.scenario_id].agents.position, atol=1e-4)
    assert len(read_scenes(tmp_path / "cache", 1)) == 1
    drawn = read_scenes(tmp_path / "cache", sample=len(raw) + 3, seed=1)  # without replacement
    assert sorted(s.scenario_id for s in drawn) == sorted(s.scenario_id for s in raw)
    assert len(read_scenes(tmp_path / "cache", sample=1, seed=1)) == 1
    with pytest.raises(ValueError, match="needs a scene cache"):
        read_scenes(train, sample=1)


def test_matmul_gflops_counts_flops():
    # a tiny matmul is timed and reported as 2 n^3 / t: positive and finite
    g = bench_model.matmul_gflops(torch.device("cpu"), n=64, repeat=2)
    assert 0 < g < float("inf")


def test_model_cli_bad_raw(tmp_path, capsys):
    rc = main(["bench", "model", "--raw", str(tmp_path), *_set_args(TINY)])
    assert rc == 2
    assert "no AV2 scenario folders" in capsys.readouterr().err


def test_measure_reads_inference_memory_before_any_grad_pass(av2_dirs, monkeypatch):
    # the CPU peak RSS is monotone: a grad-on forward (the FLOP-counting pass) or a train step
    # before the inference memory reading would be reported as inference memory
    from imr.bench.common import read_scenes
    from imr.model import IMR

    cfg, _ = model_config(None, TINY)
    train = [d for d in av2_dirs if d.parent.name == "train"]  # test-split scenes have no future
    scenes = read_scenes(train[0].parent, 1)
    bench = bench_model.Bench(IMR(cfg), bench_model.fill_batch(scenes, 1),
                              torch.device("cpu"), "32")
    events: list[str] = []
    infer, train_step = bench.infer, bench.train_step

    def logged_infer(grad: bool = False) -> None:
        events.append("grad_forward" if grad else "infer")
        infer(grad)

    def logged_train_step() -> None:
        events.append("train")
        train_step()

    def logged_rss() -> float:
        events.append("memory")
        return float(len(events))

    monkeypatch.setattr(bench, "infer", logged_infer)
    monkeypatch.setattr(bench, "train_step", logged_train_step)
    monkeypatch.setattr(bench_model, "peak_rss_gb", logged_rss)
    res = bench_model.measure(bench, repeat=2, warmup=1)
    first_memory = events.index("memory")
    assert events[:first_memory] == ["infer"] * 3  # warm-up + 2 timed, all no_grad
    assert "grad_forward" in events and "train" in events
    # the train-step memory is read after the timed train steps and before the FLOP passes
    second_memory = events.index("memory", first_memory + 1)
    assert events[first_memory + 1:second_memory] == ["train"] * 3
    assert res["fwd_gflop"] > 0 and res["train_gflop"] > res["fwd_gflop"]
    assert torch.isfinite(torch.tensor(res["loss"]))


def test_median_times_separates_wall_and_cpu():
    # sleeping costs wall time but (almost) no CPU time; a busy loop costs both
    wall, cpu = bench_model.median_times(lambda: time.sleep(0.05), 3, torch.device("cpu"), 0)
    assert wall >= 0.05 and cpu < 0.5 * wall

    def busy() -> None:
        t0 = time.process_time()
        while time.process_time() - t0 < 0.02:
            pass

    wall, cpu = bench_model.median_times(busy, 3, torch.device("cpu"), 0)
    assert cpu >= 0.02 and wall >= cpu * 0.99


def test_fit_cli_memorises_two_scenes(capsys, tmp_path):
    """``imr bench fit`` on 2 scenes with a tiny model: the curve is written at every report
    step and training lowers the training minFDE6 (the diagnosis the bench exists for)."""
    out = tmp_path / "fit.json"
    tiny = [*TINY_MODEL.overrides(), "model.anchor=none", "optim.lr=0.01"]
    args = ["bench", "fit", "--scenes", "2", "--batch-size", "2", "--steps", "30", "--every", "15",
            "--json", str(out)] + [a for s in tiny for a in ("--set", s)]
    assert main(args) == 0
    curve = json.loads(out.read_text())["curve"]
    assert [p["step"] for p in curve] == [0, 15, 30]
    assert curve[-1]["minFDE6"] < 0.7 * curve[0]["minFDE6"], curve
    assert "minFDE6" in capsys.readouterr().out
    assert main(["bench", "fit", "--steps", "0"]) == 2


def test_module_op_counts_attribute_each_op_to_its_innermost_module():
    class Inner(torch.nn.Module):
        def forward(self, x):
            return torch.relu(x) * 3.0  # 2 ops

    class Outer(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.inner = Inner()
            self.skip = torch.nn.Identity()

        def forward(self, x):
            y = self.skip(x + 1.0)  # 1 op here, none in Identity
            return self.inner(y) - y  # 2 in inner, 1 here

    model, x = Outer(), torch.randn(4)
    counts = dict(bench_model.module_op_counts(model, lambda: model(x)))
    assert counts == {"": 2, "inner": 2}
    counts = dict(bench_model.module_op_counts(model, lambda: model(x), depth=0))
    assert counts == {"": 4}  # no module is open at depth 0
