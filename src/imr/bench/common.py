"""Helpers shared by ``imr bench neighbors`` and ``imr bench model``: the model config, scenes.

- `model_config`: the ``model:`` section of a run config (``--config``, default
  ``configs/av2.yaml``) plus ``--set model.x=...`` overrides, or the `ModelConfig` defaults
  (the paper values) for ``--config defaults`` or when the default file is absent (run from
  outside the repository), with a line saying which was used. A ``--config`` path given and
  missing is an error, never a silent fallback.
- `read_scenes`: real AV2 scenario folders under a directory -> Scenes.
- `synth_scenes`: ``n`` synthetic AV2 scenes (`imr.data.synth`), written to a temporary
  folder and read back with the same reader as real data.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from imr.config import ConfigError, apply_overrides, from_dict
from imr.data.av2 import read_scenario
from imr.data.cache import SceneCache
from imr.data.cache_format import INDEX_NAME
from imr.data.scene import Scene
from imr.data.synth import generate_dataset
from imr.model.config import ModelConfig
from imr.training.run_config import RunConfig, load_run_config

DEFAULT_CONFIG = Path("configs/av2.yaml")
DEFAULTS = "defaults"
"""``--config defaults``: the `ModelConfig` defaults (the paper values), no file."""


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config`` and ``--set`` (repeatable ``model.key=value``)."""
    parser.add_argument("--config", default=None,
                        help=f"run config whose model: section is used (default {DEFAULT_CONFIG}, "
                             f"or the paper defaults when it is absent); '{DEFAULTS}' = the "
                             "ModelConfig defaults")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="override a config value, e.g. model.hidden_dim=32")


def model_config(path: str | Path | None, overrides: list[str]) -> tuple[ModelConfig, str]:
    """``(ModelConfig, where it came from)`` for ``--config path`` (None: `DEFAULT_CONFIG`, or
    the defaults when it is absent; `DEFAULTS`: the defaults). A given path that does not
    exist raises FileNotFoundError."""
    if path is not None and str(path) != DEFAULTS and not Path(path).is_file():
        raise FileNotFoundError(f"--config {path}: no such file (leave --config out for "
                                f"{DEFAULT_CONFIG}, or give --config {DEFAULTS} for the paper "
                                "defaults)")
    if path is None and DEFAULT_CONFIG.is_file():
        path = DEFAULT_CONFIG
    if path is not None and str(path) != DEFAULTS:
        return load_run_config(path, overrides).model, str(path)
    try:
        cfg = from_dict(RunConfig, apply_overrides({}, overrides)).model
    except ConfigError as e:
        raise ConfigError(f"--set: {e}") from None
    where = "ModelConfig defaults (paper values)"
    if path is None:
        where += f"; {DEFAULT_CONFIG} does not exist"
    if overrides:
        where += f"; overrides {' '.join(overrides)}"
    return cfg, where


def scenario_dirs(raw: Path) -> list[Path]:
    """Every folder under ``raw`` holding a ``scenario_*.parquet``, sorted."""
    return sorted({p.parent for p in Path(raw).rglob("scenario_*.parquet")})


def read_scenes(raw: Path, limit: int | None = None, sample: int | None = None, seed: int = 0) -> list[Scene]:
    """Scenes of the AV2 scenario folders under ``raw``, or of the scene cache ``raw`` (``imr
    prep`` output of any source: ETH/UCY windows too); the first ``limit``, or (cache only)
    ``sample`` drawn without replacement with ``seed``; error if none."""
    if (raw / INDEX_NAME).is_file():
        cache = SceneCache(raw)
        if sample is not None:
            pick = np.random.default_rng(seed).choice(len(cache), size=min(sample, len(cache)), replace=False)
            return [cache[int(i)] for i in pick]
        return [cache[i] for i in range(len(cache) if limit is None else min(limit, len(cache)))]
    if sample is not None:
        raise ValueError(f"{raw}: --sample needs a scene cache (imr prep output); use --scenes for scenario folders")
    dirs = scenario_dirs(raw)
    if not dirs:
        raise FileNotFoundError(f"{raw}: no AV2 scenario folders (scenario_*.parquet) found; "
                                "give --raw a folder of AV2 scenarios")
    return [read_scenario(d) for d in dirs[:limit]]


def synth_scenes(num: int, seed: int = 0) -> list[Scene]:
    """``num`` synthetic AV2 scenes of dataset ``seed`` (empty list if ``num`` is 0)."""
    if num <= 0:
        return []
    with tempfile.TemporaryDirectory(prefix="imr_bench_synth_") as tmp:
        generate_dataset(tmp, num, seed, progress=False)
        return [read_scenario(d) for d in scenario_dirs(Path(tmp))]
