"""`RunConfig`: everything one ``imr train`` run needs, as frozen dataclasses.

One dataclass per concern (data, model, loss, optimiser, trainer); the YAML files in
``configs/`` mirror them and are loaded with `load_run_config` (unknown keys are errors that
name the dotted key). Defaults are the paper recipe; ``configs/av2.yaml`` writes it out.

Lightning conventions kept as they are: an *integer* ``limit_*_batches`` /
``val_check_interval`` counts batches, a *float* is a fraction of the epoch (``1`` is one
batch, ``1.0`` the whole epoch).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from imr.config import ConfigError, load_config
from imr.training.loss import LossConfig
from imr.model.config import ModelConfig

# Validation metrics (lower is better) a run can pick best.ckpt by: "val/<name><K>" with K
# the model's num_modes or 1, as logged by imr.evaluation.metrics_torch.ForecastMetrics.
MONITOR_NAMES = ("avgBrierMinFDE", "avgMinFDE", "avgMinADE", "actorMR", "brier-minFDE", "minFDE", "minADE", "MR")
_MONITOR_RE = re.compile(r"val/(" + "|".join(map(re.escape, MONITOR_NAMES)) + r")(\d+)")


@dataclass(frozen=True)
class DataConfig:
    """Where the scene caches are and how they are batched."""

    source: Literal["av2", "synth", "eth_ucy"] = "av2"
    """which raw source the caches were prepared from (for messages and checks)"""
    train_cache: str = "data/av2/cache/train"
    """folder written by ``imr prep`` for the training split"""
    val_cache: str = "data/av2/cache/val"
    """folder written by ``imr prep`` for the validation split"""
    batch_size: int = 32
    """scenes per training batch, per device"""
    val_batch_size: int = 32
    """scenes per validation batch, per device"""
    num_workers: int = 4
    """DataLoader worker processes per device (0 = load in the training process)"""
    shuffle: bool = True
    """reshuffle the training scenes every epoch (the order is a function of seed and epoch)"""
    pin_memory: bool = True
    """pin host memory for faster copies to a GPU (ignored on CPU)"""
    mirror: bool = False
    """reflect each training scene with probability 1/2 (`imr.data.mirror`; the encoder is
    invariant to rotations, not to reflections). Off for AV2, whose mirror image drives on the left"""
    reverse: bool = False
    """play each training scene backwards with probability 1/2 (`imr.data.reverse`), independently
    of ``mirror``; map-free sources only (eth_ucy): a car driven backwards against its lane is not a scene"""

    def __post_init__(self) -> None:
        for name in ("batch_size", "val_batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"data.{name}={getattr(self, name)}: must be at least 1 scene per batch")
        if self.num_workers < 0:
            raise ConfigError(f"data.num_workers={self.num_workers}: must be >= 0 (0 = load in the training process)")
        if self.reverse and self.source != "eth_ucy":
            raise ConfigError(f"data.reverse=true with data.source={self.source}: time reversal is for map-free "
                              "pedestrian windows (data.source=eth_ucy); set data.reverse=false")


@dataclass(frozen=True)
class OptimConfig:
    """AdamW and its learning-rate schedule."""

    lr: float = 5e-4
    """peak learning rate"""
    weight_decay: float = 0.1
    """AdamW decoupled weight decay; never applied to norms, biases or embeddings"""
    betas: tuple[float, float] = (0.9, 0.999)
    """AdamW moment coefficients"""
    eps: float = 1e-8
    """AdamW denominator epsilon"""
    scheduler: Literal["cosine", "constant"] = "cosine"
    """cosine annealing from lr to eta_min over the run, or a constant lr (after warm-up)"""
    interval: Literal["step", "epoch"] = "step"
    """anneal every optimiser step (smooth; the default) or once per epoch (QCNet's way)"""
    eta_min: float = 0.0
    """learning rate at the end of the cosine"""
    warmup_steps: int = 0
    """linear warm-up from 0 over this many optimiser steps (step interval only)"""
    grad_clip_norm: float | None = None
    """clip the global gradient norm to this value (None = no clipping)"""

    def __post_init__(self) -> None:
        if not self.lr > 0:  # also refuses NaN
            raise ConfigError(f"optim.lr={self.lr}: must be > 0, e.g. --set optim.lr=5e-4")
        for name in ("eta_min", "weight_decay"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"optim.{name}={getattr(self, name)}: must be >= 0")
        if not self.eps > 0:
            raise ConfigError(f"optim.eps={self.eps}: must be > 0")
        if not all(0 <= b < 1 for b in self.betas):
            raise ConfigError(f"optim.betas={list(self.betas)}: each must be in [0, 1)")
        if self.warmup_steps < 0:
            raise ConfigError(f"optim.warmup_steps={self.warmup_steps}: must be >= 0")
        if self.grad_clip_norm is not None and not self.grad_clip_norm > 0:
            raise ConfigError(f"optim.grad_clip_norm={self.grad_clip_norm}: must be > 0 (or null for no clipping)")


@dataclass(frozen=True)
class TrainerConfig:
    """The Lightning Trainer: hardware, precision, length, logging and checkpoints."""

    max_epochs: int = 60
    """epochs to train (-1 = unlimited, then max_steps decides)"""
    max_steps: int = -1
    """optimiser steps to train (-1 = no limit)"""
    accelerator: str = "auto"
    """Lightning accelerator name: cpu, gpu, auto, ..."""
    devices: int | str = "auto"
    """devices per node: a count, or "auto", or device ids as a string like "0,1" """
    num_nodes: int = 1
    """machines; each runs the same command (DDP)"""
    strategy: str = "auto"
    """Lightning strategy name: auto, ddp, ddp_find_unused_parameters_true, ..."""
    precision: Literal["32", "bf16-mixed", "16-mixed", "auto"] = "32"
    """auto = bf16-mixed on GPUs that support it, else 16-mixed on GPUs, else 32 on CPU"""
    deterministic: bool = False
    """use deterministic algorithms only (slower; for exact reproduction)"""
    accumulate_grad_batches: int = 1
    """batches whose gradients are summed before one optimiser step"""
    log_every_n_steps: int = 50
    """how often training losses are written to the loggers"""
    val_check_interval: int | float = 1.0
    """validate every N training batches (int) or every fraction of an epoch (float)"""
    check_val_every_n_epoch: int = 1
    """validate every N epochs"""
    limit_train_batches: int | float = 1.0
    """training batches per epoch: a count (int) or a fraction (float)"""
    limit_val_batches: int | float = 1.0
    """validation batches per check: a count (int) or a fraction (float)"""
    num_sanity_val_steps: int = 2
    """validation batches run before training to catch bugs early (0 = none)"""
    checkpoint_every_n_steps: int = 0
    """also refresh last.ckpt every N optimiser steps, for mid-epoch resume (0 = per epoch only)"""
    keep_step_checkpoints: bool = False
    """with checkpoint_every_n_steps, also keep each of them as checkpoints/step=N.ckpt (learning
    curves); every checkpoint records the training seconds so far (``train_seconds``)"""
    keep_epoch_checkpoints: bool = True
    """keep each epoch's checkpoint as checkpoints/epoch=N.ckpt (false: an epoch refreshes only
    last.ckpt and best.ckpt, half the writes of a run of many one-batch epochs; what the run
    learns does not depend on it, so it is not part of a training key)"""
    monitor: str = "val/avgBrierMinFDE6"
    """validation metric (lower is better) that picks best.ckpt: val/<name><K>, K = num_modes or 1"""
    enable_progress_bar: bool = True
    """show a progress bar"""

    def __post_init__(self) -> None:
        for name in ("accumulate_grad_batches", "log_every_n_steps", "check_val_every_n_epoch"):
            if getattr(self, name) < 1:
                raise ConfigError(f"trainer.{name}={getattr(self, name)}: must be >= 1")
        if self.checkpoint_every_n_steps < 0:
            raise ConfigError(f"trainer.checkpoint_every_n_steps={self.checkpoint_every_n_steps}: must be >= 0 "
                              "(0 = per epoch only)")
        if not _MONITOR_RE.fullmatch(self.monitor):
            raise ConfigError(
                f"trainer.monitor={self.monitor!r}: expected val/<name><K> with name one of "
                f"{MONITOR_NAMES}, e.g. val/avgBrierMinFDE6"
            )


@dataclass(frozen=True)
class RunConfig:
    """One training run: data, model, loss, optimiser and trainer, plus seed and output."""

    data: DataConfig = field(default_factory=DataConfig)
    """scene caches and batching"""
    model: ModelConfig = field(default_factory=ModelConfig)
    """model sizes and switches (imr.model.config)"""
    loss: LossConfig = field(default_factory=LossConfig)
    """loss weights (imr.training.loss)"""
    optim: OptimConfig = field(default_factory=OptimConfig)
    """AdamW and the learning-rate schedule"""
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    """Lightning Trainer settings"""
    seed: int = 0
    """seeds Python, numpy, torch and the data order (change it for ensemble members)"""
    name: str = "imr"
    """run name: new run folders are run_root/name/<UTC time>"""
    run_root: str = "runs"
    """folder that holds the run folders"""
    nonfinite_loss: Literal["error", "skip"] = "error"
    """a NaN/inf loss raises (naming the batch's scenario ids) or skips the batch (counted)"""

    def __post_init__(self) -> None:
        k = int(_MONITOR_RE.fullmatch(self.trainer.monitor).group(2))
        if k not in (1, self.model.num_modes):
            raise ConfigError(
                f"trainer.monitor={self.trainer.monitor!r}: the model predicts K={self.model.num_modes} "
                f"worlds, so metrics are logged at K={self.model.num_modes} and K=1"
            )


def load_run_config(path: str | Path, overrides: list[str] | None = None) -> RunConfig:
    """`RunConfig` from a YAML file plus ``key.sub=value`` overrides; errors name the file."""
    return load_config(RunConfig, path, overrides)
