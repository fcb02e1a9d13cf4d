"""The seed ensemble and the mirror TTA of the ``eth_ucy`` experiment (`imr.experiments.eth_ensemble`)
at budget ``tiny``: scored beside its members, recorded in the run ledger, reused without its
k-means, shown by ``--recorded``, left out (not guessed) where neither its record nor its members'
files are at hand."""

from __future__ import annotations

import json

import numpy as np

from imr.experiments.eth_report import ENSEMBLE_ROW, ENSEMBLE_TTA_ROW, TTA_ROW


def _results(out, prefix: str) -> dict:
    (path,) = (out).glob(f"{prefix}*/results.json")
    return json.loads(path.read_text())


def _forbid(monkeypatch, module, name: str, what: str) -> None:
    def forbidden(*a, **k):
        raise AssertionError(what)

    monkeypatch.setattr(module, name, forbidden)


def test_seed_ensemble_is_scored_recorded_and_reused(tmp_path, shared_data, monkeypatch):
    import imr.experiments.eth_ensemble
    import imr.pipeline.stages
    from imr.experiments import run_experiment
    from imr.experiments.eth_ensemble import ensemble_key

    out, ledger = tmp_path / "out", tmp_path / "ledger"
    log = open(tmp_path / "log", "w")
    real_ensemble = imr.experiments.eth_ensemble.ensemble
    merged: list[list[str]] = []  # the sources of each merge's inputs

    def counting(psets, **kw):
        merged.append([p.source for p in psets])
        return real_ensemble(psets, **kw)

    monkeypatch.setattr(imr.experiments.eth_ensemble, "ensemble", counting)
    md = run_experiment("eth_ucy", out, "tiny", seeds=[0, 1], ledger=ledger, log=log).read_text()
    monkeypatch.setattr(imr.experiments.eth_ensemble, "ensemble", real_ensemble)
    scene = _results(out, "eth_ucy-seeds=0+1")["per_scene"]["zara1"]
    ens, ens_tta, runs = scene["ensemble"], scene["ensemble_tta"], scene["runs"]
    assert ens["seeds"] == [0, 1] and ens["params"]["num_clusters"] == 20 and ens["seconds"] > 0
    assert ens["views"] == 1 and ens_tta["views"] == 2 and ens_tta["seeds"] == [0, 1]
    for proto in ("peers", "sgan"):
        for e in (ens, ens_tta):
            m = e["metrics"][proto]
            assert m["num_pedestrians"] == runs[0]["metrics"][proto]["num_pedestrians"] and m["num_worlds"] == 20
            assert not any(k.startswith("joint") for k in m)  # per pedestrian only
            assert m["minADE20"] <= m["minADE20_av2"] and m["minFDE20"] <= m["minFDE1"]
        assert ens_tta["metrics"][proto]["minADE20"] != ens["metrics"][proto]["minADE20"]
    # merges: the two seeds (2 files), each run's TTA (2), and both views of both seeds (4: two mirrored)
    sizes = sorted(len(m) for m in merged)
    assert sizes == [2, 2, 2, 4]
    (four,) = [m for m in merged if len(m) == 4]
    assert sum(src.endswith("[mirror]") for src in four) == 2 and len(set(four)) == 4
    assert f"| {ENSEMBLE_ROW} |" in md and f"| {ENSEMBLE_TTA_ROW} |" in md and "Seed ensembles" in md
    assert "0+1, 2 views each" in md
    records = {p.stem: json.loads(p.read_text()) for p in ledger.glob("*.json")}
    run_keys = sorted(k for k, r in records.items() if "seed" in r["about"] and "members" not in r["about"])
    assert len(run_keys) == 2 and ensemble_key(run_keys) in records
    assert records[ensemble_key(run_keys)]["about"]["members"] == run_keys
    assert ensemble_key(run_keys, views=True) != ensemble_key(run_keys)
    assert records[ensemble_key(run_keys, views=True)]["about"]["members"] == run_keys

    # again: runs and ensemble reused, neither training nor k-means
    _forbid(monkeypatch, imr.pipeline.stages, "train", "a finished run was trained again")
    _forbid(monkeypatch, imr.experiments.eth_ensemble, "ensemble", "the ensemble was merged again")
    run_experiment("eth_ucy", out, "tiny", seeds=[0, 1], log=log)  # no ledger: its own predictions file
    assert _results(out, "eth_ucy-seeds=0+1")["per_scene"]["zara1"]["ensemble"]["metrics"] == ens["metrics"]
    fresh = tmp_path / "fresh"
    run_experiment("eth_ucy", fresh, "tiny", seeds=[0, 1], ledger=ledger, recorded_only=True, log=log)
    recorded = _results(fresh, "eth_ucy-")["per_scene"]["zara1"]
    assert recorded["ensemble"]["metrics"] == ens["metrics"] and recorded["ensemble"]["ledger"]["recorded"]
    assert recorded["ensemble_tta"]["metrics"] == ens_tta["metrics"] and recorded["ensemble_tta"]["views"] == 2

    # without its record: left out where the members' files are not here, recomputed where they are
    (ledger / f"{ensemble_key(run_keys)}.json").unlink()
    md = run_experiment("eth_ucy", fresh / "b", "tiny", seeds=[0, 1], ledger=ledger, log=log).read_text()
    assert _results(fresh / "b", "eth_ucy-seeds=0+1")["per_scene"]["zara1"]["ensemble"] is None
    assert ENSEMBLE_ROW not in md
    monkeypatch.setattr(imr.experiments.eth_ensemble, "ensemble", real_ensemble)
    (out / "work" / "tiny" / "predictions").rename(tmp_path / "moved")  # the folders stay, the files go
    run_experiment("eth_ucy", out, "tiny", seeds=[0, 1], ledger=ledger, log=log)
    again = _results(out, "eth_ucy-seeds=0+1")["per_scene"]["zara1"]["ensemble"]
    assert again["metrics"] == ens["metrics"]  # the members re-predicted from best.ckpt, same k-means
    assert (ledger / f"{ensemble_key(run_keys)}.json").is_file()

    # one seed: no ensemble
    run_experiment("eth_ucy", out, "tiny", seeds=[1], log=log)
    assert _results(out, "eth_ucy-seeds=1")["per_scene"]["zara1"]["ensemble"] is None

    # another sitting, another workspace (seeds 0 and 1 have records but no folders here):
    # the recorded ensemble of 0 and 1 stands in for the three seeds' ...
    monkeypatch.undo()  # training allowed again
    other = tmp_path / "other"
    run_experiment("eth_ucy", other, "tiny", seeds=[0, 1, 2], ledger=ledger, log=log)
    part = _results(other, "eth_ucy-seeds=0+1+2")["per_scene"]["zara1"]["ensemble"]
    assert part["seeds"] == [0, 1] and part["metrics"] == ens["metrics"]
    # ... and without it, the seeds trained here are merged (2 and 3), recorded, and shown by --recorded
    (ledger / f"{ensemble_key(run_keys)}.json").unlink()
    run_experiment("eth_ucy", other, "tiny", seeds=[0, 1, 2, 3], ledger=ledger, log=log)
    part = _results(other, "eth_ucy-seeds=0+1+2+3")["per_scene"]["zara1"]["ensemble"]
    assert part["seeds"] == [2, 3] and part["metrics"] != ens["metrics"]
    run_experiment("eth_ucy", fresh / "c", "tiny", seeds=[0, 1, 2, 3], ledger=ledger, recorded_only=True, log=log)
    recorded = _results(fresh / "c", "eth_ucy-")["per_scene"]["zara1"]["ensemble"]
    assert recorded["seeds"] == [2, 3] and recorded["metrics"] == part["metrics"]


def test_ensemble_key_ignores_member_order_only():
    from imr.experiments.eth_ensemble import ensemble_key

    assert ensemble_key(["a", "b"]) == ensemble_key(["b", "a"])
    assert ensemble_key(["a", "b"]) != ensemble_key(["a", "c"]) != ensemble_key(["a"])
    assert ensemble_key(["a", "b"]) != ensemble_key(["a", "b"], kmeans="sklearn")  # another merge, another key


def test_mirror_tta_merges_two_views_is_recorded_and_reused(tmp_path, shared_data, monkeypatch):
    import imr.experiments.eth_ensemble
    from imr.experiments import run_experiment
    from imr.experiments.eth_ensemble import mirror_tta_key
    from imr.inference.predictions import read_predictions
    from imr.pipeline.markers import read_marker

    out, ledger = tmp_path / "out", tmp_path / "ledger"
    log = open(tmp_path / "log", "w")
    md = run_experiment("eth_ucy", out, "tiny", seeds=[0], ledger=ledger, log=log).read_text()
    (run,) = _results(out, "eth_ucy-seeds=0")["per_scene"]["zara1"]["runs"]
    tta = run["mirror_tta"]
    assert tta["seed"] == 0 and tta["seconds"] > 0 and tta["params"]["num_clusters"] == 20
    for proto in ("peers", "sgan"):
        m, alone = tta["metrics"][proto], run["metrics"][proto]
        assert m["num_pedestrians"] == alone["num_pedestrians"] and m["num_worlds"] == 20
        assert m["minADE20"] != alone["minADE20"]  # a second view, not the first one twice
    assert f"| {TTA_ROW} |" in md and "Mirror test-time augmentation" in md
    # the two views: the plain file and one made on the mirror images (another key, other trajectories)
    files = {read_marker(p)["key"]: p for p in (out / "work" / "tiny" / "predictions").glob("*.parquet")
             if read_marker(p) and "imr:" in read_predictions(p).source}
    views = {read_predictions(p).source.endswith("[mirror]"): read_predictions(p) for p in files.values()}
    assert set(views) == {False, True}
    plain, mirrored = views[False], views[True]
    assert plain.scenario_ids == mirrored.scenario_ids
    assert not np.allclose(plain.scenes[0].trajectory, mirrored.scenes[0].trajectory)
    # recorded under the run's key, reused without the k-means, shown by --recorded
    records = {p.stem: json.loads(p.read_text()) for p in ledger.glob("*.json")}
    (run_key,) = [k for k, r in records.items() if "members" not in r["about"]]
    assert records[mirror_tta_key(run_key)]["about"]["members"] == [run_key]
    _forbid(monkeypatch, imr.experiments.eth_ensemble, "ensemble", "the views were merged again")
    run_experiment("eth_ucy", tmp_path / "fresh", "tiny", seeds=[0], ledger=ledger, recorded_only=True, log=log)
    again = _results(tmp_path / "fresh", "eth_ucy-")["per_scene"]["zara1"]["runs"][0]["mirror_tta"]
    assert again["metrics"] == tta["metrics"] and again["ledger"]["recorded"]
    # a record of the scikit-learn merge (its older key) is read too
    current, old_key = ledger / f"{mirror_tta_key(run_key)}.json", mirror_tta_key(run_key, kmeans="sklearn")
    legacy = ledger / f"{old_key}.json"
    legacy.write_text(json.dumps({**json.loads(current.read_text()), "key": old_key}))
    current.rename(tmp_path / "current.json")
    run_experiment("eth_ucy", tmp_path / "fresh2", "tiny", seeds=[0], ledger=ledger, recorded_only=True, log=log)
    again = _results(tmp_path / "fresh2", "eth_ucy-")["per_scene"]["zara1"]["runs"][0]["mirror_tta"]
    assert again["metrics"] == tta["metrics"]
    legacy.unlink()
    (tmp_path / "current.json").rename(current)
    # without the record and without the run's folder: left out, not guessed
    (ledger / f"{mirror_tta_key(run_key)}.json").unlink()
    md = run_experiment("eth_ucy", tmp_path / "other", "tiny", seeds=[0], ledger=ledger, log=log).read_text()
    assert _results(tmp_path / "other", "eth_ucy-seeds=0")["per_scene"]["zara1"]["runs"][0]["mirror_tta"] is None
    assert TTA_ROW not in md
