"""The CSV training log of a run folder, kept whole across kills and resumes.

Lightning's `CSVLogger` deletes ``metrics.csv`` as soon as it opens a folder that already has
one, and rewrites ``hparams.yaml``; a resumed run would start its log at the resume step. Here:

- `RunCSVLogger` never deletes: a fresh run starts ``csv/metrics.csv``, a resumed run keeps
  the rows that were on disk when its checkpoint was written and appends after them. Rows
  written after that checkpoint (steps the resumed run trains again) are dropped from
  ``metrics.csv`` only after the whole file was copied to ``metrics.before-resume-<k>.csv``,
  so no row is ever lost. An existing ``hparams.yaml`` is left as it is.
- `LogRowsCallback` flushes the log right before each checkpoint is written and stores the
  number of rows on disk in the checkpoint (``imr_log_rows``, a plain int), so the resumed
  log is exactly the uninterrupted one, also after a SIGKILL. Lightning writes a step
  checkpoint in ``on_train_batch_end`` but logs that batch's row only afterwards, and a resume
  does not run the batch again; so such a checkpoint also carries that row
  (``imr_log_pending``: step and plain floats), which the resumed log writes first.
"""

from __future__ import annotations

import csv
import os
import shutil
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter
from lightning.pytorch.loggers.logger import rank_zero_experiment
from lightning.fabric.utilities.apply_func import convert_tensors_to_scalars

from imr.io import atomic_output

LOG_ROWS_KEY = "imr_log_rows"  # rows of csv/metrics.csv on disk when a checkpoint was written
LOG_PENDING_KEY = "imr_log_pending"  # the row of the batch a step checkpoint was written after
METRICS_NAME = ExperimentWriter.NAME_METRICS_FILE
HPARAMS_NAME = ExperimentWriter.NAME_HPARAMS_FILE
BACKUP_PATTERN = "metrics.before-resume-{k}.csv"
KEEP_ALL_ROWS = -1  # resume from a checkpoint that predates LOG_ROWS_KEY: keep every complete row


def _read_text(path: Path) -> str:
    with open(path, newline="") as f:
        return f.read()


def _read_rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """Header and complete data rows of a CSV log (a torn last line, from a kill, is dropped)."""
    text = _read_text(path)
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    reader = csv.DictReader(text.splitlines(keepends=True))
    rows = [r for r in reader if None not in r and None not in r.values()]
    return list(reader.fieldnames or []), rows


def _backup_path(log_dir: Path) -> Path:
    k = 1
    while (log_dir / BACKUP_PATTERN.format(k=k)).exists():
        k += 1
    return log_dir / BACKUP_PATTERN.format(k=k)


class _KeepingWriter(ExperimentWriter):
    """Lightning's CSV writer, minus the deletion; optionally continues an existing log."""

    def __init__(self, log_dir: str, resume_rows: int | None, pending: dict | None = None) -> None:
        self._resume_rows = resume_rows
        self.rows_written = 0
        super().__init__(log_dir)
        if pending:
            self.log_metrics(dict(pending["metrics"]), step=int(pending["step"]))
            self.save()

    def _check_log_dir_exists(self) -> None:  # Lightning deletes metrics.csv here
        path = Path(self.metrics_file_path)
        if not path.is_file():
            return
        header, rows = _read_rows(path)
        if self._resume_rows is None:  # a fresh run into a folder with a log: keep it aside
            shutil.copy2(path, _backup_path(path.parent))
            path.unlink()
            return
        keep = rows if self._resume_rows == KEEP_ALL_ROWS else rows[: self._resume_rows]
        if len(keep) != len(rows) or _read_text(path).count("\n") != len(rows) + 1:
            shutil.copy2(path, _backup_path(path.parent))  # the whole old log, before any change
            with atomic_output(path) as tmp, open(tmp, "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=header)
                writer.writeheader()
                writer.writerows(keep)
        self.metrics_keys = list(header)
        self.rows_written = len(keep)

    def save(self) -> None:
        pending = len(self.metrics)
        super().save()
        self.rows_written += pending

    def log_hparams(self, params: dict[str, Any]) -> None:
        if self._resume_rows is not None and (Path(self.log_dir) / HPARAMS_NAME).is_file():
            return  # a resume never rewrites what the run wrote
        super().log_hparams(params)


class RunCSVLogger(CSVLogger):
    """``CSVLogger(run_dir, name="csv", version="")`` that keeps (and continues) an existing log.

    ``resume_rows``: None for a fresh run; for a resume, the rows to keep (``imr_log_rows`` of
    the checkpoint; `KEEP_ALL_ROWS` for checkpoints written before that key).
    """

    def __init__(self, run_dir: str | os.PathLike, resume_rows: int | None = None, pending: dict | None = None) -> None:
        super().__init__(save_dir=str(run_dir), name="csv", version="")
        self._resume_rows, self._pending = resume_rows, pending

    @property
    @rank_zero_experiment
    def experiment(self) -> ExperimentWriter:
        if self._experiment is None:
            self._fs.makedirs(self.root_dir, exist_ok=True)
            self._experiment = _KeepingWriter(self.log_dir, self._resume_rows, self._pending)
        return self._experiment


def _row_logged_after_this_batch(trainer: pl.Trainer) -> dict | None:
    """The row Lightning will log for the current training batch right after its
    ``on_train_batch_end`` (as `update_train_step_metrics` builds it), or None."""
    connector, epoch_loop = trainer._logger_connector, trainer.fit_loop.epoch_loop
    if epoch_loop._should_accumulate() or not connector.should_update_logs:
        return None
    metrics = convert_tensors_to_scalars(connector.metrics["log"])
    if not metrics:
        return None
    metrics.setdefault("epoch", trainer.current_epoch)
    plain = {k: v if isinstance(v, int) else float(v) for k, v in metrics.items()}  # weights_only-loadable
    return {"step": int(epoch_loop._batches_that_stepped), "metrics": plain}


class LogRowsCallback(pl.Callback):
    """Flush the CSV log before each checkpoint and record its row count in the checkpoint."""

    def __init__(self) -> None:
        self._in_batch_end = False  # between a training batch's end hooks and its logging

    def on_train_batch_end(self, trainer: pl.Trainer, *args: Any) -> None:
        self._in_batch_end = True  # runs before ModelCheckpoint's (Lightning puts those last)

    def on_train_batch_start(self, trainer: pl.Trainer, *args: Any) -> None:
        self._in_batch_end = False

    def on_validation_start(self, trainer: pl.Trainer, *args: Any) -> None:
        self._in_batch_end = False

    def on_train_epoch_end(self, trainer: pl.Trainer, *args: Any) -> None:
        self._in_batch_end = False

    def on_save_checkpoint(self, trainer: pl.Trainer, pl_module: pl.LightningModule, checkpoint: dict) -> None:
        if not trainer.is_global_zero:  # only rank 0 logs (and writes checkpoints)
            return
        for logger in trainer.loggers:
            if isinstance(logger, RunCSVLogger):
                writer = logger.experiment
                writer.save()
                checkpoint[LOG_ROWS_KEY] = writer.rows_written
                if self._in_batch_end:
                    checkpoint[LOG_PENDING_KEY] = _row_logged_after_this_batch(trainer)
