"""Reading what `imr experiment` wrote, for the experiment tests."""

from __future__ import annotations

import json
from pathlib import Path


def results(out: Path, name: str) -> dict:
    """``out/<name>/results.json`` of an experiment (``name``: its folder, variant included)."""
    return json.loads((out / name / "results.json").read_text())
