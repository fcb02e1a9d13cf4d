"""`IMRModule`: the thin LightningModule around `IMR`, `compute_loss` and `ForecastMetrics`.

One step function (`IMRModule.step`) serves train and val: forward, loss, logs, and
(val) metric updates. The training row of the log (``train/*``) is collected in
``train_row`` and written by `imr.training.run_log.LogRowsCallback` through the public logger
API, before a step checkpoint is saved. Choices:

- **Schedule**: AdamW over `imr.training.optim.param_groups`; cosine annealing to ``eta_min`` either
  per optimiser step over the whole run (``optim.interval = "step"``, the default; total steps
  = ``trainer.estimated_stepping_batches``) or per epoch over ``max_epochs`` (QCNet's way).
  Gradient clipping is done by the Trainer (``gradient_clip_val``).
- **Non-finite loss**: all ranks agree (one all-reduce of a flag under DDP), then either raise
  `NonFiniteLossError` naming the batch's scenario ids (``nonfinite_loss = "error"``) or skip
  the batch on every rank (no backward, no optimiser update; ``"skip"``). Skips are counted,
  logged as ``train/skipped_batches`` and kept in the checkpoint.
- **Validation metrics** are `ForecastMetrics` states, synced across ranks by torchmetrics and
  logged once per validation as ``val/minADE6``, ``val/minFDE6``, ``val/MR6``,
  ``val/avgMinFDE6``, ``val/avgBrierMinFDE6`` (plus whatever else it computes).
- **Exact resume**: the torch RNG states are saved in every checkpoint and restored right
  before the first training batch after a resume, so dropout masks continue as in an
  uninterrupted run (the data order is resumed by `imr.training.datamodule`).
"""

from __future__ import annotations

import math

import lightning.pytorch as pl
import torch

from imr.batch import Batch, Prediction
from imr.inference.checkpoint import CONFIG_KEY
from imr.config import from_dict, to_dict
from imr.training.loss import compute_loss
from imr.evaluation.metrics_torch import ForecastMetrics
from imr.model.imr import IMR
from imr.training.optim import build_optimizer, warmup_cosine
from imr.training.run_config import RunConfig

_RNG_KEY = "imr_rng"
_SKIPPED_KEY = "imr_skipped_batches"


class NonFiniteLossError(FloatingPointError):
    """The training loss was NaN or infinite."""


class IMRModule(pl.LightningModule):
    """Lightning wrapper: ``self.model`` is the pure `IMR` module (Batch -> Prediction)."""

    def __init__(self, cfg: RunConfig):
        super().__init__()
        self.cfg = cfg
        self.model = IMR(cfg.model)
        # metrics at the model's K (AV2: 6; ETH/UCY: best of 20), so val/minFDE<K> exists
        self.val_metrics = ForecastMetrics(num_modes=cfg.model.num_modes)
        self.skipped_batches = 0
        self._rng_to_restore: dict | None = None
        self._current_ids: list[str] = []
        self.train_row: dict[str, float] = {}
        """The training batch's log row (loss terms, skip count), reset at each batch start;
        `imr.training.run_log.LogRowsCallback` hands it to the loggers."""

    # --- one step for every stage -----------------------------------------------------------
    def forward(self, batch: Batch) -> Prediction:
        return self.model(batch)

    def step(self, batch: Batch, stage: str) -> dict[str, torch.Tensor] | None:
        """Forward + loss (+ metric updates for val) + logs ``{stage}/{loss term}``.

        Returns the loss terms, or None for a training batch skipped for a non-finite loss.
        """
        self._current_ids = list(batch.scenario_id)
        pred = self.model(batch)
        losses = compute_loss(pred, batch, self.cfg.loss, self.global_step)
        training = stage == "train"
        b = batch.num_scenes
        if training and not self._train_loss_finite(losses["loss"]):
            return None
        if not training:
            self.val_metrics.update(pred, batch)
        values = {f"{stage}/{k}": v.detach() for k, v in losses.items() if v.ndim == 0}
        self.log_dict(
            values,
            batch_size=b,
            on_step=training,
            on_epoch=not training,
            sync_dist=not training,  # reduced once at epoch end, not per step
            logger=not training,  # the training row is `train_row`, written by imr.training.run_log
        )
        if training:
            self.train_row.update({k: float(v) for k, v in values.items()})
            self.log("loss", losses["loss"].detach(), prog_bar=True, logger=False, batch_size=b)
        return losses

    def _train_loss_finite(self, loss: torch.Tensor) -> bool:
        """True if the loss is finite on every rank; else raise or count a skip (per config)."""
        bad = (~torch.isfinite(loss.detach())).float()
        if self.trainer.world_size > 1:  # every rank must take the same branch
            bad = self.trainer.strategy.reduce(bad, reduce_op="max")
        if float(bad) == 0.0:
            return True
        if self.cfg.nonfinite_loss == "error":
            value = float(loss.detach())
            where = "in this rank's batch" if not math.isfinite(value) else "on another rank"
            raise NonFiniteLossError(
                f"non-finite training loss ({value:.4g}) {where} at global step "
                f"{self.global_step}; scenario ids of this rank's batch: [{', '.join(self._current_ids)}]. "
                f"Set nonfinite_loss: skip to skip such batches, or lower optim.lr."
            )
        self.skipped_batches += 1
        self.train_row["train/skipped_batches"] = float(self.skipped_batches)
        self.log("train/skipped_batches", float(self.skipped_batches), on_step=True, batch_size=1, logger=False)
        return False

    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor | None:
        losses = self.step(batch, "train")
        return None if losses is None else losses["loss"]  # None: no backward, no update

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        self.step(batch, "val")

    def _log_metrics(self, metrics: ForecastMetrics, stage: str) -> None:
        values = metrics.compute()  # synced across ranks by torchmetrics
        self.log_dict({f"{stage}/{k}": v for k, v in values.items()}, sync_dist=False, prog_bar=False)
        metrics.reset()

    def on_validation_epoch_end(self) -> None:
        self._log_metrics(self.val_metrics, "val")

    # --- optimiser --------------------------------------------------------------------------
    def configure_optimizers(self):
        o = self.cfg.optim
        opt = build_optimizer(self.model, o.lr, o.weight_decay, o.betas, o.eps)
        if o.interval == "step":
            total = int(self.trainer.estimated_stepping_batches)
            fn = warmup_cosine(total, o.warmup_steps, o.lr, o.eta_min, cosine=o.scheduler == "cosine")
            sched = torch.optim.lr_scheduler.LambdaLR(opt, fn)
        elif o.scheduler == "cosine":
            sched = torch.optim.lr_scheduler.CosineAnnealingLR(
                opt, T_max=max(1, self.trainer.max_epochs), eta_min=o.eta_min
            )
        else:
            sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": o.interval}}

    # --- checkpoint contents (plain data only: loadable with weights_only=True) -------------
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint[CONFIG_KEY] = to_dict(self.cfg)
        checkpoint[_SKIPPED_KEY] = self.skipped_batches
        rng = {"torch": torch.get_rng_state()}
        if torch.cuda.is_available() and torch.cuda.is_initialized():
            rng["cuda"] = torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None
        checkpoint[_RNG_KEY] = rng

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self.skipped_batches = int(checkpoint.get(_SKIPPED_KEY, 0))
        self._rng_to_restore = checkpoint.get(_RNG_KEY)

    def on_train_batch_start(self, batch: Batch, batch_idx: int) -> None:
        self.train_row = {}
        if self._rng_to_restore is not None:  # first batch after a resume
            rng, self._rng_to_restore = self._rng_to_restore, None
            torch.set_rng_state(rng["torch"])
            if rng.get("cuda") is not None and self.device.type == "cuda":
                torch.cuda.set_rng_state(rng["cuda"], self.device)


def run_config_from_checkpoint(checkpoint: dict) -> RunConfig:
    """The `RunConfig` a checkpoint was trained with."""
    return from_dict(RunConfig, checkpoint[CONFIG_KEY])
