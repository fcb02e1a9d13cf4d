"""Where the shared real data lives (overridable for tests and benchmarks)."""

from __future__ import annotations

import os
from pathlib import Path

SHARED_DATA_ENV = "IMR_SHARED_DATA"
REPO_ROOT = Path(__file__).resolve().parents[2]
"""The repository (``src/imr/paths.py`` -> ``<repo>``), for its configs and its git state."""


def shared_data_dir() -> Path:
    """``$IMR_SHARED_DATA`` if set, else ``../shared/data`` beside the repository root."""
    env = os.environ.get(SHARED_DATA_ENV)
    if env:
        return Path(env)
    repo_relative = REPO_ROOT.parent / "shared" / "data"
    if repo_relative.is_dir():  # editable install: src/imr/paths.py -> <repo>/../shared/data
        return repo_relative
    return Path.cwd().parent / "shared" / "data"
