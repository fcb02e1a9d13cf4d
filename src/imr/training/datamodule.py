"""Scene caches -> DataLoaders of `Batch`, with a data order that survives a resume.

- `EpochSampler` shards and (optionally) shuffles indices as a pure function of
  ``(seed, epoch, rank, world_size)``: the same run gives the same order on any restart, and
  DDP ranks get disjoint shards without Lightning re-creating the loaders (the Trainer is
  built with ``use_distributed_sampler=False``). Training shards are padded (repeating the
  first indices) so that every rank runs the same number of steps; validation shards are not
  (metrics are sums synced by torchmetrics, so nothing is counted twice).
- `ResumableDataLoader` counts the batches it has yielded in the current epoch and exposes
  ``state_dict`` / ``load_state_dict``; Lightning stores that state in every checkpoint and,
  on a mid-epoch resume, the loader skips exactly the batches already trained on. Its
  ``__iter__`` is lazy, so the epoch set by Lightning after ``iter()`` is the one used.
- ``data.mirror`` reflects each training scene with probability 1/2, and ``data.reverse`` plays
  it backwards with probability 1/2 (independently), drawn by the sampler from the same
  ``(seed, epoch)``, so the augmentation also survives a resume.
- The loaders get their own ``torch.Generator``, so creating an iterator never draws from
  the global RNG (which drives dropout and must continue exactly across a resume).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import lightning.pytorch as pl
import torch
from torch.utils.data import DataLoader, Sampler

from imr.data.cache import SceneCache
from imr.data.dataset import MIRROR, REVERSE, SceneDataset, collate
from imr.data.scene import Scene
from imr.training.run_config import DataConfig


class MissingCacheError(FileNotFoundError):
    """A scene cache named in the config does not exist."""


class EmptyCacheError(ValueError):
    """A scene cache named in the config holds no scenes (training on it would do nothing)."""


def _make_hint(source: str, split: str, path: Path) -> str:
    raw = {"av2": f"<av2>/{split}", "synth": f"runs/synth/{split}", "eth_ucy": f"<eth_ucy>/<scene>/{split}"}[source]
    make = f"imr prep --source {source} --raw {raw} --out {path}"
    if source == "synth":
        make = f"imr synth --out {raw} --num-scenes N && " + make
    return make


def open_cache(path: str | Path, source: str, split: str) -> Sequence[Scene]:
    """`SceneCache` at ``path``; a clear error that says how to build it if it is missing."""
    path = Path(path)
    if not (path / "index.json").is_file():
        raise MissingCacheError(
            f"data.{split}_cache: no scene cache at {path} (missing {path / 'index.json'}). "
            f"Build it first, e.g.: {_make_hint(source, split, path)} "
            f"(or point data.{split}_cache at an existing cache with --set data.{split}_cache=DIR)"
        )
    return SceneCache(path)


class EpochSampler(Sampler[int]):
    """Indices of this rank's shard for the current epoch; ``start`` skips the first ones."""

    def __init__(self, num_items: int, shuffle: bool, seed: int, rank: int = 0, world_size: int = 1,
                 pad: bool = True, mirror: bool = False, reverse: bool = False):
        if num_items < 1:
            raise ValueError("EpochSampler: the dataset is empty")
        self.num_items, self.shuffle, self.seed = num_items, shuffle, seed
        self.mirror, self.reverse = mirror, reverse
        self.rank, self.world_size, self.pad = rank, world_size, pad
        self.epoch = 0
        self.start = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def indices(self) -> list[int]:
        """This rank's full index list for ``self.epoch``. With ``mirror``, each scene is drawn
        mirrored (index ``N + i``, `imr.data.dataset.SceneDataset`) with probability 1/2, after the
        shuffle and from the same generator, so the order is the one without ``mirror``; with
        ``reverse``, played backwards (``2N + i``, ``3N + i`` if also mirrored) with probability
        1/2, drawn after the mirror draws, so those are the ones without ``reverse``."""
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        if self.shuffle:
            order = torch.randperm(self.num_items, generator=g).tolist()
        else:
            order = list(range(self.num_items))
        code = [0] * self.num_items  # per position: which view (`SceneDataset`)
        if self.mirror:
            flip = torch.randint(0, 2, (self.num_items,), generator=g).tolist()  # [N] per position
            code = [c | MIRROR * f for c, f in zip(code, flip)]
        if self.reverse:
            back = torch.randint(0, 2, (self.num_items,), generator=g).tolist()
            code = [c | REVERSE * b for c, b in zip(code, back)]
        order = [i + self.num_items * c for i, c in zip(order, code)]
        if self.pad:
            total = -(-self.num_items // self.world_size) * self.world_size
            order += (order * (total // self.num_items + 1))[: total - self.num_items]
        return order[self.rank :: self.world_size]

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices()[self.start :])

    def __len__(self) -> int:  # the full shard length, also while resuming mid-epoch
        if self.pad:
            return -(-self.num_items // self.world_size)
        return len(range(self.rank, self.num_items, self.world_size))


class ResumableDataLoader(DataLoader):
    """A DataLoader over an `EpochSampler` that can resume mid-epoch (see module docstring)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if not isinstance(self.sampler, EpochSampler):
            raise TypeError("ResumableDataLoader needs sampler=EpochSampler(...)")
        self._yielded = 0  # batches of the current epoch handed out
        self._resume: dict | None = None

    def __iter__(self):
        sampler: EpochSampler = self.sampler
        skip = 0
        if self._resume is not None and self._resume["epoch"] == sampler.epoch:
            skip = int(self._resume["batches"])
        self._resume = None
        sampler.start = skip * self.batch_size
        self._yielded = skip
        try:
            for batch in super().__iter__():
                self._yielded += 1
                yield batch
        finally:
            sampler.start = 0

    def state_dict(self) -> dict:
        return {"epoch": self.sampler.epoch, "batches": self._yielded}

    def load_state_dict(self, state: dict) -> None:
        self._resume = {"epoch": int(state["epoch"]), "batches": int(state["batches"])}


class SceneDataModule(pl.LightningDataModule):
    """Train/val loaders over the caches of a `DataConfig` (test = the val cache)."""

    def __init__(self, cfg: DataConfig, seed: int):
        super().__init__()
        self.cfg, self.seed = cfg, seed
        self.train_scenes: Sequence[Scene] | None = None
        self.val_scenes: Sequence[Scene] | None = None
        self._train_loader: ResumableDataLoader | None = None
        self._pending_state: dict | None = None  # loader state restored from a checkpoint

    def check(self) -> None:
        """Raise `MissingCacheError` / `EmptyCacheError` now if a cache is missing or holds no
        scenes (before any Trainer starts or any run folder is written)."""
        for split, path in (("train", self.cfg.train_cache), ("val", self.cfg.val_cache)):
            if len(open_cache(path, self.cfg.source, split)) == 0:
                raise EmptyCacheError(
                    f"data.{split}_cache: the scene cache at {path} holds no scenes (every input failed "
                    f"in `imr prep`? see {Path(path) / 'index.json'}); rebuild it from good inputs or point "
                    f"data.{split}_cache at another cache"
                )

    def setup(self, stage: str | None = None) -> None:
        if self.train_scenes is None and stage in (None, "fit"):
            self.train_scenes = open_cache(self.cfg.train_cache, self.cfg.source, "train")
        if self.val_scenes is None:
            self.val_scenes = open_cache(self.cfg.val_cache, self.cfg.source, "val")

    def _rank(self) -> tuple[int, int]:
        t = self.trainer
        return (t.global_rank, t.world_size) if t is not None else (0, 1)

    def _loader(self, scenes: Sequence[Scene], batch_size: int, train: bool) -> DataLoader:
        rank, world = self._rank()
        sampler = EpochSampler(len(scenes), shuffle=train and self.cfg.shuffle, seed=self.seed,
                               rank=rank, world_size=world, pad=train, mirror=train and self.cfg.mirror,
                               reverse=train and self.cfg.reverse)
        cls = ResumableDataLoader if train else DataLoader
        pin = self.cfg.pin_memory and self.trainer is not None and self.trainer.strategy.root_device.type == "cuda"
        return cls(
            SceneDataset(scenes),
            batch_size=batch_size,
            sampler=sampler,
            collate_fn=collate,
            num_workers=self.cfg.num_workers,
            pin_memory=pin,
            persistent_workers=False,
            generator=torch.Generator().manual_seed(self.seed),
        )

    def train_dataloader(self) -> DataLoader:
        loader = self._loader(self.train_scenes, self.cfg.batch_size, train=True)
        if self._pending_state is not None:
            loader.load_state_dict(self._pending_state)
            self._pending_state = None
        self._train_loader = loader
        return loader

    # The data position is also saved here (not only by Lightning's fit loop): Lightning builds
    # the train loader before it restores the loops when configure_optimizers asks for
    # trainer.estimated_stepping_batches, and then never hands the loop's loader state over.
    def state_dict(self) -> dict:
        return {} if self._train_loader is None else {"train_loader": self._train_loader.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self._pending_state = state.get("train_loader")

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_scenes, self.cfg.val_batch_size, train=False)
