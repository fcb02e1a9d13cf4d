"""Run a model (or a baseline) over a data folder or cache and write a predictions file.

``predict(model, data, out)`` batches the scenes with `collate`, runs the model in eval mode
under ``torch.inference_mode``, converts each batch once to the global frame with
`from_model_output` and writes one `PredictionSet` (`write_predictions`, atomic).

Data: a scene cache (``imr prep`` output, has ``index.json``), one scenario folder, or a folder
of scenario folders (AV2 or ``imr synth`` layout: ``<id>/scenario_<id>.parquet`` +
``log_map_archive_<id>.json``), read lazily with `read_scenario`.

Per-iteration predictions (decision): with ``all_iterations=True`` the file ``out`` holds the
last decoder iteration run and every iteration ``i`` also goes to its own file
``iteration_path(out, i)`` = ``PRED.iter{i}.parquet`` beside it, in the same format; each file
records its iteration index in its metadata (``PredictionSet.iteration``). ``imr viz
--iterations`` reads those files. The format stays one iteration per file, so every reader
(eval, submit, ensemble) works on each of them unchanged.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from imr.batch import Prediction
from imr.data.av2 import read_scenario, scenario_folders
from imr.data.cache import SceneCache
from imr.data.dataset import SceneDataset, collate
from imr.data.scene import Scene
from imr.inference.predictions import (PredictionSet, concatenate, from_model_output, mirror_predictions,
                                      write_predictions)

Model = Callable[..., Prediction]  # model(batch, iterations=n) -> Prediction


class PredictError(ValueError):
    """Data or settings that ``predict`` cannot work with; the message says what to do."""


# --- data ---------------------------------------------------------------------------------


class ScenarioFolders(Sequence):
    """Lazy sequence of `Scene` read from scenario folders; ids are the folder names."""

    def __init__(self, folders: Sequence[Path]) -> None:
        self.folders = [Path(f) for f in folders]
        self._positions = {f.name: i for i, f in enumerate(self.folders)}

    def __len__(self) -> int:
        return len(self.folders)

    def __getitem__(self, i: int) -> Scene:
        return read_scenario(self.folders[int(i)])

    @property
    def scenario_ids(self) -> list[str]:
        return [f.name for f in self.folders]

    def index_of(self, scenario_id: str) -> int:
        """Position of ``scenario_id``; KeyError naming the folder if absent."""
        try:
            return self._positions[scenario_id]
        except KeyError:
            where = self.folders[0].parent if self.folders else "?"
            raise KeyError(f"scenario {scenario_id!r} is not among the {len(self)} scenario folders in {where}; "
                           "give the data the predictions were made for") from None


def open_scenes(path: str | os.PathLike):
    """A lazy scene sequence (``len``, ``[i]``, ``scenario_ids``, ``index_of``) for ``path``.

    ``path``: an ``imr prep`` cache (`SceneCache`), one scenario folder, or a folder of them.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: data not found; give a scenario folder, a folder of them, or an `imr prep` cache")
    if not path.is_dir():
        raise PredictError(f"{path}: is a file; give a scenario folder, a folder of them, or an `imr prep` cache")
    if (path / "index.json").is_file():
        return SceneCache(path)
    folders = scenario_folders(path)
    if not folders:
        raise PredictError(
            f"{path}: no scenario folders (<id>/scenario_<id>.parquet) and no cache index.json inside; "
            "point at an AV2 split folder, an `imr synth` output folder, or an `imr prep` cache"
        )
    return ScenarioFolders(folders)


def iteration_path(path: str | os.PathLike, iteration: int) -> Path:
    """``PRED.parquet`` -> ``PRED.iter{iteration}.parquet`` (per-iteration predictions file)."""
    path = Path(path)
    return path.with_name(f"{path.stem}.iter{iteration}{path.suffix or '.parquet'}")


def resolve_device(device: str) -> torch.device:
    """``"cpu"``, ``"cuda"`` (error if absent) or ``"auto"`` (CUDA if available)."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise PredictError(f"device {device!r} asked for but CUDA is not available; use --device cpu or auto")
    if device != "cpu" and not device.startswith("cuda"):
        raise PredictError(f"device {device!r}: use cpu, cuda[:i] or auto")
    return torch.device(device)


# --- prediction ---------------------------------------------------------------------------


def predict(
    model: Model,
    data: str | os.PathLike | Sequence[Scene],
    out: str | os.PathLike | None = None,
    batch_size: int = 8,
    iterations: int | None = None,
    device: str = "cpu",
    progress: bool = True,
    all_iterations: bool = False,
    num_workers: int = 0,
    limit: int | None = None,
    source: str = "",
    mirror: bool = False,
) -> PredictionSet:
    """Predictions of ``model`` for every scene of ``data`` (global frame), written to ``out``.

    ``model(batch, iterations=n) -> Prediction`` (an `IMR` or a `imr.inference.baselines.Baseline`);
    ``iterations`` = decoder iterations to run (early exit; None: the model's default); the
    file holds the last one run (its index is recorded). ``all_iterations``: also write every
    iteration to ``iteration_path(out, i)``. ``limit``: only the first ``limit`` scenes.
    ``mirror``: predict on each scene's mirror image (`imr.data.mirror.mirror_scene`) and reflect
    the trajectories back (`mirror_predictions`), a second view of the same scenes for test-time
    augmentation. Returns the final-iteration `PredictionSet`.
    """
    if batch_size < 1:
        raise PredictError(f"batch_size={batch_size} must be >= 1")
    dev = resolve_device(device)
    scenes = open_scenes(data) if isinstance(data, (str, os.PathLike)) else data
    dataset = SceneDataset(scenes)
    n = len(scenes) if limit is None else min(limit, len(scenes))
    if mirror or limit is not None:  # SceneDataset's index N + i is scene i's mirror image
        dataset = Subset(dataset, range(len(scenes), len(scenes) + n) if mirror else range(n))
    if len(dataset) == 0:
        raise PredictError(f"{data}: no scenes to predict")
    loader = DataLoader(
        dataset, batch_size=batch_size, shuffle=False, collate_fn=collate,
        num_workers=num_workers, pin_memory=dev.type == "cuda",
    )
    if isinstance(model, torch.nn.Module):
        model = model.to(dev).eval()
    if not source and not isinstance(model, torch.nn.Module):
        source = repr(model)  # baselines describe themselves
    if mirror:
        source += " [mirror]"
    parts: list[list[PredictionSet]] = []  # [batches][iterations]
    with torch.inference_mode():
        for batch in tqdm(loader, desc="predict", unit="batch", disable=not progress, dynamic_ncols=True):
            pred = model(batch.to(dev, non_blocking=True), iterations=iterations)
            its = range(pred.num_iterations) if all_iterations else [pred.num_iterations - 1]
            parts.append([from_model_output(batch, pred, iteration=i, source=source) for i in its])
    per_iteration = [concatenate([p[j] for p in parts]) for j in range(len(parts[0]))]
    if mirror:
        per_iteration = [mirror_predictions(p) for p in per_iteration]
    final = per_iteration[-1]
    if len(final) == 0:
        raise PredictError(
            f"{data}: no scene has an agent to predict (valid at the last observed step with a future); "
            "check that the data is the right split"
        )
    if out is not None:
        write_predictions(final, out)
        if all_iterations:
            for pset in per_iteration:
                write_predictions(pset, iteration_path(out, pset.iteration))
    return final


def num_future_of(scenes: Sequence[Scene], default: int) -> tuple[int, float]:
    """``(T_f, dt)`` of the first scene (``T_f = default`` on a split without futures)."""
    if len(scenes) == 0:
        raise PredictError("no scenes")
    first = scenes[0]
    return (first.num_future or default), 1.0 / float(first.freq_hz)

