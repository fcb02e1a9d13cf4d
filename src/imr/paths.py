"""Where the shared real data lives (overridable for tests and benchmarks)."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

SHARED_DATA_ENV = "IMR_SHARED_DATA"


def shared_data_dir() -> Path:
    """``$IMR_SHARED_DATA`` if set, else ``../shared/data`` beside the repository root."""
    env = os.environ.get(SHARED_DATA_ENV)
    if env:
        return Path(env)
    repo_relative = Path(__file__).resolve().parents[3] / "shared" / "data"
    if repo_relative.is_dir():  # editable install: src/imr/paths.py -> <repo>/../shared/data
        return repo_relative
    return Path.cwd().parent / "shared" / "data"


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` atomically (with
    the usual umask permissions, not mkstemp's 0600), on any error it is removed and ``path``
    keeps its previous content. Creates the parent folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
