"""The ETH/UCY experiments end to end at budget ``tiny`` (`imr experiment eth_ucy|eth_ablation`):
rows, seeds and protocols, ``--set`` variants, the ablation's val choice, the run ledger and
``--recorded``, epoch budgets, scene subsets. The shared runs are conftest.py's `tiny_runs`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from experiment_helpers import results as _results


def test_eth_ucy_k20_rows(tiny_runs):
    out, reports = tiny_runs
    r = _results(out, "eth_ucy")
    (scene,) = r["per_scene"]
    (run,) = r["per_scene"][scene]["runs"]
    assert run["checkpoint"] == "best.ckpt" and r["headline"] == "peers"
    for proto in ("peers", "sgan"):
        imr = run["metrics"][proto]
        assert imr["num_worlds"] == 20
        # own-argmin ADE <= ADE at the lowest-FDE mode; best of 20 never loses to the most likely one
        assert imr["minADE20"] <= imr["minADE20_av2"] + 1e-9 and imr["minFDE20"] <= imr["minFDE1"] + 1e-9
        # the joint best of 20 picks one world per window: never better than per pedestrian
        assert imr["jointFDE20"] >= imr["minFDE20"] - 1e-9 and imr["jointADE20"] >= imr["minADE20"] - 1e-9
        lo, hi = imr["minFDE20_ci"]
        assert lo <= imr["minFDE20"] <= hi
        assert r["per_scene"][scene]["constant_velocity"][proto]["num_worlds"] == 1
    assert [c["step"] for c in run["curve"]] == [1, 2]  # validated after every batch (tiny)
    md = reports["eth_ucy"].read_text()
    assert "| IMR (this project, K=20) |" in md and "EqMotion" in md and "train CPU s" in md
    assert run["train_cpu_seconds"] > 0 and run["train_seconds"] > 0  # a fresh run: both clocks known
    assert md.index("protocol **peers**") < md.index("protocol **sgan**")
    assert (out / "eth_ucy" / "eth_ucy_learning_curve.png").is_file()


def test_eth_ucy_seeds_protocol_and_reuse(tiny_runs, monkeypatch):
    """A second seed trains one run (seed 0 is reused), --protocol sgan heads the tables, and a
    third invocation trains nothing (resumable across sessions)."""
    import imr.pipeline.stages
    from imr.experiments import run_experiment

    out, _ = tiny_runs
    first = _results(out, "eth_ucy")["per_scene"]["zara1"]["runs"][0]
    md = run_experiment("eth_ucy", out, "tiny", seeds=[0, 1], protocol="sgan", log=open(out / "eth2.log", "w")).read_text()
    r = _results(out, "eth_ucy-seeds=0+1,protocol=sgan")
    runs = r["per_scene"]["zara1"]["runs"]
    assert [x["seed"] for x in runs] == [0, 1] and runs[0]["run_dir"] == first["run_dir"]
    assert runs[0]["metrics"] == first["metrics"] and runs[1]["run_dir"] != first["run_dir"]
    assert r["headline"] == "sgan" and md.index("protocol **sgan**") < md.index("protocol **peers**")
    assert " ± " in md and "--protocol sgan" in md

    def no_training(*a, **k):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(imr.pipeline.stages, "train", no_training)  # where train_stage looks it up
    run_experiment("eth_ucy", out, "tiny", seeds=[0, 1], log=open(out / "eth3.log", "w"))


def test_eth_ucy_set_trains_an_ablation_variant_into_its_own_folder(tiny_runs):
    """``--set``: the override reaches every run's config (so a new run key: the default run is
    not reused for it), the tables go to ``eth_ucy-<variant>`` and name the command; a bad key
    or value is an error before any work, and the option is for eth_ucy only."""
    from imr.config import ConfigError
    from imr.experiments import run_experiment

    out, _ = tiny_runs
    default = _results(out, "eth_ucy")["per_scene"]["zara1"]["runs"][0]
    md = run_experiment("eth_ucy", out, "tiny", overrides=["loss.regression=world"],
                        log=open(out / "eth_set.log", "w")).read_text()
    r = json.loads((out / "eth_ucy-loss.regression=world" / "results.json").read_text())
    run = r["per_scene"]["zara1"]["runs"][0]
    assert run["run_dir"] != default["run_dir"] and "--set loss.regression=world" in md
    assert "regression: world\n" in (Path(run["run_dir"]) / "config.yaml").read_text()
    assert "regression: world\n" not in (Path(default["run_dir"]) / "config.yaml").read_text()
    with pytest.raises(ConfigError, match="loss.regresion"):
        run_experiment("eth_ucy", out / "never", "tiny", overrides=["loss.regresion=mode"])
    with pytest.raises(ConfigError, match="expected an integer"):
        run_experiment("eth_ucy", out / "never", "tiny", overrides=["model.hidden_dim=wide"])
    assert not (out / "never").exists()
    with pytest.raises(ValueError, match="--set is for eth_ucy"):
        run_experiment("loss_ablation", out, "tiny", overrides=["loss.regression=mode"])


def test_eth_ablation_reuses_the_eth_ucy_runs_and_chooses_on_val(tiny_runs, monkeypatch):
    """The tiny budget's two loss variants: the one that spells configs/eth_ucy.yaml's loss out
    is the ``eth_ucy`` run itself, the other is the ``eth_ucy --set loss.regression=<it>`` run;
    the choice is the variant of the lower val minFDE20; ``--variants`` narrows it into its own
    folder and trains nothing new; bad variants and the option elsewhere are errors before any work."""
    import imr.pipeline.stages
    from imr.config import load_yaml
    from imr.experiments import run_experiment
    from imr.experiments.eth import ETH_CONFIG

    out, reports = tiny_runs
    r = _results(out, "eth_ablation")
    default = _results(out, "eth_ucy")["per_scene"]["zara1"]["runs"][0]
    runs = {v: p["zara1"]["runs"][0] for v, p in r["per_variant"].items()}
    assert r["order"] == ["loss=mode_world", "loss=mode"] and set(runs) == set(r["order"])
    same = "loss=" + load_yaml(ETH_CONFIG)["loss"]["regression"]
    (other,) = set(runs) - {same}
    assert runs[same]["run_dir"] == default["run_dir"] and runs[other]["run_dir"] != default["run_dir"]
    loss = other.split("=")[1]
    assert f"regression: {loss}\n" in (Path(runs[other]["run_dir"]) / "config.yaml").read_text()
    vals = {v: min(c["minFDE20"] for c in run["curve"]) for v, run in runs.items()}
    assert r["chosen"] == {"loss": min(vals, key=vals.get)}
    md = reports["eth_ablation"].read_text()
    assert "(chosen)" in md and "`loss.regression=mode`" in md and "`loss.regression=mode_world`" in md

    def no_training(*a, **k):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(imr.pipeline.stages, "train", no_training)
    run_experiment("eth_ucy", out, "tiny", overrides=[f"loss.regression={loss}"], log=open(out / "abl1.log", "w"))
    again = _results(out, f"eth_ucy-loss.regression={loss}")["per_scene"]["zara1"]["runs"][0]
    assert again["run_dir"] == runs[other]["run_dir"]
    md = run_experiment("eth_ablation", out, "tiny", variants=[other], log=open(out / "abl2.log", "w")).read_text()
    assert f"--variants {other}" in md and _results(out, f"eth_ablation-variants={other}")["chosen"] == {}  # nothing to compare
    with pytest.raises(ValueError, match="eth_variants"):
        run_experiment("eth_ablation", out / "never", "tiny", variants=["loss=huber"])
    with pytest.raises(ValueError, match="--variants is for eth_ablation"):
        run_experiment("eth_ucy", out / "never", "tiny", variants=["loss=mode"])
    assert not (out / "never").exists()


def test_run_ledger_carries_finished_runs_to_a_fresh_workspace(tiny_runs, monkeypatch):
    """``--ledger``: a run finished (or reused) in one workspace is recorded with its metrics,
    curve and commit; an invocation into another ``--out`` with the same ledger trains nothing
    and reports the same numbers, saying where each run came from; a broken record is an error
    naming its file; the option is for the ETH/UCY experiments only."""
    import imr.pipeline.stages
    from imr.experiments import run_experiment

    out, _ = tiny_runs
    ledger = out / "ledger"
    run_experiment("eth_ucy", out, "tiny", ledger=ledger, log=open(out / "led1.log", "w"))
    first = _results(out, "eth_ucy")["per_scene"]["zara1"]["runs"][0]
    (path,) = [p for p in ledger.glob("*.json") if "members" not in json.loads(p.read_text())["about"]]  # not its TTA
    rec = json.loads(path.read_text())
    assert rec["run"]["metrics"] == first["metrics"] and rec["about"]["scene"] == "zara1"
    assert rec["about"]["seed"] == 0 and len(rec["about"]["commit"] or "x" * 40) == 40
    marker = json.loads((Path(first["run_dir"]) / ".demo-done.json").read_text())  # the train stage's
    assert rec["about"]["trained_by"] == marker["code"]["commit"]  # what finished its training

    def no_training(*a, **k):
        raise AssertionError("a run in the ledger was trained again")

    monkeypatch.setattr(imr.pipeline.stages, "train", no_training)
    fresh = out / "elsewhere"
    md = run_experiment("eth_ucy", fresh, "tiny", ledger=ledger, log=open(out / "led2.log", "w")).read_text()
    again = _results(fresh, "eth_ucy")["per_scene"]["zara1"]["runs"][0]
    assert again["metrics"] == first["metrics"] and again["curve"] == first["curve"]
    assert again["ledger"]["commit"] == rec["about"]["commit"] and "| zara1 | 0 | ledger |" in md
    assert "--ledger" in md and not (fresh / "work" / "tiny" / "eth_ucy" / "train").exists()
    # --recorded: the ledger's runs only, into its own folder; with none recorded, the scene is "not run"
    md = run_experiment("eth_ucy", fresh, "tiny", ledger=ledger, recorded_only=True,
                        log=open(out / "led4.log", "w")).read_text()
    assert _results(fresh, "eth_ucy-recorded")["per_scene"]["zara1"]["runs"][0]["metrics"] == first["metrics"]
    assert "--recorded" in md
    md = run_experiment("eth_ucy", out / "none", "tiny", ledger=out / "empty", recorded_only=True,
                        log=open(out / "led5.log", "w")).read_text()
    ours = _results(out / "none", "eth_ucy-recorded")["ours"]["peers"]
    assert _results(out / "none", "eth_ucy-recorded")["per_scene"]["zara1"]["runs"] == []
    assert "zara1" not in ours["IMR (this project, K=20)"] and "zara1" in ours["constant velocity (this project, K=1)"]
    assert "| zara1 | peers |" in md and "not run" in md and not (out / "none" / "work" / "tiny" / "eth_ucy" / "train").exists()
    with pytest.raises(ValueError, match="give --ledger"):
        run_experiment("eth_ucy", out / "none", "tiny", recorded_only=True)
    path.write_text("{not json")
    with pytest.raises(ValueError, match=path.name):
        run_experiment("eth_ucy", fresh, "tiny", ledger=ledger, log=open(out / "led3.log", "w"))
    with pytest.raises(ValueError, match="--ledger is for eth_ucy"):
        run_experiment("loss_ablation", out, "tiny", ledger=ledger)


def test_one_command_after_a_change_of_the_shipped_config_keeps_the_first_table(tiny_runs, monkeypatch, tmp_path):
    """The folder is named after the command's options: run again after the shipped config
    changed, it keeps the earlier table as ``<folder>@<its config digest>``; unchanged, it
    rewrites the table in place."""
    from imr.experiments import eth, run_experiment

    out, _ = tiny_runs
    where, empty = out / "digest", out / "digest-ledger"
    run_experiment("eth_ucy", where, "tiny", ledger=empty, recorded_only=True, log=open(out / "dg1.log", "w"))
    first = _results(where, "eth_ucy-recorded")["config_digest"]
    run_experiment("eth_ucy", where, "tiny", ledger=empty, recorded_only=True, log=open(out / "dg2.log", "w"))
    assert _results(where, "eth_ucy-recorded")["config_digest"] == first
    assert sorted(p.name for p in where.iterdir() if p.name != "work") == ["eth_ucy-recorded"]
    changed = tmp_path / "eth_ucy.yaml"
    changed.write_text(eth.ETH_CONFIG.read_text().replace("reverse: true", "reverse: false", 1))
    monkeypatch.setattr(eth, "ETH_CONFIG", changed)
    run_experiment("eth_ucy", where, "tiny", ledger=empty, recorded_only=True, log=open(out / "dg3.log", "w"))
    assert _results(where, "eth_ucy-recorded")["config_digest"] != first
    assert _results(where, f"eth_ucy-recorded@{first}")["config_digest"] == first
    assert "holds a table of another config" in (out / "dg3.log").read_text()


def test_eth_epochs_budget_sets_steps_per_scene_and_full_validation(tiny_runs):
    import dataclasses

    from imr.experiments.budgets import CONVERGED, PLATEAU, TINY
    from imr.experiments.eth import batches_per_epoch, eth_cache, eth_config
    from imr.experiments.runner import Workspace

    out, _ = tiny_runs
    ws = Workspace(out / "work" / "tiny", dataclasses.replace(TINY, eth_epochs=3, eth_val_batches=None), open(out / "e.log", "w"))
    caches = {s: eth_cache(ws, "zara1", s)[0] for s in ("train", "val", "test")}
    cfg = eth_config(ws, "zara1", caches, seed=2)
    n = batches_per_epoch(ws, caches["train"])
    assert cfg.trainer.max_steps == 3 * n and cfg.seed == 2 and cfg.trainer.limit_val_batches == 1.0
    assert CONVERGED.eth_seeds == (0, 1, 2) and CONVERGED.eth_epochs and CONVERGED.eth_val_batches is None
    # the plateau plan is the converged one with fewer epochs, nothing else: its tables compare
    assert PLATEAU.eth_epochs < CONVERGED.eth_epochs and PLATEAU.name != CONVERGED.name
    assert dataclasses.replace(PLATEAU, name=CONVERGED.name, eth_epochs=CONVERGED.eth_epochs,
                               eth_max_steps=CONVERGED.eth_max_steps) == CONVERGED
    with pytest.raises(ValueError, match="eth_protocol"):
        dataclasses.replace(TINY, eth_protocol="trajnet")


def test_eth_scene_subset_is_checked(tmp_path):
    from imr.experiments import run_experiment

    with pytest.raises(ValueError, match="subset"):
        run_experiment("eth_ucy", tmp_path, "tiny", scenes=["atlantis"])
    with pytest.raises(ValueError, match="eth_ucy"):
        run_experiment("loss_ablation", tmp_path, "tiny", scenes=["zara1"])
    with pytest.raises(ValueError, match="--protocol is for eth_ucy"):
        run_experiment("loss_ablation", tmp_path, "tiny", protocol="sgan")
    with pytest.raises(ValueError, match="--forms is for learning_curve"):
        run_experiment("loss_ablation", tmp_path, "tiny", forms=["paper"])
    with pytest.raises(ValueError, match="curve_forms"):
        run_experiment("learning_curve", tmp_path, "tiny", forms=["sideways"])
    assert not any(tmp_path.iterdir())  # checked before anything is made


def test_eth_queue_script_runs_its_jobs_into_the_ledger(tmp_path, shared_data):
    """scripts/eth_queue.sh: each job one `imr experiment` at one thread, recorded in the ledger,
    its output in OUT/queue-<job>.log, with ETH_QUEUE_SET's overrides on every job; a bad job kind
    is an error before anything runs."""
    import os
    import subprocess
    import sys

    from imr.paths import REPO_ROOT

    script = REPO_ROOT / "scripts" / "eth_queue.sh"
    env = {**os.environ, "ETH_QUEUE_BUDGET": "tiny", "PYTHON": sys.executable, "ETH_QUEUE_SET": "data.mirror=true"}
    bad = subprocess.run(["bash", str(script), str(tmp_path / "o"), str(tmp_path / "l"), "train:zara1:0"],
                         env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and "kind must be eth_ucy or abl" in bad.stderr
    done = subprocess.run(["bash", str(script), str(tmp_path / "out"), str(tmp_path / "ledger"), "eth_ucy:zara1:0,1",
                           "abl:zara1:loss=world:1"], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0 and "failed" not in done.stderr, done.stderr
    records = [json.loads(p.read_text()) for p in (tmp_path / "ledger").glob("*.json")]
    abouts = [r["about"] for r in records]
    # the seed ensembles of 0 and 1: of the runs, and of both views of each (mirror TTA)
    assert sorted(r["run"]["views"] for r in records if "seeds" in r["about"]) == [1, 2]
    ens = next(a for a in abouts if "seeds" in a)
    tta = [a for a in abouts if "seed" in a and "members" in a]  # each run's mirror TTA
    runs = sorted((a for a in abouts if "seed" in a and "members" not in a),
                  key=lambda a: (a["seed"], len(a["overrides"])))
    assert len(tta) == 2  # the eth_ucy runs; ablations have none
    assert ens["seeds"] == [0, 1] and len(ens["members"]) == 2
    assert [(a["scene"], a["seed"], a["budget"], a["machine"]["torch_threads"]) for a in runs] == [
        ("zara1", 0, "tiny", 1), ("zara1", 1, "tiny", 1), ("zara1", 1, "tiny", 1)]
    assert ["loss.regression=world" in a["overrides"] for a in runs] == [False, False, True]
    assert all("data.mirror=true" in a["overrides"] for a in abouts)  # ETH_QUEUE_SET: every job
    for job in ("eth_ucy_zara1_0_1", "abl_zara1_loss_world_1"):
        assert "wrote" in (tmp_path / "out" / f"queue-{job}.log").read_text()
