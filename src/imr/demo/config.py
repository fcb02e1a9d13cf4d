"""`DemoConfig`: every parameter of one ``imr demo`` run; `QUICK` is ``--quick``."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

from imr.training.model_size import TINY_MODEL


@dataclass(frozen=True)
class DemoConfig:
    """Every parameter of one demo run (the training hyperparameters live in ``config``)."""

    config: str = "configs/demo.yaml"
    """training RunConfig YAML; its data paths are replaced by the demo's caches (relative paths
    are looked up in the working directory, then in the repository)"""
    overrides: tuple[str, ...] = ()
    """extra ``key.sub=value`` overrides of the training config, applied last"""
    num_train: int = 800
    """synthetic training scenarios"""
    num_val: int = 200
    """synthetic validation scenarios (the ones scored in the report)"""
    seed: int = 0
    """synthetic dataset seed (same seed and indices, same bytes)"""
    val_offset: int = 1_000_000
    """index of the first validation scenario; train uses 0..num_train-1, so the splits are disjoint"""
    workers: int = 2
    """worker processes of synth and prep"""
    predict_batch_size: int = 16
    """scenes per batch when predicting"""
    num_gallery: int = 4
    """validation scenes drawn in the gallery (plus one decoder-refinement figure)"""
    threads: int = 0
    """torch intra-op threads while the demo runs (0 = torch's default, one per core); 1 is
    much faster on a machine whose cores are already busy (thread oversubscription)"""
    progress: bool = True
    """progress bars on stderr"""

    def __post_init__(self) -> None:
        if self.num_train < 1 or self.num_val < 1:
            raise ValueError(f"DemoConfig: num_train={self.num_train} and num_val={self.num_val} must be >= 1")
        if self.val_offset < self.num_train:
            raise ValueError(f"DemoConfig: val_offset={self.val_offset} overlaps the training indices 0..{self.num_train - 1}")
        if self.workers < 1 or self.predict_batch_size < 1 or self.num_gallery < 0 or self.threads < 0:
            raise ValueError("DemoConfig: workers and predict_batch_size must be >= 1, num_gallery and threads >= 0")


# --quick: a few scenes and a few training steps of a tiny model (what tests/test_demo.py runs)
QUICK = DemoConfig(
    num_train=6, num_val=3, num_gallery=2, predict_batch_size=4, threads=1,
    overrides=TINY_MODEL.overrides() + (
        "trainer.max_epochs=1", "trainer.max_steps=3", "trainer.limit_val_batches=1", "trainer.val_check_interval=1.0",
        "trainer.num_sanity_val_steps=0", "trainer.accelerator=cpu", "trainer.devices=1",
        "trainer.log_every_n_steps=1", "data.batch_size=2", "data.val_batch_size=2", "data.num_workers=0",
    ),
)


class DemoError(RuntimeError):
    """A demo stage failed; the message names the stage, the cause and what to do."""


def demo_config(quick: bool = False, **changes: Any) -> DemoConfig:
    """`DemoConfig` (or `QUICK` with ``quick``) with ``changes`` applied; ``overrides`` are appended."""
    base = QUICK if quick else DemoConfig()
    extra = tuple(changes.pop("overrides", ()) or ())
    return replace(base, overrides=base.overrides + extra, **{k: v for k, v in changes.items() if v is not None})


def describe(cfg: DemoConfig) -> dict:
    """``cfg`` as a plain dict (for the report)."""
    return asdict(cfg)
