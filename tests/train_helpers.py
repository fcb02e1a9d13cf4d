"""Helpers shared by the cache, prep, training, checkpoint and config tests: raw folders, tiny caches, configs."""

from __future__ import annotations

from pathlib import Path

from imr.config import apply_overrides, from_dict, load_yaml
from imr.training.model_size import TINY_MODEL
from imr.training.run_config import RunConfig


def link_raw(dirs: list[Path], raw: Path) -> Path:
    """A raw folder of symlinks ``raw/<split>/<id>`` to the real scenario folders."""
    for d in dirs:
        (raw / d.parent.name).mkdir(parents=True, exist_ok=True)
        (raw / d.parent.name / d.name).symlink_to(d, target_is_directory=True)
    return raw


def make_cache(raw: Path, out: Path, source: str = "av2") -> Path:
    """Prep ``raw`` into a cache at ``out`` (the real `imr prep`, quietly)."""
    from imr.data.cache import prep

    prep(source, raw, out, workers=1, progress=False)
    return out


def synth_cache(tmp: Path, num: int = 2, seed: int = 0) -> Path:
    """``num`` synthetic AV2 scenarios (`imr synth`) prepped into a cache under ``tmp``."""
    from imr.data.synth import generate_dataset

    generate_dataset(tmp / "raw", num=num, seed=seed, progress=False)
    return make_cache(tmp / "raw", tmp / "cache", source="synth")


def tiny_config(cache: Path, run_root: Path, overrides: list[str] = (), base: Path | None = None) -> RunConfig:
    """A CPU, float32, deterministic config on ``cache`` (train = val), built on ``base``
    (a YAML file) or the dataclass defaults with the tiny model."""
    data = load_yaml(base) if base is not None else {"model": TINY_MODEL.fields()}
    fixed = [
        f"data.train_cache={cache}", f"data.val_cache={cache}", "data.batch_size=1",
        "data.val_batch_size=2", "data.num_workers=0", f"run_root={run_root}",
        "trainer.accelerator=cpu", "trainer.devices=1", "trainer.strategy=auto",
        "trainer.precision='32'", "trainer.deterministic=true", "trainer.enable_progress_bar=false",
        "trainer.log_every_n_steps=1", "trainer.num_sanity_val_steps=0",
    ]
    return from_dict(RunConfig, apply_overrides(data, fixed + list(overrides)))
