"""Shared fixtures: paths to the real data beside the project (``$IMR_SHARED_DATA``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from imr.paths import shared_data_dir


@pytest.fixture(scope="session")
def shared_data() -> Path:
    d = shared_data_dir()
    if not d.is_dir():
        pytest.skip(f"shared data not found at {d} (set IMR_SHARED_DATA)")
    return d


@pytest.fixture(scope="session")
def av2_dirs(shared_data: Path) -> list[Path]:
    """Every AV2 scenario folder in the shared data (train and test splits)."""
    return sorted(p for p in (shared_data / "av2").glob("*/*") if p.is_dir())


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny tensors: one intra-op thread avoids OpenMP contention on a shared 2-core box."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory, shared_data):
    """Every `imr experiment` at budget ``tiny`` in one folder, run once for the session (the
    tests of test_experiments.py and test_eth_experiment.py add runs to it): ``(out, reports)``."""
    from imr.experiments import EXPERIMENTS, run_experiment

    out = tmp_path_factory.mktemp("experiments")
    reports = {name: run_experiment(name, out, "tiny", log=open(out / f"{name}.log", "w")) for name in EXPERIMENTS}
    return out, reports
