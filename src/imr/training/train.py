"""`train(cfg, run_dir, resume) -> run_dir`: one Lightning run, on CPU, one GPU or DDP.

A run folder holds::

    config.yaml                 the resolved RunConfig (reload with load_run_config)
    checkpoints/last.ckpt       the latest state (every epoch, and every
                                trainer.checkpoint_every_n_steps steps if set)
    checkpoints/epoch=N.ckpt    one per epoch (none with trainer.keep_epoch_checkpoints=false)
    checkpoints/best.ckpt       lowest trainer.monitor so far (e.g. val/avgBrierMinFDE6)
    config.resume-K.yaml        the resolved config of the K-th resume, if it differs
                                from the checkpoint's (config.yaml is never rewritten)
    tensorboard/                TensorBoard events
    csv/metrics.csv             the same scalars as CSV, whole across resumes (imr.training.run_log)

Checkpoints are written atomically (`imr.inference.checkpoint.AtomicCheckpointIO`) and hold only plain
data, so they load with ``weights_only=True``. ``resume`` continues a run from its
``last.ckpt`` (mid-epoch too: data order and RNG continue exactly, see `imr.training.datamodule` and
`imr.training.module`). A resume first loads and checks the checkpoint (readable, and the model of the
config has its shapes, else `ResumeError`) and writes nothing into the run folder before that,
so a failed resume leaves the folder exactly as it was.

The same call runs on many devices: ``trainer.devices`` / ``num_nodes`` / ``strategy``
(e.g. ``ddp``) go to Lightning, whose launcher re-runs the same command once per extra local
process; those processes find the run folder in ``$IMR_RUN_DIR``. With ``num_nodes > 1`` every
node runs the same command and must be given the same ``run_dir`` (on a shared filesystem).
"""

from __future__ import annotations

import datetime
import logging
import math
import os
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import lightning.pytorch as pl
import torch
import yaml
from lightning.pytorch.callbacks import Callback, LearningRateMonitor, ModelCheckpoint
from lightning.pytorch.loggers import TensorBoardLogger
from lightning.pytorch.utilities import rank_zero_only

from imr.config import to_dict
from imr.inference.checkpoint import CONFIG_KEY, AtomicCheckpointIO, CheckpointError, safe_torch_load, state_mismatch
from imr.io import write_text
from imr.training.datamodule import SceneDataModule
from imr.training.module import IMRModule
from imr.training.run_config import RunConfig
from imr.training.run_log import KEEP_ALL_ROWS, LOG_PENDING_KEY, LOG_ROWS_KEY, LogRowsCallback, RunCSVLogger

RUN_DIR_ENV = "IMR_RUN_DIR"
CONFIG_NAME = "config.yaml"
CHECKPOINT_DIR = "checkpoints"
LAST_CKPT = "last.ckpt"
RESUME_CONFIG_PATTERN = "config.resume-{k}.yaml"
LIGHTNING_KEYS = ("state_dict", "loops", "global_step", "optimizer_states")


class ResumeError(ValueError):
    """A checkpoint that cannot continue this run (unreadable, or another model shape)."""


def resolve_precision(precision: str, accelerator: str) -> str:
    """``"auto"`` -> bf16-mixed on a bf16-capable GPU, 16-mixed on other GPUs, else "32"."""
    if precision != "auto":
        return precision
    if accelerator in ("auto", "gpu", "cuda") and torch.cuda.is_available():
        return "bf16-mixed" if torch.cuda.is_bf16_supported() else "16-mixed"
    return "32"


def _is_launched_child() -> bool:
    """True in a process started by Lightning's DDP launcher (not the one the user ran)."""
    return rank_zero_only.rank != 0 and os.environ.get(RUN_DIR_ENV) is not None


def new_run_dir(cfg: RunConfig) -> Path:
    """``run_root/name/<UTC time>`` (a new, unique folder name)."""
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%d-%H%M%S")
    base = Path(cfg.run_root) / cfg.name / stamp
    path, n = base, 1
    while path.exists():
        path, n = base.with_name(f"{stamp}-{n}"), n + 1
    return path


def write_config(cfg: RunConfig, path: Path) -> None:
    """The resolved config as YAML, atomically."""
    text = yaml.safe_dump(to_dict(cfg), sort_keys=False)
    write_text(path, text)


def checkpoint_callbacks(cfg: RunConfig, ckpt_dir: Path) -> list[ModelCheckpoint]:
    """Best-by-monitor, per-epoch (epoch=N unless ``keep_epoch_checkpoints`` is false, + last), and
    optional every-n-steps (last).

    The best one comes first: callbacks of one kind run in list order at the end of an epoch,
    and every checkpoint stores every callback's state, so last.ckpt then records this epoch's
    score among the best so far. In the other order a run resumed from last.ckpt forgot a best
    epoch and let a later, worse one overwrite best.ckpt (seen on an ETH/UCY run: best.ckpt held
    epoch 22 at val minFDE20 0.3406 while epoch 17 had 0.3403)."""
    common = dict(dirpath=ckpt_dir, enable_version_counter=False, auto_insert_metric_name=False)
    out = [
        ModelCheckpoint(filename="best", monitor=cfg.trainer.monitor, mode="min", save_top_k=1, **common),
    ]
    # keep_epoch_checkpoints=false: the epoch's checkpoint is last.ckpt itself. Not save_top_k=0
    # with save_last: Lightning (2.6) refreshes last.ckpt at an epoch's end only after a top-k save,
    # so last.ckpt would be written once, when training ends, and a killed run could not resume.
    keep = cfg.trainer.keep_epoch_checkpoints
    out.append(ModelCheckpoint(filename="epoch={epoch}" if keep else "last", save_top_k=-1, every_n_epochs=1,
                               save_last=keep, **common))
    every = cfg.trainer.checkpoint_every_n_steps
    if every > 0:  # keep_step_checkpoints: step=N.ckpt kept beside last (save_top_k=-1)
        keep = cfg.trainer.keep_step_checkpoints
        out.append(ModelCheckpoint(filename="step={step}" if keep else None, every_n_train_steps=every,
                                   save_top_k=-1 if keep else 0, save_last=True, **common))
    return out


class TrainClock(Callback):
    """Training seconds, carried across resumes: every checkpoint stores the wall-clock seconds
    spent in ``fit`` so far under ``"train_seconds"`` and this process's CPU seconds (all
    threads) under ``"train_cpu_seconds"`` (validation included, start-up not). The CPU figure
    is the run's cost on a shared machine: it does not grow while the process is paused
    (SIGSTOP) or waits for a core."""

    def __init__(self) -> None:
        self.offset = self.cpu_offset = 0.0
        self._start: tuple[float, float] | None = None  # (perf_counter, process_time)

    @property
    def seconds(self) -> float:
        return self.offset + (time.perf_counter() - self._start[0] if self._start is not None else 0.0)

    @property
    def cpu_seconds(self) -> float:
        return self.cpu_offset + (time.process_time() - self._start[1] if self._start is not None else 0.0)

    def on_train_start(self, trainer, pl_module) -> None:
        self._start = (time.perf_counter(), time.process_time())

    def on_save_checkpoint(self, trainer, pl_module, checkpoint: dict) -> None:
        checkpoint["train_seconds"], checkpoint["train_cpu_seconds"] = self.seconds, self.cpu_seconds

    def state_dict(self) -> dict:
        return {"seconds": self.seconds, "cpu_seconds": self.cpu_seconds}

    def load_state_dict(self, state: dict) -> None:
        # checkpoints from before the CPU clock carry no "cpu_seconds": NaN marks it unknown
        self.offset, self.cpu_offset = float(state.get("seconds", 0.0)), float(state.get("cpu_seconds", math.nan))
        self._start = None


class SavedCheckpointFields(Callback):
    """The plain fields of the run's latest checkpoint (``global_step``, ``epoch``, `TrainClock`'s
    ``train_seconds`` / ``train_cpu_seconds``) in ``fields``, so a caller of `train` need not
    unpickle last.ckpt for them. Extra callbacks come after `TrainClock` in `build_trainer`,
    so its clocks are in the dict when this one reads it. The latest save of a run is its
    last.ckpt: each checkpoint callback writes last.ckpt after its own file, and a best.ckpt
    written in the same hook records the same step."""

    KEYS = ("global_step", "epoch", "train_seconds", "train_cpu_seconds")

    def __init__(self) -> None:
        self.fields: dict[str, float | int] = {}

    def on_save_checkpoint(self, trainer, pl_module, checkpoint: dict) -> None:
        self.fields = {k: checkpoint[k] for k in self.KEYS if k in checkpoint}


class _NoAdvertisement(logging.Filter):
    """Drops Lightning's "try installing litlogger" tip, printed by every Trainer."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "litlogger" not in record.getMessage()


LEAFSPEC_WARNING = r"`isinstance\(treespec, LeafSpec\)` is deprecated"
"""torch (2.13 here) deprecates ``LeafSpec``, which Lightning's own pytree helper still builds on
every fit (lightning/pytorch/utilities/_pytree.py): a FutureWarning no user of imr can act on."""


def _quiet_lightning_noise() -> None:
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero"):
        log = logging.getLogger(name)
        if not any(isinstance(f, _NoAdvertisement) for f in log.filters):
            log.addFilter(_NoAdvertisement())
    warnings.filterwarnings("ignore", message=LEAFSPEC_WARNING, category=FutureWarning)


def build_trainer(cfg: RunConfig, run_dir: Path, callbacks: Sequence[Callback] = (),
                  resume_rows: int | None = None, pending_row: dict | None = None) -> pl.Trainer:
    """The Lightning Trainer for ``cfg`` writing into ``run_dir``; ``resume_rows`` and
    ``pending_row``: the log of the checkpoint resumed from (see `imr.run_log`)."""
    t = cfg.trainer
    _quiet_lightning_noise()
    loggers = [
        TensorBoardLogger(save_dir=str(run_dir), name="tensorboard", version=""),
        RunCSVLogger(run_dir, resume_rows=resume_rows, pending=pending_row),
    ]
    return pl.Trainer(
        accelerator=t.accelerator,
        devices=t.devices,
        num_nodes=t.num_nodes,
        strategy=t.strategy,
        precision=resolve_precision(t.precision, t.accelerator),
        deterministic=t.deterministic,
        max_epochs=t.max_epochs,
        max_steps=t.max_steps,
        accumulate_grad_batches=t.accumulate_grad_batches,
        gradient_clip_val=cfg.optim.grad_clip_norm,
        gradient_clip_algorithm="norm",
        log_every_n_steps=t.log_every_n_steps,
        val_check_interval=t.val_check_interval,
        check_val_every_n_epoch=t.check_val_every_n_epoch,
        limit_train_batches=t.limit_train_batches,
        limit_val_batches=t.limit_val_batches,
        num_sanity_val_steps=t.num_sanity_val_steps,
        enable_progress_bar=t.enable_progress_bar,
        use_distributed_sampler=False,  # EpochSampler shards by rank itself
        default_root_dir=str(run_dir),
        logger=loggers,
        callbacks=[*checkpoint_callbacks(cfg, run_dir / CHECKPOINT_DIR),
                   LearningRateMonitor(logging_interval="step"), TrainClock(), LogRowsCallback(), *callbacks],
        plugins=[AtomicCheckpointIO()],
    )


def _resume_checkpoint(resume: str | Path) -> tuple[Path, Path]:
    """(run_dir, checkpoint) for ``--resume`` given a run folder or a .ckpt file."""
    resume = Path(resume)
    ckpt = resume if resume.suffix == ".ckpt" else resume / CHECKPOINT_DIR / LAST_CKPT
    if not ckpt.is_file():
        raise FileNotFoundError(f"--resume {resume}: no checkpoint at {ckpt}; nothing to resume")
    run_dir = ckpt.parent.parent if ckpt.parent.name == CHECKPOINT_DIR else ckpt.parent
    return run_dir, ckpt


def _model_changes(old: dict, new: dict) -> list[str]:
    """``model.<field> old -> new`` for every model field that differs."""
    return [f"model.{k} {old.get(k)!r} -> {new.get(k)!r}" for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]


def check_resume(cfg: RunConfig, ckpt: Path, module: IMRModule) -> dict:
    """Load ``ckpt`` and check that it can continue training ``module`` (built from ``cfg``).

    Reads only. Raises `ResumeError` naming the file and the problem; returns the checkpoint.
    """
    try:
        state = safe_torch_load(ckpt)
    except CheckpointError as e:
        raise ResumeError(f"--resume: {e}") from None
    missing = [k for k in LIGHTNING_KEYS if k not in state]
    if missing:
        raise ResumeError(f"--resume: {ckpt}: not a training checkpoint of imr train (no {missing}); "
                          "give a run folder or its checkpoints/*.ckpt")
    mismatch = state_mismatch(module.state_dict(), state["state_dict"])
    if mismatch:
        old = state.get(CONFIG_KEY, {}).get("model", {})
        changes = ", ".join(_model_changes(old, to_dict(cfg.model))) or "the model config"
        raise ResumeError(
            f"--resume: {ckpt}: {changes} changes the model's shapes ({mismatch}); a resume cannot "
            "change them: drop that --set, or start a new run with --config and --run-dir"
        )
    return state


def _record_resume_config(cfg: RunConfig, run_dir: Path, state: dict) -> None:
    """Write the resolved config as a new ``config.resume-K.yaml`` if it differs from the checkpoint's."""
    if state.get(CONFIG_KEY) == to_dict(cfg):
        return
    k = 1
    while (run_dir / RESUME_CONFIG_PATTERN.format(k=k)).exists():
        k += 1
    write_config(cfg, run_dir / RESUME_CONFIG_PATTERN.format(k=k))


def train(
    cfg: RunConfig,
    run_dir: str | Path | None = None,
    resume: str | Path | None = None,
    callbacks: Sequence[Callback] = (),
) -> Path:
    """Train ``cfg``; returns the run folder. ``resume``: a run folder or a checkpoint file.

    ``callbacks`` are extra Lightning callbacks (tests, tooling).
    """
    data = SceneDataModule(cfg.data, seed=cfg.seed)
    data.check()  # missing caches fail here, with how to build them
    ckpt: Path | None = None
    if resume is not None:
        run_dir, ckpt = _resume_checkpoint(resume)
    elif run_dir is None and os.environ.get(RUN_DIR_ENV):
        run_dir = Path(os.environ[RUN_DIR_ENV])  # a process started by the DDP launcher
    elif run_dir is None:
        if cfg.trainer.num_nodes > 1:
            raise ValueError("trainer.num_nodes > 1: give every node the same --run-dir on shared storage")
        run_dir = new_run_dir(cfg)
    run_dir = Path(run_dir).resolve()
    child = _is_launched_child()
    if not child and resume is None and (run_dir / CHECKPOINT_DIR / LAST_CKPT).exists():
        raise FileExistsError(f"{run_dir} already holds a run; use --resume {run_dir} or another --run-dir")

    pl.seed_everything(cfg.seed, workers=True, verbose=False)
    module = IMRModule(cfg)
    resume_rows, pending_row = None, None
    if ckpt is not None:  # everything is checked before the run folder is touched
        state = check_resume(cfg, ckpt, module)
        resume_rows, pending_row = int(state.get(LOG_ROWS_KEY, KEEP_ALL_ROWS)), state.get(LOG_PENDING_KEY)
        if not child:
            _record_resume_config(cfg, run_dir, state)
        del state
    elif not child:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_config(cfg, run_dir / CONFIG_NAME)
    trainer = build_trainer(cfg, run_dir, callbacks, resume_rows=resume_rows, pending_row=pending_row)
    previous = os.environ.get(RUN_DIR_ENV)
    os.environ[RUN_DIR_ENV] = str(run_dir)  # inherited by DDP-launched processes
    try:
        trainer.fit(module, datamodule=data, ckpt_path=str(ckpt) if ckpt else None)
    finally:
        if previous is None:
            os.environ.pop(RUN_DIR_ENV, None)
        else:
            os.environ[RUN_DIR_ENV] = previous
    if trainer.is_global_zero:
        _print_summary(trainer, run_dir, cfg)
    return run_dir


def _print_summary(trainer: pl.Trainer, run_dir: Path, cfg: RunConfig) -> None:
    k = cfg.model.num_modes
    names = [f"val/minADE{k}", f"val/minFDE{k}", f"val/MR{k}", f"val/avgMinFDE{k}", f"val/avgBrierMinFDE{k}"]
    m = trainer.callback_metrics
    shown = ", ".join(f"{n}={float(m[n]):.3f}" for n in names if n in m)
    print(f"imr train: {trainer.global_step} steps, {trainer.current_epoch} epochs; {shown or 'no validation'}")
    best = next((c for c in trainer.checkpoint_callbacks if c.monitor), None)
    if best is not None and best.best_model_path:
        print(f"imr train: best {best.monitor}={float(best.best_model_score):.3f} at {best.best_model_path}")
    print(f"imr train: run folder {run_dir}")
