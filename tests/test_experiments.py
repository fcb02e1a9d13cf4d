"""`imr experiment`: seed aggregation by hand and every experiment end to end at budget ``tiny``
(with reuse); the ETH/UCY experiments end to end are in tests/test_eth_experiment.py, their
metrics by hand in tests/test_eth_metrics.py."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from experiment_helpers import results as _results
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


def test_train_key_leaves_out_fields_added_later_at_their_neutral_value():
    """A field added after runs were keyed (`KEY_NEUTRAL_FIELDS`) does not change the key of a
    config that keeps the old behaviour, so those runs are still found and resumed; any other
    value, and any other setting, does change it; the progress bar and the kept epoch checkpoints
    do not."""
    from imr.config import to_dict
    from imr.pipeline.markers import stage_key
    from imr.pipeline.stages import KEY_NEUTRAL_FIELDS, UNKEYED_TRAINER_FIELDS, train_key
    from imr.training.run_config import load_run_config

    markers = ({"data": "train"}, {"data": "val"})
    paper = load_run_config("configs/demo.yaml", ["model.anchor=none"])
    old = to_dict(paper)  # the settings as keyed before world_frames existed
    for name in UNKEYED_TRAINER_FIELDS:
        old["trainer"].pop(name)
    for section, name in KEY_NEUTRAL_FIELDS:
        old[section].pop(name)
    assert train_key(paper, *markers) == stage_key("train", old, *markers)
    fan = load_run_config("configs/demo.yaml", ["model.anchor=none", "model.world_frames=fan"])
    quiet = load_run_config("configs/demo.yaml", ["model.anchor=none", "trainer.enable_progress_bar=false"])
    assert train_key(quiet, *markers) == train_key(paper, *markers)
    lean = load_run_config("configs/demo.yaml", ["model.anchor=none", "trainer.keep_epoch_checkpoints=false"])
    assert train_key(lean, *markers) == train_key(paper, *markers)
    assert train_key(fan, *markers) != train_key(paper, *markers)
    assert train_key(load_run_config("configs/demo.yaml"), *markers) != train_key(paper, *markers)
    assert train_key(paper, {"data": "other"}, markers[1]) != train_key(paper, *markers)


# The settings every training key was computed over when the run ledger's records were keyed
# (main at c5752d4, 2026-12-24), less `KEY_NEUTRAL_FIELDS`. Not a result: a list of names, so that
# a field added later fails here until it is given a neutral value (or knowingly keyed).
KEYED_FIELDS = {
    "data": ("batch_size", "num_workers", "pin_memory", "shuffle", "source", "train_cache",
             "val_batch_size", "val_cache"),
    "model": ("a2a_neighbors", "a2a_radius", "a2m_neighbors", "a2m_radius", "activation_checkpointing",
              "anchor", "anchor_min_step", "angle_embedding", "decoder", "decoder_history_span", "dropout",
              "ffn_ratio", "head_dim", "hidden_dim", "min_scale", "num_agent_layers", "num_freq_bands",
              "num_future", "num_heads", "num_history", "num_iterations", "num_layers_per_block",
              "num_map_layers", "num_modes", "num_segments", "pl2a_neighbors", "pl2a_radius",
              "pl2m_neighbors", "pl2m_radius", "pl2pl_neighbors", "pl2pl_radius", "time_span",
              "traj_patch", "use_map"),
    "loss": ("focal_gamma", "iteration_weights", "regression", "w_cls_mode", "w_cls_world", "w_mode",
             "w_world"),
    "optim": ("betas", "eps", "eta_min", "grad_clip_norm", "interval", "lr", "scheduler", "warmup_steps",
              "weight_decay"),
    "trainer": ("accelerator", "accumulate_grad_batches", "check_val_every_n_epoch",
                "checkpoint_every_n_steps", "deterministic", "devices", "keep_step_checkpoints",
                "limit_train_batches", "limit_val_batches", "log_every_n_steps", "max_epochs", "max_steps",
                "monitor", "num_nodes", "num_sanity_val_steps", "precision", "strategy",
                "val_check_interval"),
}


def test_every_config_field_was_keyed_from_the_start_or_has_a_neutral_value():
    """A config field added after the ledger's runs were keyed must be in `KEY_NEUTRAL_FIELDS` at
    the value that reproduces the code before it: otherwise every recorded and half-done run's key
    changes, and `imr experiment ... --ledger` finds none of them (57a3e4e's
    ``recompute_keep_inner`` did this until it was listed)."""
    from imr.config import to_dict
    from imr.pipeline.stages import KEY_NEUTRAL_FIELDS, UNKEYED_TRAINER_FIELDS
    from imr.training.run_config import load_run_config

    settings = to_dict(load_run_config("configs/demo.yaml"))
    for section, expected in KEYED_FIELDS.items():
        keyed = {k for k in settings[section] if (section, k) not in KEY_NEUTRAL_FIELDS}
        keyed -= set(UNKEYED_TRAINER_FIELDS)  # never keyed (`train_key`)
        assert not keyed - set(expected), (
            f"{section}: {sorted(keyed - set(expected))} added to the config: list each in "
            "imr.pipeline.stages.KEY_NEUTRAL_FIELDS at the value that reproduces the old code, or, "
            "if every earlier run must be retrained, add it to KEYED_FIELDS here and say so in the commit")
        assert keyed == set(expected), f"{section}: {sorted(set(expected) - keyed)} no longer in the config"
    assert set(settings) - set(KEYED_FIELDS) == {"seed", "name", "run_root", "nonfinite_loss"}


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


# --- end to end (budget tiny; the fixture `tiny_runs` is in conftest.py) ----------------------


def test_learning_curve_scores_every_kept_checkpoint_with_the_oracle_row(tiny_runs):
    from imr.experiments.curve import FORMS, gap_fraction

    out, reports = tiny_runs
    md = reports["learning_curve"].read_text()
    r = _results(out, "learning_curve")
    from imr.experiments.budgets import get_budget

    for label in (FORMS[f][0] for f in get_budget("tiny").curve_forms):
        steps = [p["step"] for p in r["curves"][label]]
        assert steps == [1, 2]  # tiny: 2 steps, a checkpoint every max_steps // 4 = 1 step
        assert f"IMR, {label}" in md
    assert "| oracle (sidecar routes, the limit) |" in md
    assert (out / "learning_curve" / "learning_curve.png").is_file()
    assert gap_fraction(5.0, 10.0, 0.0) == 0.5 and gap_fraction(10.0, 10.0, 0.0) == 0.0


def test_learning_curve_forms_subset_reuses_the_runs(tiny_runs, monkeypatch):
    """``--forms kinematic`` scores that form only, from the run the two-form experiment trained
    (how two processes train the forms side by side), reading none of its checkpoints."""
    from imr.experiments import run_experiment
    from imr.experiments.curve import FORMS

    out, _ = tiny_runs
    full = _results(out, "learning_curve")["curves"]
    before = full[FORMS["kinematic"][0]]
    log = out / "forms.log"
    loads = []
    real_load = torch.load
    monkeypatch.setattr(torch, "load", lambda *a, **k: loads.append(a[0]) or real_load(*a, **k))
    with open(log, "w") as f:
        run_experiment("learning_curve", out, "tiny", forms=["kinematic"], log=f)
    assert loads == []  # its checkpoints' clocks and predictions are on disk: no checkpoint is read
    monkeypatch.undo()
    r = _results(out, "learning_curve-forms=kinematic")  # its own table: the full one is kept
    assert list(r["curves"]) == [FORMS["kinematic"][0]] and r["curves"][FORMS["kinematic"][0]] == before
    assert _results(out, "learning_curve")["curves"] == full and len(full) > 1
    assert "--forms kinematic" in r["command"]
    assert "reused" in log.read_text() and "done (" not in log.read_text()
    run_experiment("learning_curve", out, "tiny", log=open(out / "forms2.log", "w"))  # both again, reused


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
    assert set(r["per_seed"]) == {"none", "none_best", "kinematic", "lane"}
    text = reports["anchor_ablation"].read_text()
    assert "| IMR, anchor=none (paper form) |" in text and "| IMR, anchor=lane |" in text
    assert "| lane following (K=6) |" in text  # the hand-set lane baseline is a reference row
    # the kinematic run is the shared IMR default (trained once for every experiment)
    la = _results(out, "loss_ablation")
    assert r["per_seed"]["kinematic"][0]["multi"] == la["per_seed"]["mode_world"][0]["multi"]
    assert r["per_seed"]["none"][0]["multi"] != r["per_seed"]["kinematic"][0]["multi"]
    assert r["per_seed"]["none_best"][0]["multi"] != r["per_seed"]["none"][0]["multi"]


def test_each_finished_runs_marker_holds_its_last_checkpoints_step_and_clocks(tiny_runs):
    """train_stage takes the step and clocks from the save callback instead of unpickling
    last.ckpt: over every tiny run (synthetic ones without validation, ETH/UCY ones validated
    after every batch, so best.ckpt is written at the last step too) they are last.ckpt's."""
    from imr.inference.checkpoint import safe_torch_load
    from imr.pipeline.markers import read_marker

    out, _ = tiny_runs
    lasts = sorted(out.glob("**/checkpoints/last.ckpt"))
    assert any("eth_ucy" in str(p) for p in lasts) and any("eth_ucy" not in str(p) for p in lasts)
    for last in lasts:
        marker, ckpt = read_marker(last.parent.parent), safe_torch_load(last)
        assert marker["done"] and marker["checkpoint"] == str(last), last
        for k in ("global_step", "epoch", "train_seconds", "train_cpu_seconds"):
            assert marker[k] == ckpt[k], (last, k, marker[k], ckpt[k])


def test_a_run_killed_after_its_last_checkpoint_gets_its_marker_without_training(tiny_runs, tmp_path):
    """A run killed between its final save and its marker: the resume saves nothing (the
    callback sees no checkpoint), so train_stage reads the step and clocks from last.ckpt."""
    from imr.experiments.budgets import BUDGETS
    from imr.experiments.runner import Workspace
    from imr.pipeline.markers import write_marker
    from imr.pipeline.stages import train_stage

    out, _ = tiny_runs
    ws = Workspace(out / "work" / "tiny", BUDGETS["tiny"], log=open(tmp_path / "log", "w"))
    d = ws.synth()
    cfg = ws.synth_config((), 0)
    run_dir, first, reused = train_stage(cfg, tmp_path, d["marker"]["train"], d["marker"]["val"])
    assert not reused and first["global_step"] > 0
    last = Path(first["checkpoint"])
    written = last.stat().st_mtime_ns
    write_marker(run_dir, {"key": first["key"], "done": False})  # as if killed before the marker
    again_dir, again, reused = train_stage(cfg, tmp_path, d["marker"]["train"], d["marker"]["val"])
    assert again_dir == run_dir and not reused and again["resumed"] and again["done"]
    assert last.stat().st_mtime_ns == written  # nothing trained or saved again
    for k in ("global_step", "epoch", "train_seconds", "train_cpu_seconds"):
        assert again[k] == first[k], k


def test_second_run_reuses_every_sub_run(tiny_runs, monkeypatch):
    import imr.pipeline.stages
    from imr.experiments import run_experiment

    out, _ = tiny_runs
    before = _results(out, "loss_ablation")["rows"]

    def no_training(*a, **k):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(imr.pipeline.stages, "train", no_training)  # where train_stage looks it up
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


def test_cached_metrics_are_recomputed_when_the_scorer_changed(tmp_path, monkeypatch):
    import imr.experiments.runner as runner
    from imr.experiments.budgets import TINY
    from imr.pipeline.markers import write_marker

    pred = tmp_path / "p.parquet"
    pred.write_text("x")
    write_marker(pred, {"key": "k1", "done": True})
    ws = runner.Workspace(tmp_path, TINY, open(tmp_path / "log", "w"))
    calls = []

    def compute():
        calls.append(1)
        return {"n": len(calls)}

    assert ws.metrics(pred, compute) == {"n": 1}
    assert ws.metrics(pred, compute) == {"n": 1} and len(calls) == 1  # cached
    monkeypatch.setattr(runner, "METRICS_VERSION", runner.METRICS_VERSION + 1)
    assert ws.metrics(pred, compute) == {"n": 2}  # the scorer changed: recomputed
    write_marker(pred, {"key": "k2", "done": True})
    assert ws.metrics(pred, compute) == {"n": 3}  # new predictions: recomputed


def test_variant_name_keeps_the_full_table_apart_from_narrowed_runs():
    from imr.experiments.report import selection_items, variant_name

    assert selection_items(None, None, None, None) == [] and variant_name("eth_ucy", [], []) == "eth_ucy"
    sel = selection_items([0, 1], ["zara1", "univ"], "sgan", None)
    assert sel == ["seeds=0+1", "scenes=zara1+univ", "protocol=sgan"]
    assert variant_name("eth_ucy", ["model.hidden_dim=64"], sel) == \
        "eth_ucy-model.hidden_dim=64,seeds=0+1,scenes=zara1+univ,protocol=sgan"
    assert variant_name("learning_curve", [], selection_items([1], None, None, ["kinematic", "kinematic"])) == \
        "learning_curve-forms=kinematic,seeds=1"
    assert "/" not in variant_name("eth_ucy", ["data.train_cache=a/b"])


def test_train_clocks_of_old_and_new_markers():
    from imr.pipeline.stages import train_clocks

    # a marker from before the clocks spanned resumes: a resumed run's seconds are its last call's
    assert train_clocks({"train_seconds": 50.0, "resumed": True}) == {"train_seconds": None, "train_cpu_seconds": None}
    assert train_clocks({"train_seconds": 50.0, "resumed": False}) == {"train_seconds": 50.0, "train_cpu_seconds": None}
    new = {"train_seconds": 80.0, "train_cpu_seconds": 70.0, "resumed": True}
    assert train_clocks(new) == {"train_seconds": 80.0, "train_cpu_seconds": 70.0}


def test_config_digest_follows_the_shipped_eth_config_and_the_budget(tmp_path, monkeypatch):
    from imr.experiments import eth
    from imr.experiments.budgets import get_budget
    from imr.experiments.report import config_digest

    tiny = get_budget("tiny")
    first, synth = config_digest("eth_ucy", tiny), config_digest("loss_ablation", tiny)
    assert config_digest("eth_ucy", tiny) == first and config_digest("eth_ablation", tiny) != first
    assert config_digest("eth_ucy", get_budget("plateau")) != first  # --budget is not in the folder name
    text = eth.ETH_CONFIG.read_text()
    same = tmp_path / "same.yaml"
    same.write_text("# a comment changes no value\n" + text)
    monkeypatch.setattr(eth, "ETH_CONFIG", same)
    assert config_digest("eth_ucy", tiny) == first
    changed = tmp_path / "changed.yaml"
    changed.write_text(text.replace("mirror: true", "mirror: false", 1))
    assert changed.read_text() != text  # the shipped config trains on mirror images
    monkeypatch.setattr(eth, "ETH_CONFIG", changed)
    assert config_digest("eth_ucy", tiny) != first
    assert config_digest("loss_ablation", tiny) == synth  # the synthetic experiments do not read it


def test_a_table_of_another_config_is_kept_aside_not_replaced(tmp_path):
    from imr.experiments.report import keep_previous_table

    folder = tmp_path / "eth_ucy-seeds=0+1+2,scenes=eth"
    assert keep_previous_table(folder, "new") is None  # nothing there yet
    folder.mkdir()
    (folder / "results.json").write_text(json.dumps({"config_digest": "new"}))
    assert keep_previous_table(folder, "new") is None and folder.is_dir()  # same config: rewritten in place
    (folder / "results.json").write_text(json.dumps({"config_digest": "old"}))
    (folder / "figure.png").write_text("x")
    kept = keep_previous_table(folder, "new")
    assert kept == tmp_path / "eth_ucy-seeds=0+1+2,scenes=eth@old" and not folder.exists()
    assert json.loads((kept / "results.json").read_text())["config_digest"] == "old" and (kept / "figure.png").is_file()
    folder.mkdir()
    (folder / "results.json").write_text(json.dumps({"config_digest": "old"}))
    assert keep_previous_table(folder, "new").name.endswith("@old-2")  # the first one kept is not overwritten
    folder.mkdir()
    (folder / "results.json").write_text(json.dumps({"experiment": "eth_ucy"}))  # written before digests
    assert keep_previous_table(folder, "new").name.endswith("@undigested")
