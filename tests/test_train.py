"""Training machinery: param groups, schedule, determinism, overfitting, resume, DDP, NaN."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
import yaml
from torch import nn

import imr.training.module
from imr.inference.checkpoint import safe_torch_load
from imr.config import to_dict
from imr.training.datamodule import EpochSampler, MissingCacheError
from imr.training.module import NonFiniteLossError
from imr.training.optim import build_optimizer, param_groups, warmup_cosine
from imr.training.train import train

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import synth_cache, tiny_config  # noqa: E402


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """Two synthetic AV2 scenes (`imr synth` + `imr prep`)."""
    return synth_cache(tmp_path_factory.mktemp("synth"), num=2)


class Recorder(pl.Callback):
    """Training losses per step, and the model weights at the start."""

    def __init__(self):
        self.losses: list[float] = []
        self.initial: dict[str, torch.Tensor] = {}

    def on_train_start(self, trainer, module):
        self.initial = {k: v.detach().clone() for k, v in module.model.state_dict().items()}

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
        if outputs and "loss" in outputs:  # skipped batches give no output
            self.losses.append(float(outputs["loss"]))


class Crash(pl.Callback):
    """Simulates a kill: raises before the training batch of global step ``at``."""

    def __init__(self, at: int):
        self.at = at

    def on_train_batch_start(self, trainer, module, batch, batch_idx):
        if trainer.global_step == self.at:
            raise RuntimeError("simulated kill")


def final_weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return safe_torch_load(run_dir / "checkpoints" / "last.ckpt")["state_dict"]


# --- optimiser groups and schedule -----------------------------------------------------------
class _Toy(nn.Module):
    no_weight_decay = ("mode_embedding", "freqs", "gate")
    weight_decay_params = ("mix",)

    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(4, 4)
        self.norm = nn.LayerNorm(4)
        self.table = nn.Embedding(3, 4)
        self.lstm = nn.LSTM(4, 4)
        self.attn = nn.MultiheadAttention(4, 2)
        self.mode_embedding = nn.Parameter(torch.randn(6, 4))
        self.freqs = nn.Parameter(torch.randn(2, 8))
        self.gate = nn.Parameter(torch.ones(4))
        self.mix = nn.Parameter(torch.randn(4, 4))
        self.frozen = nn.Parameter(torch.randn(4, 4), requires_grad=False)
        self.alias = self.lin  # shared module: its params must appear once


def test_param_groups_by_owning_module():
    m = _Toy()
    decay, no_decay = param_groups(m, 0.1)
    assert decay["weight_decay"] == 0.1 and no_decay["weight_decay"] == 0.0
    assert set(decay["names"]) == {
        "lin.weight", "lstm.weight_ih_l0", "lstm.weight_hh_l0", "attn.in_proj_weight",
        "attn.out_proj.weight", "mix",
    }
    assert set(no_decay["names"]) == {
        "lin.bias", "norm.weight", "norm.bias", "table.weight", "lstm.bias_ih_l0",
        "lstm.bias_hh_l0", "mode_embedding", "freqs", "gate", "attn.in_proj_bias",
        "attn.out_proj.bias"}
    ids = [id(p) for g in (decay, no_decay) for p in g["params"]]
    trainable = [p for p in m.parameters() if p.requires_grad]
    assert len(ids) == len(set(ids)) == len(trainable)


def test_an_undeclared_bare_parameter_is_an_error_that_names_it():
    from imr.training.optim import UndeclaredParameterError

    class Custom(nn.Module):
        def __init__(self):
            super().__init__()
            self.query_embedding = nn.Parameter(torch.zeros(3, 4))  # a name is not a rule

    with pytest.raises(UndeclaredParameterError, match=r"Custom\.query_embedding.*no_weight_decay"):
        param_groups(Custom(), 0.1)


def test_param_groups_of_the_real_model_at_the_paper_config():
    """Every parameter of `IMR` at configs/av2.yaml, listed: nothing embedding-like decays
    (mode / step embeddings, scorer token, Fourier frequencies, embedding tables, norms,
    biases), every weight matrix of a Linear or the LSTM does."""
    from imr.model.imr import IMR
    from imr.training.run_config import load_run_config

    cfg = load_run_config(Path(__file__).parents[1] / "configs" / "av2.yaml")
    model = IMR(cfg.model)
    decay, no_decay = param_groups(model, 0.1)
    owner = dict(model.named_modules())
    spared = set(no_decay["names"])
    for name, p in model.named_parameters():
        module, attr = owner[name.rpartition(".")[0]], name.rpartition(".")[2]
        matrix = isinstance(module, (nn.Linear, nn.LSTM)) and "weight" in attr
        assert (name in spared) != matrix, name
    for must in ("decoder.query_init.mode_emb", "decoder.traj_encoder.step_emb",
                 "decoder.scorer.token", "agent_encoder.x_emb.freqs",
                 "decoder.query_init.role_emb.weight", "decoder.traj_encoder.lstm.bias_ih_l0"):
        assert must in spared, must
    assert "decoder.traj_encoder.lstm.weight_hh_l0" in decay["names"]
    assert len(decay["names"]) + len(spared) == sum(1 for _ in model.parameters())


def test_fused_adamw_takes_the_same_steps_as_the_loop():
    """`build_optimizer` picks the fused kernel on the CPU; five steps of it on the real model's
    groups (decay and no decay) land where five steps of the per-tensor loop do."""
    from imr.model.imr import IMR
    from imr.training.run_config import load_run_config

    cfg = load_run_config(Path(__file__).parents[1] / "configs" / "demo.yaml")
    torch.manual_seed(0)
    a = IMR(cfg.model)
    b = IMR(cfg.model)
    b.load_state_dict(a.state_dict())
    start = [p.detach().clone() for p in a.parameters()]
    fused = build_optimizer(a, 1e-2, 0.1, (0.9, 0.999), 1e-8)
    loop = torch.optim.AdamW(param_groups(b, 0.1), lr=1e-2, betas=(0.9, 0.999), eps=1e-8, foreach=False)
    assert fused.defaults["fused"] and not loop.defaults["fused"]
    g = torch.Generator().manual_seed(1)
    for _ in range(5):
        for pa, pb in zip(a.parameters(), b.parameters()):
            pa.grad = torch.randn(pa.shape, generator=g)
            pb.grad = pa.grad.clone()
        fused.step()
        loop.step()
    for (name, pa), pb, p0 in zip(a.named_parameters(), b.parameters(), start):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6, msg=name)
        assert (pa - p0).abs().max() > 1e-3, f"{name} did not move"


def test_warmup_cosine_hand_values():
    f = warmup_cosine(total_steps=10, warmup_steps=0, base_lr=1.0, eta_min=0.2)
    assert f(0) == pytest.approx(1.0)
    assert f(5) == pytest.approx(0.2 + 0.8 * 0.5)
    assert f(10) == pytest.approx(0.2) and f(20) == pytest.approx(0.2)
    g = warmup_cosine(total_steps=12, warmup_steps=2, base_lr=1.0, eta_min=0.0)
    assert [g(0), g(1), g(2)] == pytest.approx([0.5, 1.0, 1.0])
    assert g(7) == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.5)))


def test_epoch_sampler_shards_disjoint_and_resumes():
    full = EpochSampler(7, shuffle=True, seed=3)
    full.set_epoch(2)
    shards = []
    for r in range(2):
        s = EpochSampler(7, shuffle=True, seed=3, rank=r, world_size=2)
        s.set_epoch(2)
        shards.append(list(s))
        assert len(s) == 4
    assert sorted(set(shards[0]) | set(shards[1])) == list(range(7))  # every item, padded to 8
    assert list(full) != list(range(7))
    other = EpochSampler(7, shuffle=True, seed=3)
    other.set_epoch(3)
    assert list(other) != list(full)  # reshuffled per epoch
    full.start = 3
    assert list(full) == full.indices()[3:] and len(full) == 7


# --- runs --------------------------------------------------------------------------------
def test_missing_cache_says_how_to_build(tmp_path):
    cfg = tiny_config(tmp_path / "nope", tmp_path / "runs")
    with pytest.raises(MissingCacheError, match=r"nope.*imr prep"):
        train(cfg)


def test_same_seed_same_losses(cache, tmp_path):
    runs = []
    for seed in (0, 0, 1):
        rec = Recorder()
        cfg = tiny_config(cache, tmp_path, ["trainer.max_steps=3", "trainer.limit_val_batches=0", f"seed={seed}"])
        train(cfg, callbacks=[rec])
        runs.append(rec.losses)
    assert len(runs[0]) == 3 and all(math.isfinite(v) for v in runs[0])
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


def _min_ade(model: nn.Module, cache: Path) -> float:
    """Mean over predicted agents of the best-of-K average displacement on the first scene."""
    from imr.data.cache import SceneCache
    from imr.data.dataset import collate

    batch = collate([SceneCache(cache)[0]])
    with torch.no_grad():
        loc = model.eval()(batch).loc[-1]  # [1, A, K, T_f, 2]
    valid = (batch.target_valid & batch.predict_mask[..., None])[:, :, None]  # [1, A, 1, T_f]
    err = torch.where(valid, (loc - batch.target[:, :, None]).norm(dim=-1), 0.0).sum(-1)  # [1, A, K]
    ade = err / valid.sum(-1).clamp(min=1)
    return float(ade.amin(-1)[batch.predict_mask].mean())


def test_overfits_one_scene(cache, tmp_path, one_torch_thread):
    """A tiny model memorises one scene in 80 steps: its best-of-K displacement error falls by at
    least two thirds (measured: 24.1 -> 5.0 m on one thread, -> 6.2 m on two, whose float
    reductions differ) and its loss by at least half (30.3 -> 11.1). The
    error is the scale-free check: the Laplace NLL has no zero and its starting value depends
    on the scales the heads start from, so a fixed "% of the loss" means little alone.
    With ``keep_epoch_checkpoints=false`` its 80 one-batch epochs write last.ckpt only (best.ckpt
    has no val metric to rank by), half the checkpoint writes that took 48 of the test's 84 s."""
    from imr.inference.checkpoint import load_model
    from imr.model.imr import IMR

    rec = Recorder()
    cfg = tiny_config(cache, tmp_path, [
        "trainer.max_steps=80", "trainer.limit_val_batches=0", "trainer.limit_train_batches=1",
        "optim.lr=0.04", "optim.scheduler=constant", "optim.weight_decay=0.0", "model.dropout=0.0",
        "data.shuffle=false", "trainer.max_epochs=-1", "trainer.keep_epoch_checkpoints=false",
    ])
    run = train(cfg, callbacks=[rec])
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["last.ckpt"]
    untrained = IMR(cfg.model)
    untrained.load_state_dict(rec.initial)
    before, after = _min_ade(untrained, cache), _min_ade(load_model(run / "checkpoints" / "last.ckpt"), cache)
    assert after <= before / 3, (before, after)
    first, last = rec.losses[0], min(rec.losses[-3:])
    assert first - last >= 0.5 * abs(first), rec.losses


def test_killed_mid_epoch_resumes_to_identical_weights(cache, tmp_path):
    # 2 scenes, batch 1 -> 2 steps per epoch; 3 epochs; dropout on, shuffled order.
    common = ["trainer.max_epochs=3", "trainer.checkpoint_every_n_steps=1", "model.dropout=0.2"]
    ref = train(tiny_config(cache, tmp_path, common), run_dir=tmp_path / "ref")
    crashed = tmp_path / "crashed"
    with pytest.raises(RuntimeError, match="simulated kill"):
        train(tiny_config(cache, tmp_path, common), run_dir=crashed, callbacks=[Crash(at=3)])
    mid = safe_torch_load(crashed / "checkpoints" / "last.ckpt")
    assert mid["global_step"] == 3 and mid["loops"]["fit_loop"]["state_dict"]["combined_loader"][0]["batches"] == 1
    train(tiny_config(cache, tmp_path, common), resume=crashed)
    a, b = final_weights(ref), final_weights(crashed)
    end = safe_torch_load(crashed / "checkpoints" / "last.ckpt")
    assert end["global_step"] == 6
    # both clocks span the resume: the final figures include the killed call's seconds
    assert 0 < mid["train_cpu_seconds"] < end["train_cpu_seconds"] and 0 < mid["train_seconds"] < end["train_seconds"]
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert {p.name for p in (crashed / "checkpoints").iterdir()} >= {"last.ckpt", "best.ckpt", "epoch=2.ckpt"}
    assert not [p for p in (crashed / "checkpoints").iterdir() if p.name.endswith(".tmp")]


def test_without_epoch_checkpoints_last_ckpt_is_still_written_every_epoch(cache, tmp_path):
    """``trainer.keep_epoch_checkpoints=false`` keeps no epoch=N.ckpt, but a run killed in its third
    one-batch epoch still resumes from the second epoch's last.ckpt (Lightning writes ``save_last``
    at an epoch's end only after a top-k save, which an empty top-k never makes)."""
    cfg = tiny_config(cache, tmp_path, ["trainer.max_epochs=-1", "trainer.max_steps=3", "trainer.limit_train_batches=1",
                                        "trainer.limit_val_batches=0", "trainer.keep_epoch_checkpoints=false"])
    run = tmp_path / "killed"
    with pytest.raises(RuntimeError, match="simulated kill"):
        train(cfg, run_dir=run, callbacks=[Crash(at=2)])
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["last.ckpt"]
    assert safe_torch_load(run / "checkpoints" / "last.ckpt")["global_step"] == 2
    train(cfg, resume=run)
    assert safe_torch_load(run / "checkpoints" / "last.ckpt")["global_step"] == 3
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["last.ckpt"]


def _nan_after(monkeypatch, bad_steps: set[int]):
    """Make the loss NaN on the training calls numbered in ``bad_steps`` (0-based)."""
    real, calls = imr.training.module.compute_loss, {"n": 0}

    def patched(pred, batch, cfg, step=None):
        out = real(pred, batch, cfg, step)
        if torch.is_grad_enabled():
            if calls["n"] in bad_steps:
                out = dict(out, loss=out["loss"] * float("nan"))
            calls["n"] += 1
        return out

    monkeypatch.setattr(imr.training.module, "compute_loss", patched)


def test_nan_loss_error_names_the_scenarios(cache, tmp_path, monkeypatch):
    _nan_after(monkeypatch, {1})
    cfg = tiny_config(cache, tmp_path, ["trainer.max_steps=3", "trainer.limit_val_batches=0", "data.batch_size=2"])
    from imr.data.cache import SceneCache

    ids = SceneCache(cache).scenario_ids
    with pytest.raises(NonFiniteLossError) as e:
        train(cfg)
    assert all(i in str(e.value) for i in ids) and "step 1" in str(e.value)


def test_nan_loss_skip_counts_and_leaves_weights(cache, tmp_path, monkeypatch):
    _nan_after(monkeypatch, {0, 1, 2})
    rec = Recorder()
    cfg = tiny_config(cache, tmp_path, ["trainer.max_steps=3", "trainer.limit_val_batches=0", "nonfinite_loss=skip"])
    run = train(cfg, callbacks=[rec], run_dir=tmp_path / "skip")
    ckpt = safe_torch_load(run / "checkpoints" / "last.ckpt")
    assert ckpt["imr_skipped_batches"] == 3 and rec.losses == []
    final = {k[len("model."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("model.")}
    assert final.keys() == rec.initial.keys()
    assert all(torch.equal(final[k], rec.initial[k]) for k in final)  # no update from skipped batches
    assert "train/skipped_batches" in (run / "csv" / "metrics.csv").read_text()


def test_ddp_two_cpu_processes(cache, tmp_path):
    cfg = tiny_config(cache, tmp_path, ["trainer.max_epochs=1", "trainer.strategy=ddp", "trainer.devices=2"])
    path = tmp_path / "ddp.yaml"
    path.write_text(yaml.safe_dump(to_dict(cfg)))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-m", "imr.cli", "train", "--config", str(path), "--run-dir", str(tmp_path / "ddp")],
        capture_output=True, text=True, timeout=300, env=env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = safe_torch_load(tmp_path / "ddp" / "checkpoints" / "last.ckpt")
    assert ckpt["global_step"] == 1  # 2 scenes over 2 ranks at batch 1: one step per epoch
    assert "val/minFDE6" in (tmp_path / "ddp" / "csv" / "metrics.csv").read_text()


def test_trainer_keeps_lightning_info_but_drops_the_litlogger_tip(tmp_path, capfd):
    import logging

    from imr.training.train import build_trainer

    log = logging.getLogger("lightning.pytorch.utilities.rank_zero")
    handler = logging.StreamHandler()  # what a user's console shows, whatever Lightning set up
    log.addHandler(handler)
    try:
        build_trainer(tiny_config(tmp_path / "cache", tmp_path / "runs"), tmp_path / "run")
    finally:
        log.removeHandler(handler)
    err = capfd.readouterr().err
    assert "GPU available" in err and "litlogger" not in err


def test_trainer_silences_lightnings_leafspec_deprecation_only(tmp_path):
    import warnings

    from lightning.pytorch.utilities._pytree import _tree_flatten

    from imr.training.train import build_trainer

    build_trainer(tiny_config(tmp_path / "cache", tmp_path / "runs"), tmp_path / "run")
    with warnings.catch_warnings(record=True) as seen:  # entering re-arms shown warnings
        _tree_flatten(1.0)  # builds a LeafSpec, as Lightning does on every fit
        warnings.warn("another FutureWarning", FutureWarning)
    messages = [str(w.message) for w in seen]
    assert not any("LeafSpec" in m for m in messages)
    assert "another FutureWarning" in messages


def test_train_clock_marks_the_cpu_seconds_of_a_checkpoint_from_before_it_unknown():
    from imr.training.train import TrainClock

    clock = TrainClock()
    clock.load_state_dict({"seconds": 12.5})  # a checkpoint written before the CPU clock
    assert clock.seconds == 12.5 and math.isnan(clock.cpu_seconds)
    clock.load_state_dict({"seconds": 12.5, "cpu_seconds": 3.0})
    ckpt: dict = {}
    clock.on_train_start(None, None)
    clock.on_save_checkpoint(None, None, ckpt)
    assert ckpt["train_seconds"] >= 12.5 and ckpt["train_cpu_seconds"] >= 3.0


def test_every_epoch_checkpoint_already_counts_that_epochs_score_among_the_best(cache, tmp_path):
    """A run resumed from last.ckpt must remember the best epoch so far, or a later, worse epoch
    overwrites best.ckpt: the monitored state inside epoch=N.ckpt / last.ckpt includes epoch N."""
    import csv

    cfg = tiny_config(cache, tmp_path, ["trainer.max_epochs=2"])
    run = train(cfg, run_dir=tmp_path / "run")
    rows = list(csv.DictReader(open(run / "csv" / "metrics.csv")))
    scores = [float(r[cfg.trainer.monitor]) for r in rows if r.get(cfg.trainer.monitor)]
    assert len(scores) == 2
    for n, name in ((0, "epoch=0.ckpt"), (1, "epoch=1.ckpt"), (1, "last.ckpt")):
        states = safe_torch_load(run / "checkpoints" / name)["callbacks"]
        (best,) = [v for k, v in states.items() if k.startswith("ModelCheckpoint") and "'monitor': None" not in k]
        assert best["best_model_score"] is not None, name
        assert float(best["best_model_score"]) == pytest.approx(min(scores[: n + 1]), abs=1e-6), name
