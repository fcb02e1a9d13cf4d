"""Time every `imr experiment` at budget ``tiny`` twice (fresh, then a rerun that reuses
everything) and count the checkpoint reads and writes (``torch.load`` / ``torch.save``) in each.

    IMR_SHARED_DATA=../shared/data PYTHONPATH=src python scripts/bench_experiment_io.py [--out DIR]

Prints one line per experiment and a total per pass: wall seconds, reads (count, seconds),
writes (count, seconds). The tiny experiments are what the test suite's ``tiny_runs`` fixture
runs, so this is where its time goes. Point ``PYTHONPATH`` at another checkout's ``src`` to
compare commits in one sitting (the script uses only `imr.experiments.run_experiment`).
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from collections import Counter, defaultdict
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import torch


class IOClock:
    """Wraps ``torch.load`` / ``torch.save`` to count calls and their seconds."""

    def __init__(self) -> None:
        self.calls: Counter = Counter()
        self.seconds: defaultdict = defaultdict(float)
        for name in ("load", "save"):
            setattr(torch, name, self._timed(name, getattr(torch, name)))

    def _timed(self, name: str, fn):
        def wrapper(*args, **kwargs):
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - t
                self.calls[name] += 1
        return wrapper

    def snapshot(self) -> tuple[Counter, dict]:
        return Counter(self.calls), dict(self.seconds)


def _line(attempt: str, name: str, seconds: float, before: tuple, after: tuple) -> str:
    (n0, s0), (n1, s1) = before, after
    io = [f"{what} {n1[k] - n0[k]:3d} ({s1.get(k, 0.0) - s0.get(k, 0.0):5.1f} s)" for what, k in (("reads", "load"), ("writes", "save"))]
    return f"{attempt:5s} {name:16s} {seconds:6.1f} s  " + "  ".join(io)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a new temp folder)")
    args = ap.parse_args()
    clock = IOClock()
    from imr.experiments import EXPERIMENTS, run_experiment  # after the wrap: every module sees it

    for name in ("lightning.pytorch", "lightning.fabric"):  # their info lines go to the import-time stderr
        logging.getLogger(name).setLevel(logging.WARNING)

    out = args.out or Path(tempfile.mkdtemp(prefix="imr-io-"))
    print(f"work folder {out}; torch {torch.__version__}, {torch.get_num_threads()} threads")
    for attempt in ("first", "rerun"):
        t_pass, at_pass = time.perf_counter(), clock.snapshot()
        for name in EXPERIMENTS:
            t, at = time.perf_counter(), clock.snapshot()
            with open(out / f"{name}.{attempt}.log", "w") as log, redirect_stdout(log), redirect_stderr(log):
                run_experiment(name, out, "tiny", log=log)  # Lightning's own output too, kept out of the table
            print(_line(attempt, name, time.perf_counter() - t, at, clock.snapshot()), flush=True)
        print(_line(attempt, "all", time.perf_counter() - t_pass, at_pass, clock.snapshot()), flush=True)


if __name__ == "__main__":
    main()
