"""The one way files are written: atomically, through a uniquely named temp file beside them.

`atomic_output(path)` yields a temp path (``mkstemp``: unique, so concurrent writers of the same
file never share a temp name); on success it replaces ``path`` with ``os.replace`` (after an
``fsync`` when asked), on any error the temp file is removed and ``path`` keeps its content.
`write_text` / `write_bytes` / `write_json` are the common cases.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

import orjson

TMP_SUFFIX = ".tmp"


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, suffix: str = TMP_SUFFIX, fsync: bool = False) -> Iterator[Path]:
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
        if fsync:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path: str | os.PathLike, text: str, fsync: bool = False) -> Path:
    """``text`` at ``path``, atomically; returns the path."""
    with atomic_output(path, fsync=fsync) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_bytes(path: str | os.PathLike, data: bytes, fsync: bool = False) -> Path:
    """``data`` at ``path``, atomically; returns the path."""
    with atomic_output(path, fsync=fsync) as tmp:
        tmp.write_bytes(data)
    return Path(path)


_JSON_OPTIONS = (orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS | orjson.OPT_SERIALIZE_NUMPY
                 | orjson.OPT_NON_STR_KEYS | orjson.OPT_APPEND_NEWLINE)


def write_json(path: str | os.PathLike, obj: Any, fsync: bool = False) -> Path:
    """``obj`` as JSON at ``path``, atomically; returns the path. The project's one JSON writer:
    keys sorted, two-space indent, a final newline; NaN and infinities written as ``null``
    (strict JSON, which every reader accepts); NumPy arrays and scalars as numbers; any other
    object as ``float(obj)`` (0-d tensors), else a `TypeError` naming its type."""
    return write_bytes(path, orjson.dumps(obj, default=float, option=_JSON_OPTIONS), fsync=fsync)
