"""The CSV training log of a run folder, kept whole across kills and resumes.

Lightning's `CSVLogger` deletes ``metrics.csv`` as soon as it opens a folder that already has
one, and rewrites ``hparams.yaml``; a resumed run would start its log at the resume step. Here:

- `RunCSVLogger` never deletes: a fresh run starts ``csv/metrics.csv``, a resumed run keeps
  the rows that were on disk when its checkpoint was written and appends after them. Rows
  written after that checkpoint (steps the resumed run trains again) are dropped from
  ``metrics.csv`` only after the whole file was copied to ``metrics.before-resume-<k>.csv``,
  so no row is ever lost. An existing ``hparams.yaml`` is left as it is.
- `LogRowsCallback` writes each training row itself (the module's ``train_row``, through the
  public ``Logger.log_metrics``) before any step checkpoint of that batch is saved, flushes
  the log right before each checkpoint is written and stores the number of rows on disk in
  the checkpoint (``imr_log_rows``, a plain int), so the resumed log is exactly the
  uninterrupted one, also after a SIGKILL. (Lightning's own logging writes the row only after
  the checkpoint; checkpoints of an older version carry that row as ``imr_log_pending``, which
  the resumed log writes first.)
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

from imr.io import atomic_output

LOG_ROWS_KEY = "imr_log_rows"  # rows of csv/metrics.csv on disk when a checkpoint was written
LOG_PENDING_KEY = "imr_log_pending"  # older checkpoints: the row Lightning logged after a step checkpoint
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


def _should_log(trainer: pl.Trainer, step: int) -> bool:
    """Lightning's rule for step rows: every ``log_every_n_steps`` (0: never), and the last."""
    n = trainer.log_every_n_steps
    return n > 0 and ((step + 1) % n == 0 or trainer.should_stop)


class LogRowsCallback(pl.Callback):
    """Writes each training batch's row and keeps the log whole in every checkpoint.

    Only public API: the row is the module's ``train_row`` (what it logged for the batch),
    written to every logger at the step ``trainer.global_step`` had when the batch started,
    once per optimiser step (a batch that stepped, or was skipped for a non-finite loss), plus
    ``epoch``. It is written in ``on_train_batch_end``, which Lightning runs before any
    `ModelCheckpoint`'s, so a step checkpoint counts it in ``imr_log_rows``: the CSV log is
    flushed right before each checkpoint and its row count stored in it.
    """

    def __init__(self) -> None:
        self._step_at_start = 0

    def on_train_batch_start(self, trainer: pl.Trainer, *args: Any) -> None:
        self._step_at_start = trainer.global_step

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, *args: Any) -> None:
        row = dict(getattr(pl_module, "train_row", None) or {})
        stepped = trainer.global_step > self._step_at_start or "train/skipped_batches" in row
        if not row or not stepped or not _should_log(trainer, self._step_at_start):
            return
        row.setdefault("epoch", trainer.current_epoch)
        for logger in trainer.loggers:
            logger.log_metrics(row, step=self._step_at_start)

    def on_save_checkpoint(self, trainer: pl.Trainer, pl_module: pl.LightningModule, checkpoint: dict) -> None:
        if not trainer.is_global_zero:  # only rank 0 logs (and writes checkpoints)
            return
        for logger in trainer.loggers:
            if isinstance(logger, RunCSVLogger):
                logger.save()
                checkpoint[LOG_ROWS_KEY] = logger.experiment.rows_written
