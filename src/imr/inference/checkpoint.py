"""Checkpoints and weights: atomic writes, safe loads, export to safetensors.

Every weight loader in the project goes through here and uses either safetensors or
``torch.load(weights_only=True)``; a file whose unpickling would construct arbitrary objects
(and so could run code) is refused with `UnsafeCheckpointError`.

- Lightning checkpoints (``.ckpt``) are written by `AtomicCheckpointIO`: ``torch.save`` to a
  temp file in the same folder, fsync, ``os.replace``, so a killed run never leaves a torn
  ``last.ckpt``. They hold only tensors and plain containers (the run config is stored as a
  plain dict under ``"imr_config"``), so they load with ``weights_only=True``.
  `AtomicCheckpointIO` subclasses a Lightning class, so it is built on first access (module
  ``__getattr__``): importing this module, `load_model` and ``imr predict`` never import
  Lightning, only training does.
- Exported weights (``.safetensors``) hold the model ``state_dict`` only, with a JSON sidecar
  ``<name>.json`` carrying the model config (the same JSON is also in the safetensors header
  metadata under ``"imr_model_config"``).
"""

from __future__ import annotations

import functools
import json
import os
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from imr.config import from_dict, to_dict
from imr.io import atomic_output, write_text
from imr.model.config import ModelConfig
from imr.model.imr import IMR

if TYPE_CHECKING:
    from lightning.pytorch.plugins.io import TorchCheckpointIO

CONFIG_KEY = "imr_config"  # plain-dict RunConfig inside a Lightning checkpoint
MODEL_PREFIX = "model."  # the LightningModule holds the IMR model as `self.model`
WEIGHTS_FORMAT = "imr-weights"
WEIGHTS_VERSION = 1


class UnsafeCheckpointError(RuntimeError):
    """A checkpoint that cannot be loaded with ``weights_only=True``."""


class CheckpointError(ValueError):
    """A checkpoint or weights file that is unreadable (empty, truncated) or does not fit its config."""


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` to a temp file beside ``path``, fsync, then ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path, fsync=True) as tmp:
        torch.save(obj, tmp)


def safe_torch_load(path: str | Path, map_location: Any = "cpu") -> dict[str, Any]:
    """``torch.load(path, weights_only=True)``; refuses anything beyond tensors and containers."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path}: empty file, not a checkpoint; use another checkpoint of the run "
                              "(e.g. checkpoints/epoch=N.ckpt) or retrain")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        raise UnsafeCheckpointError(
            f"{path}: refused to load: it holds objects other than tensors and plain containers "
            f"(unpickling them could run code). Only load checkpoints you trust, and re-save "
            f"them as weights with `imr export`. Detail: {_first_line(e)}"
        ) from None
    except (RuntimeError, EOFError) as e:  # torn zip archive, truncated pickle stream
        raise CheckpointError(
            f"{path}: unreadable checkpoint (truncated or not written by torch.save: {_first_line(e)}); "
            "use another checkpoint of the run (e.g. checkpoints/epoch=N.ckpt) or retrain"
        ) from None


LAZY_CHECKPOINT_IO = "AtomicCheckpointIO"  # the module attribute built on first access


@functools.cache
def _atomic_checkpoint_io_class() -> type[TorchCheckpointIO]:
    """Build `AtomicCheckpointIO` (once): the only place this module imports Lightning."""
    # lazy: Lightning takes seconds to import and only training needs it (predict/export do not)
    from lightning.pytorch.plugins.io import TorchCheckpointIO

    class AtomicCheckpointIO(TorchCheckpointIO):
        """Lightning CheckpointIO: atomic local writes, ``weights_only=True`` loads."""

        def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any = None) -> None:
            if storage_options is not None:
                raise TypeError("AtomicCheckpointIO.save_checkpoint: storage_options is not supported")
            atomic_torch_save(checkpoint, path)

        def load_checkpoint(
            self,
            path: Any,
            map_location: Callable | str | None = "cpu",
            weights_only: bool | None = None,
        ) -> dict[str, Any]:
            return safe_torch_load(path, map_location=map_location)

    # found, pickled and shown as imr.inference.checkpoint.AtomicCheckpointIO (see __getattr__ below)
    AtomicCheckpointIO.__module__, AtomicCheckpointIO.__qualname__ = __name__, LAZY_CHECKPOINT_IO
    return AtomicCheckpointIO


def __getattr__(name: str) -> Any:
    """``imr.inference.checkpoint.AtomicCheckpointIO``: imports Lightning on first access only."""
    if name == LAZY_CHECKPOINT_IO:
        cls = _atomic_checkpoint_io_class()
        globals()[name] = cls  # later lookups skip this hook
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def model_state_from_checkpoint(ckpt: dict[str, Any], path: Path) -> dict[str, torch.Tensor]:
    """The IMR ``state_dict`` inside a Lightning checkpoint (the ``model.`` prefix removed)."""
    if "state_dict" not in ckpt:
        raise ValueError(f"{path}: not a Lightning checkpoint (no 'state_dict'); keys: {sorted(ckpt)[:10]}")
    state = {k[len(MODEL_PREFIX):]: v for k, v in ckpt["state_dict"].items() if k.startswith(MODEL_PREFIX)}
    if not state:
        raise ValueError(f"{path}: its state_dict has no '{MODEL_PREFIX}*' weights")
    return state


def model_config_from_checkpoint(ckpt: dict[str, Any], path: Path) -> ModelConfig:
    """The `ModelConfig` stored (as a plain dict) in a Lightning checkpoint."""
    cfg = ckpt.get(CONFIG_KEY)
    if not isinstance(cfg, dict) or "model" not in cfg:
        raise ValueError(f"{path}: no '{CONFIG_KEY}.model' in the checkpoint; was it written by imr train?")
    return stored_model_config(cfg["model"])


# Fields added to ModelConfig after weights were first saved, with the value that weights saved
# without them were trained with (their default changed the model's function).
FIELDS_BEFORE_DEFAULT = {"angle_embedding": "linear"}


def stored_model_config(stored: dict[str, Any]) -> ModelConfig:
    """The `ModelConfig` of a stored model dict; fields it predates take their old value
    (`FIELDS_BEFORE_DEFAULT`), not today's default, so older weights load as trained."""
    return from_dict(ModelConfig, FIELDS_BEFORE_DEFAULT | stored, prefix="model.")


def sidecar_path(weights: str | Path) -> Path:
    """``W.safetensors`` -> ``W.json``."""
    return Path(weights).with_suffix(".json")


def export_weights(ckpt_path: str | Path, out: str | Path) -> Path:
    """Write a checkpoint's model weights to ``out`` (safetensors) plus its JSON sidecar.

    Both files are written atomically. Returns ``out``.
    """
    ckpt_path, out = Path(ckpt_path), Path(out)
    if out.suffix != ".safetensors":
        raise ValueError(f"{out}: the output must end in .safetensors")
    ckpt = safe_torch_load(ckpt_path)
    state = model_state_from_checkpoint(ckpt, ckpt_path)
    model_cfg = model_config_from_checkpoint(ckpt, ckpt_path)
    meta = {
        "format": WEIGHTS_FORMAT,
        "version": WEIGHTS_VERSION,
        "model": to_dict(model_cfg),
        "source_checkpoint": str(ckpt_path),
        "epoch": ckpt.get("epoch"),
        "global_step": ckpt.get("global_step"),
    }
    text = json.dumps(meta, indent=2, sort_keys=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().clone().contiguous() for k, v in state.items()}  # no shared storage
    with atomic_output(out, fsync=True) as tmp:
        save_file(tensors, str(tmp), metadata={"imr_model_config": json.dumps(to_dict(model_cfg))})
    write_text(sidecar_path(out), text + "\n", fsync=True)
    return out


def _load_safetensors(path: Path) -> tuple[ModelConfig, dict[str, torch.Tensor]]:
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            state = {k: f.get_tensor(k) for k in f.keys()}
            header = f.metadata() or {}
    except Exception as e:  # the Rust reader raises its own SafetensorError
        raise CheckpointError(f"{path}: unreadable weights file (truncated or not safetensors: "
                              f"{_first_line(e)}); re-run imr export") from None
    side = sidecar_path(path)
    if side.is_file():
        try:
            model_dict = json.loads(side.read_text())["model"]
        except (json.JSONDecodeError, KeyError) as e:
            raise ValueError(f"{side}: not an imr weights sidecar ({e}); re-run imr export") from None
    elif "imr_model_config" in header:
        model_dict = json.loads(header["imr_model_config"])
    else:
        raise ValueError(f"{path}: no model config (neither {side.name} nor header metadata); re-run imr export")
    return stored_model_config(model_dict), state


def load_model(path: str | Path, map_location: str | torch.device = "cpu") -> torch.nn.Module:
    """An `imr.model.imr.IMR` in eval mode from a ``.ckpt`` or ``.safetensors`` file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: weights not found")
    if path.suffix == ".safetensors":
        model_cfg, state = _load_safetensors(path)
    elif path.suffix == ".ckpt":
        return model_from_checkpoint(safe_torch_load(path), path, map_location)
    else:
        raise ValueError(f"{path}: expected a .ckpt (imr train) or .safetensors (imr export) file")
    config_file = sidecar_path(path) if sidecar_path(path).is_file() else path
    return _build(model_cfg, state, path, config_file, map_location)


def model_or_load(model: Any) -> Any:
    """``model`` itself, or `load_model` of it where it is a path (a checkpoint to load only when needed)."""
    return load_model(model) if isinstance(model, (str, os.PathLike)) else model


def model_from_checkpoint(ckpt: dict, path: str | Path, map_location: str | torch.device = "cpu") -> torch.nn.Module:
    """`load_model` of the already loaded training checkpoint ``ckpt`` (read from ``path``, named in errors)."""
    path = Path(path)
    return _build(model_config_from_checkpoint(ckpt, path), model_state_from_checkpoint(ckpt, path), path, path,
                  map_location)


def _build(model_cfg, state: dict, path: Path, config_file: Path, map_location) -> torch.nn.Module:
    """``IMR(model_cfg)`` holding ``state``, in eval mode; a mismatch names ``path`` and ``config_file``."""
    model = IMR(model_cfg)
    mismatch = state_mismatch(model.state_dict(), state)
    if mismatch:
        raise CheckpointError(f"{path}: weights do not match the model config in {config_file}: {mismatch}; "
                              "re-run imr export, or keep the weights with their own config")
    model.load_state_dict(state)
    return model.to(map_location).eval()


MAX_LISTED_KEYS = 3  # parameter names shown in a mismatch message


def state_mismatch(expected: dict[str, torch.Tensor], found: dict[str, torch.Tensor]) -> str:
    """What differs between two state dicts (missing / unexpected keys, shapes); "" if they fit."""
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    shapes = [f"{k} {list(found[k].shape)} != {list(expected[k].shape)}"
              for k in sorted(set(expected) & set(found)) if found[k].shape != expected[k].shape]
    parts = []
    if shapes:
        parts.append(f"{len(shapes)} shapes differ ({'; '.join(shapes[:MAX_LISTED_KEYS])})")
    if missing:
        parts.append(f"missing {missing[:MAX_LISTED_KEYS]}")
    if unexpected:
        parts.append(f"unexpected {unexpected[:MAX_LISTED_KEYS]}")
    return ", ".join(parts)
