"""pytest plugin: the checkpoint reads and writes (``torch.load`` / ``torch.save``) of each test.

    PYTHONPATH=scripts IMR_SHARED_DATA=../shared/data .venv/bin/python -m pytest -p pytest_checkpoint_io tests/...

At the end of the session it prints one line per test that read or wrote anything, most seconds
first: seconds and count of writes, then of reads. Session fixtures count towards the first test
that needs them; tests that train in a subprocess (the CLI tests) are not seen. A checkpoint
costs per tensor, not per byte (docs/benchmarks.md, "Checkpoint reads in the experiments"),
so a test of many short epochs pays for its writes more than for its training steps.
"""

from __future__ import annotations

from collections import defaultdict

import pytest
from bench_experiment_io import IOClock

_clock: IOClock | None = None
_per_test: defaultdict = defaultdict(lambda: {"save": [0, 0.0], "load": [0, 0.0]})


def pytest_configure(config) -> None:
    global _clock
    _clock = IOClock()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    calls, seconds = _clock.snapshot()
    yield
    calls1, seconds1 = _clock.snapshot()
    for k in ("save", "load"):
        n = calls1[k] - calls[k]
        if n:
            entry = _per_test[item.nodeid][k]
            entry[0] += n
            entry[1] += seconds1.get(k, 0.0) - seconds.get(k, 0.0)


def pytest_terminal_summary(terminalreporter) -> None:
    rows = sorted(_per_test.items(), key=lambda kv: -(kv[1]["save"][1] + kv[1]["load"][1]))
    terminalreporter.write_sep("=", "checkpoint writes and reads per test (torch.save / torch.load)")
    for nodeid, io in rows:
        (nw, sw), (nr, sr) = io["save"], io["load"]
        terminalreporter.write_line(f"writes {nw:4d} ({sw:6.1f} s)  reads {nr:4d} ({sr:6.1f} s)  {nodeid}")
