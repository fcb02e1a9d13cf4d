"""Checkpoint safety: crafted pickles are refused, writes are atomic, export is weights only."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from imr.inference.checkpoint import (UnsafeCheckpointError, atomic_torch_save, export_weights, load_model,
                            safe_torch_load)
from imr.config import to_dict
from imr.model.config import ModelConfig
from imr.model.imr import IMR

from train_helpers import TINY_MODEL


class _RunsCode:
    """Unpickling this calls os.system: what a malicious checkpoint would do."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _fake_ckpt(tmp_path: Path) -> dict:
    cfg = ModelConfig(**TINY_MODEL.fields())
    model = IMR(cfg)
    return {"state_dict": {f"model.{k}": v for k, v in model.state_dict().items()},
            "imr_config": {"model": to_dict(cfg)}, "epoch": 0, "global_step": 1}


@pytest.mark.parametrize("loader", [safe_torch_load, load_model, lambda p: export_weights(p, p.with_suffix(".safetensors"))])
def test_crafted_checkpoint_is_refused_and_runs_nothing(tmp_path, loader):
    marker = tmp_path / "pwned"
    ckpt = _fake_ckpt(tmp_path)
    ckpt["payload"] = _RunsCode(marker)
    path = tmp_path / "evil.ckpt"
    torch.save(ckpt, path)  # torch.save pickles the payload as is
    with pytest.raises(UnsafeCheckpointError, match="evil.ckpt.*refused"):
        loader(path)
    assert not marker.exists()
    assert not path.with_suffix(".safetensors").exists()


def test_export_writes_weights_only_and_reloads_the_same_model(tmp_path):
    path = tmp_path / "good.ckpt"
    atomic_torch_save(_fake_ckpt(tmp_path), path)
    assert [p.name for p in tmp_path.iterdir()] == ["good.ckpt"]  # no temporary left behind
    out = export_weights(path, tmp_path / "w.safetensors")
    tensors = load_file(str(out))
    assert all(isinstance(v, torch.Tensor) for v in tensors.values())
    a, b = load_model(path), load_model(out)
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    assert a.cfg == b.cfg == ModelConfig(**TINY_MODEL.fields())


def test_failed_atomic_save_keeps_the_previous_file(tmp_path):
    path = tmp_path / "last.ckpt"
    atomic_torch_save({"x": torch.ones(2)}, path)
    with pytest.raises(Exception):
        atomic_torch_save({"x": _Unpicklable()}, path)
    assert torch.equal(safe_torch_load(path)["x"], torch.ones(2))
    assert [p.name for p in tmp_path.iterdir()] == ["last.ckpt"]


class _Unpicklable:
    def __reduce__(self):
        raise RuntimeError("cannot pickle")


def test_weights_saved_before_angle_embedding_load_as_trained(tmp_path):
    """A checkpoint whose stored config predates ``angle_embedding`` was trained with the raw-angle
    ("linear") embedding: it loads as that model (same outputs), and today's default would not fit."""
    cfg = ModelConfig(**TINY_MODEL.fields(), angle_embedding="linear")
    torch.manual_seed(0)
    model = IMR(cfg)
    stored = to_dict(cfg)
    del stored["angle_embedding"]
    path = tmp_path / "old.ckpt"
    atomic_torch_save({"state_dict": {f"model.{k}": v for k, v in model.state_dict().items()},
                       "imr_config": {"model": stored}, "epoch": 0, "global_step": 1}, path)
    loaded = load_model(path)
    assert loaded.cfg == cfg
    sa, sb = model.state_dict(), loaded.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    today = IMR(ModelConfig(**TINY_MODEL.fields())).state_dict()
    assert any(today[k].shape != sa[k].shape for k in sa)  # the periodic form has other shapes
