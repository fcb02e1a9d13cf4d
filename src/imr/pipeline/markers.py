"""Done-markers of pipeline stage outputs: what makes a finished stage reusable.

Every stage output carries a marker ``.demo-done.json`` (beside a file: ``<file>.demo-done.json``)
holding a *key*, a hash of the stage's parameters and of the markers of its inputs (`stage_key`). A
stage whose marker is `done` with the same key is skipped; a changed parameter changes the key.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from imr.io import write_text

MARKER = ".demo-done.json"


def stage_key(*parts: Any) -> str:
    """A short stable hash of JSON-able ``parts``."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def marker_path(path: Path) -> Path:
    return path / MARKER if path.is_dir() or not path.suffix else path.with_name(path.name + MARKER)


def read_marker(path: Path) -> dict | None:
    """The marker of the stage output ``path`` (a folder or a file), or None."""
    try:
        return json.loads(marker_path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def write_marker(path: Path, info: dict) -> dict:
    """Write ``info`` as the marker of ``path`` (atomically); returns ``info``."""
    marker = marker_path(path)
    write_text(marker, json.dumps(info, indent=1, sort_keys=True))
    return info


def done(path: Path, key: str) -> dict | None:
    """The marker of ``path`` if it is finished with ``key``."""
    m = read_marker(path)
    return m if m is not None and m.get("key") == key and m.get("done") else None
