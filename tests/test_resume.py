"""Resume under faults: SIGKILL mid-step, then ``imr train --resume``, must end where an
uninterrupted run of the same seed ends (weights equal on the same thread count) with the
whole training log; the logger never deletes a log it finds."""

from __future__ import annotations

import csv
import os
import random
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from imr.cli import main
from imr.config import to_dict
from imr.inference.checkpoint import safe_torch_load
from imr.training import module, run_log
from imr.training.run_log import BACKUP_PATTERN, LOG_ROWS_KEY, RunCSVLogger
from imr.training.train import train

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import synth_cache, tiny_config  # noqa: E402

FAULT_SCRIPT = Path(__file__).parent / "fault_train.py"
STEPS_PER_EPOCH, EPOCHS = 2, 2  # 2 scenes at batch 1: the kill can land in either epoch
TOTAL_STEPS = STEPS_PER_EPOCH * EPOCHS
SIGKILL_EXIT = -9
SUBPROCESS_TIMEOUT_S = 300
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
RUN_LOG_SOURCES = [Path(run_log.__file__), Path(module.__file__)]


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return synth_cache(tmp_path_factory.mktemp("synth_resume"), num=2)


def _run(argv: list[str]) -> subprocess.CompletedProcess:
    env = dict(os.environ, **ONE_THREAD)
    return subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S,
                          env=env)


def _rows(run_dir: Path, name: str = "metrics.csv") -> list[dict[str, str]]:
    with open(run_dir / "csv" / name, newline="") as f:
        return list(csv.DictReader(f))


def _weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return safe_torch_load(run_dir / "checkpoints" / "last.ckpt")["state_dict"]


def test_sigkill_mid_step_then_resume_matches_uninterrupted_run(cache, tmp_path, one_torch_thread):
    """One subprocess is killed (SIGKILL, mid optimiser step); the resume and the reference
    run in this process, on the same single thread."""
    kill_at = int(os.environ.get("KILL_AT", 0)) or random.randrange(1, TOTAL_STEPS)  # any step but the first
    cfg = tiny_config(cache, tmp_path, [f"trainer.max_epochs={EPOCHS}", "trainer.checkpoint_every_n_steps=1",
                                        "model.dropout=0.2"])
    config = tmp_path / "run.yaml"
    config.write_text(yaml.safe_dump(to_dict(cfg)))
    ref, killed = tmp_path / "ref", tmp_path / "killed"

    first = _run([str(FAULT_SCRIPT), str(config), str(killed), str(kill_at)])
    assert first.returncode == SIGKILL_EXIT, (kill_at, first.stderr[-2000:])
    assert safe_torch_load(killed / "checkpoints" / "last.ckpt")["global_step"] == kill_at
    assert main(["train", "--resume", str(killed)]) == 0, kill_at
    train(cfg, run_dir=ref)

    a, b = _weights(ref), _weights(killed)
    assert safe_torch_load(killed / "checkpoints" / "last.ckpt")["global_step"] == TOTAL_STEPS
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a), f"weights differ after a kill at step {kill_at}"
    rows_ref, rows_resumed = _rows(ref), _rows(killed)
    steps = [int(r["step"]) for r in rows_ref if r.get("train/loss")]
    assert steps == list(range(TOTAL_STEPS))
    assert sum(1 for r in rows_ref if r.get("val/minFDE6")) == EPOCHS
    assert rows_resumed == rows_ref, f"log differs after a kill at step {kill_at}"
    assert not (killed / "config.resume-1.yaml").exists()  # same config: nothing new recorded


def test_every_step_checkpoint_counts_the_row_of_its_own_step(cache, tmp_path, one_torch_thread):
    """The row of the batch a step checkpoint is written after is on disk and counted in it."""
    steps = 3
    cfg = tiny_config(cache, tmp_path, [f"trainer.max_steps={steps}", "trainer.max_epochs=-1",
                                        "trainer.limit_val_batches=0", "trainer.checkpoint_every_n_steps=1",
                                        "trainer.keep_step_checkpoints=true"])
    run = train(cfg, run_dir=tmp_path / "run")
    rows = _rows(run)
    for n in range(1, steps + 1):
        kept = rows[: safe_torch_load(run / "checkpoints" / f"step={n}.ckpt")[LOG_ROWS_KEY]]
        assert [int(r["step"]) for r in kept if r.get("train/loss")] == list(range(n)), n
    assert all(r["epoch"] for r in rows if r.get("train/loss"))


def test_the_training_log_uses_no_lightning_internals():
    private = re.compile(r"\b(trainer|pl_module|self\.trainer|loop|connector)\._\w+|_logger_connector|fit_loop|"
                         r"epoch_loop|_batches_that_stepped|lightning\.fabric\.utilities")
    for path in RUN_LOG_SOURCES:
        found = [line.strip() for line in path.read_text().splitlines()
                 if private.search(line) and not line.strip().startswith(("#", "-", "``"))]
        assert not found, f"{path.name}: {found}"


def _write_log(path: Path, rows: list[dict[str, object]], torn: str = "") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["step", "train/loss"])
        w.writeheader()
        w.writerows(rows)
        f.write(torn)


def test_logger_keeps_rows_of_the_checkpoint_and_backs_up_the_rest(tmp_path):
    log = tmp_path / "csv" / "metrics.csv"
    rows = [{"step": i, "train/loss": float(10 - i)} for i in range(5)]
    _write_log(log, rows, torn="5,4.")  # killed mid-write
    before = log.read_bytes()
    logger = RunCSVLogger(tmp_path, resume_rows=3)  # the checkpoint saw 3 rows on disk
    logger.log_metrics({"train/loss": 7.5}, step=3)
    logger.save()
    got = _rows(tmp_path)
    assert [r["step"] for r in got] == ["0", "1", "2", "3"] and got[3]["train/loss"] == "7.5"
    assert (tmp_path / "csv" / BACKUP_PATTERN.format(k=1)).read_bytes() == before  # nothing lost


def test_logger_of_a_fresh_run_never_deletes_an_old_log(tmp_path):
    log = tmp_path / "csv" / "metrics.csv"
    _write_log(log, [{"step": 0, "train/loss": 1.0}])
    before = log.read_bytes()
    logger = RunCSVLogger(tmp_path)
    logger.log_metrics({"train/loss": 2.0}, step=0)
    logger.save()
    assert (tmp_path / "csv" / BACKUP_PATTERN.format(k=1)).read_bytes() == before
    assert [r["train/loss"] for r in _rows(tmp_path)] == ["2.0"]


def test_resume_with_a_new_length_records_it_beside_the_old_config(cache, tmp_path):
    from imr.training.train import CONFIG_NAME, RESUME_CONFIG_PATTERN

    base = ["trainer.limit_val_batches=0", "trainer.max_epochs=-1"]
    run = train(tiny_config(cache, tmp_path, [*base, "trainer.max_steps=1"]), run_dir=tmp_path / "run")
    before = (run / CONFIG_NAME).read_bytes()
    train(tiny_config(cache, tmp_path, [*base, "trainer.max_steps=2"]), resume=run)
    assert (run / CONFIG_NAME).read_bytes() == before  # never edited in place
    extended = yaml.safe_load((run / RESUME_CONFIG_PATTERN.format(k=1)).read_text())
    assert extended["trainer"]["max_steps"] == 2
    assert safe_torch_load(run / "checkpoints" / "last.ckpt")["global_step"] == 2
    assert [r["step"] for r in _rows(run) if r.get("train/loss")] == ["0", "1"]
