"""`imr.experiments.eth_ablation`: the val-only choice and the table, on hand-made runs (the
end-to-end run is in tests/test_experiments.py, tiny budget)."""

import math

import pytest

from imr.experiments.budgets import ETH_VARIANTS
from imr.experiments.eth_ablation import VARIANTS, ablation_of, ablation_table, best_val, choose, variant_summary


def _run(val_fde: list[float], test_fde: float, cpu: float | None = 100.0) -> dict:
    curve = [{"epoch": i + 1.0, "step": 10 * (i + 1), "minADE20": f / 2, "minFDE20": f} for i, f in enumerate(val_fde)]
    metrics = {"peers": {"minADE20": test_fde / 2, "minFDE20": test_fde, "jointFDE20": 2 * test_fde}}
    return {"curve": curve, "metrics": metrics, "train_cpu_seconds": cpu}


def test_best_val_is_the_first_lowest_validation_as_best_ckpt_keeps():
    curve = _run([0.5, 0.3, 0.4, 0.3], 1.0)["curve"]
    assert best_val(curve)["epoch"] == 2.0 and best_val([]) is None


def test_summary_averages_the_seeds_selected_epochs_and_the_test_metrics():
    s = variant_summary({"univ": {"runs": [_run([0.5, 0.3], 0.40), _run([0.2, 0.4], 0.50, cpu=300.0)]}})["univ"]
    assert s["seeds"] == 2 and s["val_epoch"] == 1.5
    assert s["val_minFDE20"] == pytest.approx(0.25) and s["val_minADE20"] == pytest.approx(0.125)
    mean, std = s["test_minFDE20"]
    assert mean == pytest.approx(0.45) and std == pytest.approx(math.sqrt(0.005))  # sample std of 0.40, 0.50
    assert s["train_cpu_seconds"] == 200.0
    unknown = variant_summary({"univ": {"runs": [_run([0.3], 0.4, cpu=None), _run([], 0.4)]}})["univ"]
    assert unknown["train_cpu_seconds"] is None and math.isnan(unknown["val_minFDE20"])


def test_the_choice_reads_val_only_averaged_over_scenes_and_per_ablation():
    runs = {  # val minFDE20 per scene, then test minFDE20 (deliberately ranked the other way)
        "loss=mode_world": {"zara1": ([0.34], 0.36), "univ": ([0.34], 0.44)},
        "loss=mode": {"zara1": ([0.36], 0.30), "univ": ([0.30], 0.40)},  # val mean 0.33: the lowest
        "loss=world": {"zara1": ([0.31], 0.50), "univ": ([0.40], 0.50)},  # best zara1 val, mean 0.355
        "width=32": {"zara1": ([0.40], 0.10), "univ": ([0.40], 0.10)},  # best test, worst val
        "width=64": {"zara1": ([0.35], 0.90), "univ": ([0.35], 0.90)},
    }
    summaries = {v: variant_summary({s: {"runs": [_run(val, test)]} for s, (val, test) in per.items()})
                 for v, per in runs.items()}
    chosen = choose(summaries)
    assert chosen == {"loss": "loss=mode", "width": "width=64"}
    table = ablation_table(summaries, chosen)
    assert table.count("(chosen)") == 4  # one mark per scene row of the two chosen variants
    assert "| loss | mode | `loss.regression=mode` | univ | 1 | 1.0 | 0.150 / 0.300 |" in table
    assert choose({"width=64": summaries["width=64"]}) == {}  # one variant: no choice
    # a variant without a val figure on one scene is never chosen
    summaries["loss=mode"]["univ"]["val_minFDE20"] = float("nan")
    assert choose(summaries)["loss"] == "loss=mode_world"


def test_a_variant_not_run_on_a_scene_is_shown_and_never_chosen():
    """``--recorded`` before every run is finished: a scene without runs is "not run" in the
    table and keeps its variant out of the choice; the others still compare."""
    summaries = {
        "anchor=kinematic": variant_summary({"zara1": {"runs": [_run([0.35], 0.38)]}, "univ": {"runs": [_run([0.30], 0.40)]}}),
        "anchor=none": variant_summary({"zara1": {"runs": []}, "univ": {"runs": [_run([0.20], 0.30)]}}),
    }
    empty = summaries["anchor=none"]["zara1"]
    assert empty["seeds"] == 0 and math.isnan(empty["val_minFDE20"]) and math.isnan(empty["test_minFDE20"][0])
    assert choose(summaries) == {"anchor": "anchor=kinematic"}  # anchor=none's univ is better, zara1 not run
    table = ablation_table(summaries, choose(summaries))
    assert "| anchor | none | `model.anchor=none` | zara1 | 0 | not run |" in table
    assert table.count("— (a scene not run)") == 2 and table.count("(chosen)") == 2


def test_every_variant_spells_its_factor_out_and_the_budget_lists_them():
    assert tuple(VARIANTS) == ETH_VARIANTS
    for name, overrides in VARIANTS.items():
        factors = {"loss": ("loss.regression",), "anchor": ("model.anchor",), "width": ("model.hidden_dim",),
                   "augment": ("data.mirror", "data.reverse")}[ablation_of(name)]
        assert any(o.startswith(f + "=") for o in overrides for f in factors), name
        if ablation_of(name) == "augment":  # both augmentations, so the config's default cannot leak in
            assert all(any(o.startswith(f + "=") for o in overrides) for f in factors), name
    # the same ablation's variants differ from each other
    for a in {ablation_of(v) for v in VARIANTS}:
        group = [VARIANTS[v] for v in VARIANTS if ablation_of(v) == a]
        assert len(set(group)) == len(group) >= 2


@pytest.mark.parametrize("budget", ["converged", "plateau"])
def test_the_converged_budgets_train_the_shipped_config(budget, tmp_path, monkeypatch):
    """The runs behind docs/results.md section 5 are ``configs/eth_ucy.yaml`` as shipped: its model,
    loss, optimiser and batch size, for its number of epochs (the plateau); the budget adds only
    paths, the step count those epochs make, validation cadence and the seed."""
    from imr.config import from_dict, load_yaml
    from imr.experiments import eth
    from imr.experiments.budgets import BUDGETS
    from imr.experiments.runner import Workspace
    from imr.training.run_config import RunConfig

    monkeypatch.setattr(eth, "batches_per_epoch", lambda ws, cache: 7)
    b = BUDGETS[budget]
    caches = {s: tmp_path / s for s in ("train", "val")}
    cfg = eth.eth_config(Workspace(tmp_path, b), "zara1", caches, seed=3)
    shipped = from_dict(RunConfig, load_yaml(eth.ETH_CONFIG))
    assert (cfg.model, cfg.loss, cfg.optim) == (shipped.model, shipped.loss, shipped.optim)
    assert cfg.data.batch_size == shipped.data.batch_size == b.eth_batch_size
    assert cfg.trainer.max_steps == 7 * b.eth_epochs and cfg.seed == 3
    if budget == "plateau":
        assert b.eth_epochs == shipped.trainer.max_epochs


def test_the_mixed_anchor_variant_keeps_ten_hand_set_anchors_and_frees_ten_worlds():
    from imr.config import apply_overrides, from_dict, load_yaml
    from imr.experiments.eth import ETH_CONFIG
    from imr.experiments.eth_ablation import VARIANTS
    from imr.model.anchors import HYPOTHESES
    from imr.training.run_config import RunConfig

    cfg = from_dict(RunConfig, apply_overrides(load_yaml(ETH_CONFIG), list(VARIANTS["anchor=mixed"])))
    hyp = cfg.model.anchor_hypotheses
    assert cfg.model.anchor == "kinematic" and len(hyp) == cfg.model.num_modes == 20
    assert hyp[:10] == HYPOTHESES[:10] and set(hyp[10:]) == {(0.0, 0.0)}
