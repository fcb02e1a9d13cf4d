"""Seed aggregation and markdown tables of experiment metrics.

Metrics are the nested dicts `imr.evaluation.evaluate.evaluate` returns (``{"multi": {...}, "single":
{...}, "synthetic": {...}}``); `flatten` names them ``group/metric``. Over seeds a cell is
``mean ± std`` with the *sample* standard deviation (``ddof = 1``, the spread one would expect
between two seeds); with one seed the std is undefined and the cell shows the mean only.
Missing values (a K = 1 baseline has no K = 6 metric) are ``—``.
"""

from __future__ import annotations

import math
from typing import Iterable, Mapping, Sequence

import numpy as np


def flatten(metrics: Mapping) -> dict[str, float]:
    """``{"multi": {"avgMinFDE6": x}}`` -> ``{"multi/avgMinFDE6": x}`` (numbers only)."""
    out = {}
    for group, values in metrics.items():
        if isinstance(values, Mapping):
            for k, v in values.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    out[f"{group}/{k}"] = float(v)
    return out


def mean_std(values: Sequence[float]) -> dict[str, float | int]:
    """``{"mean", "std", "n"}`` of the finite ``values``; std is the sample std (NaN if n < 2)."""
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if x.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    std = float(x.std(ddof=1)) if x.size > 1 else float("nan")
    return {"mean": float(x.mean()), "std": std, "n": int(x.size)}


def aggregate(runs: Iterable[Mapping]) -> dict[str, dict]:
    """Per flattened metric, `mean_std` over the metric dicts ``runs`` (one per seed)."""
    flat = [flatten(r) for r in runs]
    names = sorted(set().union(*flat)) if flat else []
    return {n: mean_std([f[n] for f in flat if n in f]) | {"values": [f.get(n) for f in flat]} for n in names}


def cell(stat: Mapping | None, digits: int = 3) -> str:
    """``"1.234 ± 0.056"``, ``"1.234"`` (one seed) or ``"—"``."""
    if not stat or stat.get("n", 0) == 0 or not math.isfinite(stat["mean"]):
        return "—"
    m = f"{stat['mean']:.{digits}f}"
    return m if not math.isfinite(stat.get("std", float("nan"))) else f"{m} ± {stat['std']:.{digits}f}"


def markdown_table(rows: Mapping[str, Mapping[str, Mapping]], columns: Sequence[str],
                   headers: Sequence[str] | None = None, digits: int = 3) -> str:
    """A markdown table: one row per label of ``rows`` (``{label: {column: stat}}``), a cell per column."""
    headers = list(headers or [c.split("/")[-1] for c in columns])
    lines = ["| | " + " | ".join(headers) + " |", "|---" * (len(columns) + 1) + "|"]
    for label, stats in rows.items():
        lines.append(f"| {label} | " + " | ".join(cell(stats.get(c), 0 if c.startswith("run/") else digits)
                                                  for c in columns) + " |")
    return "\n".join(lines)


def single(metrics: Mapping) -> dict[str, dict]:
    """One run as table stats (n = 1, no std)."""
    return aggregate([metrics])


# Columns of the synthetic-world tables (K = 6 worlds; "1" = the most likely one).
MULTI_COLUMNS = ("multi/avgBrierMinFDE6", "multi/avgMinFDE6", "multi/avgMinADE6", "multi/actorMR6",
                 "multi/actorCR6", "multi/avgMinFDE1", "multi/avgMinADE1")
SINGLE_COLUMNS = ("single/brier-minFDE6", "single/minFDE6", "single/minADE6", "single/MR6",
                  "single/minFDE1", "single/minADE1", "single/MR1")
EXTRA_COLUMNS = ("synthetic/mode_coverage", "synthetic/mode_coverage_weighted", "multi/collision_rate",
                 "plausibility/dac_weighted", "plausibility/gt_dac", "plausibility/path_ratio",
                 "plausibility/heading_change")
EXTRA_HEADERS = ("coverage", "coverage (p-weighted)", "collision rate", "DAC (p-weighted)",
                 "DAC of the truth", "path ratio", "heading change [deg/step]")
