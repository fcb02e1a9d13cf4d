"""``python fault_train.py CONFIG RUN_DIR [KILL_AT]``: one `imr.training.train.train` run on one thread
that, given ``KILL_AT``, SIGKILLs itself in the middle of optimiser step ``KILL_AT`` (after the
backward pass, before the weights change): the fault of `test_resume.py`."""

from __future__ import annotations

import os
import signal
import sys

import lightning.pytorch as pl
import torch

from imr.training.train import train
from imr.training.run_config import load_run_config


class KillMidStep(pl.Callback):
    """SIGKILL (no cleanup, no atexit, no flush) before the optimiser step of global step ``at``."""

    def __init__(self, at: int) -> None:
        self.at = at

    def on_before_optimizer_step(self, trainer: pl.Trainer, pl_module: pl.LightningModule, optimizer) -> None:
        if trainer.global_step == self.at:
            os.kill(os.getpid(), signal.SIGKILL)


def main(argv: list[str]) -> None:
    torch.set_num_threads(1)
    config, run_dir = argv[0], argv[1]
    callbacks = [KillMidStep(int(argv[2]))] if len(argv) > 2 else []
    train(load_run_config(config), run_dir=run_dir, callbacks=callbacks)


if __name__ == "__main__":
    main(sys.argv[1:])
