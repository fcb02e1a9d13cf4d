"""The seed ensemble of one ETH/UCY scene: the test predictions of its seeds' runs merged into
K = 20 modes per pedestrian (`imr.inference.ensemble`, ``mode="single"``: weighted k-means over
each pedestrian's ``20 x seeds`` modes), scored like a run (`imr.experiments.eth_metrics`).

Per pedestrian, not per window: the benchmark scores each pedestrian's best of 20 on its own, and
re-pairing merged modes into joint worlds has no meaning here, so the joint (per-window) scores of
the ensemble are not reported. Members need their prediction files in this workspace (a run
trained here, or a ledger run whose finished folder is here); with a run ledger the result is
recorded under a key of the members' ledger keys (`ensemble_key`), so ``--recorded`` and later
sittings show it without the members' files. Where not every seed's files are here (a run folder
lost between sittings), the largest subset of two or more seeds that is recorded or whose files
are here is merged instead; the result's ``seeds`` say which (`seed_ensemble`).

The mirror test-time augmentation of one run (`mirror_tta`) is the same merge of two views: the
run's test predictions and its predictions on the mirror images of the test windows
(`imr.data.mirror`), recorded under its own key (`mirror_tta_key`). Both together
(`seed_ensemble` with ``views=True``) merge every seed's two views, ``20 x 2 x seeds`` modes per
pedestrian, into 20, recorded under ``ensemble_key(..., views=True)``.

Both merge with the batched k-means (`imr.inference.kmeans`: univ's 24 334 pedestrians in 45 s of
CPU instead of ten minutes, docs/benchmarks.md). Records of the earlier scikit-learn merge keep
their keys (those of `ENSEMBLE_PARAMS` without ``"kmeans"``) and are still read (`LEDGER_KMEANS`),
so a run folder lost between sittings does not lose its recorded ensemble; their ``params`` say
which merge.
"""

from __future__ import annotations

import itertools
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from imr.evaluation.evaluate import METRICS_VERSION
from imr.experiments.eth_metrics import protocol_metrics
from imr.experiments.ledger import provenance, read_record, write_record
from imr.experiments.runner import Workspace
from imr.inference.ensemble import ensemble
from imr.inference.predictions import read_predictions, write_predictions
from imr.pipeline.markers import done, read_marker, stage_key, write_marker

ENSEMBLE_PARAMS = {"mode": "single", "num_clusters": 20, "seed": 0, "n_init": 10, "kmeans": "batched"}
"""`imr.inference.ensemble.ensemble` arguments of every merge computed now (K = 20 modes out)."""
LEDGER_KMEANS = ("batched", "sklearn")
"""The k-means of the ledger records that are read, first found first (module docstring)."""
PER_PEDESTRIAN = ("minADE20", "minADE20_av2", "minFDE20", "minADE1", "minFDE1",
                  "minADE20_ci", "minFDE20_ci", "num_pedestrians", "num_windows", "num_worlds")
"""The scores an ensemble reports (no joint ones: module docstring)."""


def _params(kmeans: str) -> dict[str, Any]:
    """`ENSEMBLE_PARAMS` with ``kmeans``; the scikit-learn merge's keys predate the field."""
    base = {k: v for k, v in ENSEMBLE_PARAMS.items() if k != "kmeans"}
    return base if kmeans == "sklearn" else base | {"kmeans": kmeans}


def ensemble_key(member_keys: Sequence[str], kmeans: str = ENSEMBLE_PARAMS["kmeans"], views: bool = False) -> str:
    """Ledger key of the ensemble of the runs with ledger keys ``member_keys`` (order-free);
    ``views``: of both views of each run (its test predictions and their mirror TTA view)."""
    kind = "eth_seed_ensemble_tta" if views else "eth_seed_ensemble"
    return stage_key(kind, sorted(member_keys), _params(kmeans), METRICS_VERSION)


def _read_any(ws: Workspace, keys: Sequence[str]) -> tuple[str, dict] | None:
    """``(key, record)`` of the first of ``keys`` the ledger holds, or None."""
    for key in keys:
        if (rec := read_record(ws.ledger, key)) is not None:
            return key, rec
    return None


def seed_ensemble(ws: Workspace, scene: str, seeds: Sequence[int], ledger_keys: Sequence[str | None],
                  pred_paths: Sequence[Callable[[], Path | tuple[Path, ...] | None]], test: Sequence,
                  views: bool = False) -> dict[str, Any] | None:
    """``{"seeds", "views", "metrics" {protocol: PER_PEDESTRIAN scores}, "seconds" (of the k-means,
    one thread of the budget), "params", "ledger"?}`` of the ensemble of the ``seeds``' runs of
    ``scene``, or None with fewer than two runs or when no ensemble of two or more of them can be
    read or computed. ``ledger_keys``: the runs' ledger keys (None without a ledger).
    ``pred_paths``: one callable per run giving its test predictions file (with ``views``: the
    tuple of its two views' files, as `mirror_tta` takes them), or None where this workspace has
    none; called only when an ensemble is to be computed (finding a ledger run's files may mean
    predicting with its checkpoint), at most once per run. ``views`` (the number of views is 2,
    else 1) chooses the ledger key (`ensemble_key`) and the merged file's.

    All the seeds when possible; otherwise the largest subset of them that the ledger records or
    whose members' files are here (a recorded one first among subsets of one size, then the
    first in seed order), so that runs trained in different sittings, whose folders did not all
    survive, still give the ensemble of those trained together. ``seeds`` of the result says
    which.
    """
    if len(seeds) < 2:
        return None
    found: dict[int, tuple[Path, ...] | None] = {}

    def files_of(i: int) -> tuple[Path, ...] | None:
        if i not in found:
            got = pred_paths[i]()
            found[i] = None if got is None else tuple(got) if views else (got,)
        return found[i]

    what = "ensemble of seeds" + (" with mirror TTA" if views else "")
    for size in range(len(seeds), 1, -1):
        subsets = list(itertools.combinations(range(len(seeds)), size))
        for sub in subsets:
            if (rec := _recorded(ws, f"{scene}: {what} {[seeds[i] for i in sub]}",
                                 [ledger_keys[i] for i in sub], views)) is not None:
                return rec
        if ws.recorded_only:
            continue
        for sub in subsets:
            if all(files_of(i) is not None for i in sub):
                return _compute(ws, scene, [seeds[i] for i in sub], [ledger_keys[i] for i in sub],
                                [p for i in sub for p in files_of(i)], test, views, what)
    why = ("recorded runs only, and no ensemble of two or more of them is recorded" if ws.recorded_only else
           "fewer than two of them have predictions in this workspace, and no ensemble of them is recorded")
    ws.say(f"eth_ucy {scene}: {what} {list(seeds)} left out ({why})")
    return None


def _recorded(ws: Workspace, label: str, ledger_keys: list[str | None], views: bool) -> dict[str, Any] | None:
    """The ledger's record of the ensemble of these runs, or None."""
    if ws.ledger is None or None in ledger_keys:
        return None
    if (found := _read_any(ws, [ensemble_key(ledger_keys, k, views) for k in LEDGER_KMEANS])) is None:
        return None
    ekey, rec = found
    ws.say(f"eth_ucy {label} from the ledger ({ws.ledger / ekey}.json)")
    return {"views": 1, **rec["run"], "ledger": provenance(rec)}  # records before views: one view


def _compute(ws: Workspace, scene: str, seeds: list[int], ledger_keys: list[str | None],
             paths: list[Path], test: Sequence, views: bool, what: str) -> dict[str, Any]:
    """Merge, score and (with a ledger) record the ensemble of the runs with test predictions
    ``paths`` (``what`` it is, for the log)."""
    about = {"scene": scene, "seeds": seeds, "budget": ws.budget.name, "overrides": list(ws.budget.eth_overrides),
             "members": sorted(k for k in ledger_keys if k is not None), "trained_by": None}
    record = None if None in ledger_keys else ensemble_key(ledger_keys, views=views)
    kind = "eth_seed_ensemble_tta_predict" if views else "eth_seed_ensemble_predict"
    return _merge(ws, f"eth_ucy {scene}: {what} {seeds}", kind, paths, test, {"seeds": seeds, "views": 2 if views else 1}, record, about)


def _merge(ws: Workspace, label: str, kind: str, paths: list[Path], test: Sequence, head: dict,
           record: str | None, about: dict) -> dict[str, Any]:
    """``{**head, "metrics", "seconds", "params", "ledger"?}`` of the prediction files ``paths``
    merged into K = 20 modes per pedestrian (`ENSEMBLE_PARAMS`; the merged file is kept in the
    workspace under a key of ``kind`` and the members' keys), scored, and recorded in the ledger
    under ``record`` if given."""
    keys = [read_marker(p)["key"] for p in paths]
    pkey = stage_key(kind, keys, ENSEMBLE_PARAMS)
    path = ws.root / "predictions" / f"{pkey}.parquet"
    if (marker := done(path, pkey)) is not None and path.is_file():
        pset = read_predictions(path)
    else:
        ws.say(f"{label} (k-means per pedestrian)")
        t0 = time.perf_counter()
        pset = ensemble([read_predictions(p) for p in paths], **ENSEMBLE_PARAMS)
        write_predictions(pset, path)
        marker = write_marker(path, {"key": pkey, "done": True, "num_scenes": len(pset),
                                     "seconds": time.perf_counter() - t0})
    full = ws.metrics(path, lambda: protocol_metrics(pset, test, ws.budget.eth_bootstrap))
    result = {**head, "metrics": {proto: {k: v for k, v in m.items() if k in PER_PEDESTRIAN}
                                  for proto, m in full.items()},
              "seconds": marker.get("seconds"), "params": ENSEMBLE_PARAMS}
    if ws.ledger is not None and record is not None:
        result["ledger"] = provenance(write_record(ws.ledger, record, result, about))
    return result


# --- mirror test-time augmentation ---------------------------------------------------------


def mirror_tta_key(ledger_key: str, kmeans: str = ENSEMBLE_PARAMS["kmeans"]) -> str:
    """Ledger key of the mirror test-time augmentation of the run with ledger key ``ledger_key``."""
    return stage_key("eth_mirror_tta", ledger_key, _params(kmeans), METRICS_VERSION)


def mirror_tta(ws: Workspace, scene: str, seed: int, ledger_key: str | None,
               views: Callable[[], tuple[Path, Path] | None], test: Sequence) -> dict[str, Any] | None:
    """``{"seed", "metrics", "seconds", "params", "ledger"?}`` of one run's test predictions and its
    predictions on the mirror images of the same windows (`imr.inference.predict.predict` with
    ``mirror``), merged into 20 modes per pedestrian like a seed ensemble of two: two views of each
    window from one model. The ledger's record if it holds one; else ``views()`` gives the two
    prediction files (None where this workspace has not the run's folder: then None).
    """
    record = None if ws.ledger is None or ledger_key is None else mirror_tta_key(ledger_key)
    if record is not None and (found := _read_any(ws, [mirror_tta_key(ledger_key, k) for k in LEDGER_KMEANS])):
        ws.say(f"eth_ucy {scene} seed {seed}: mirror TTA from the ledger ({ws.ledger / found[0]}.json)")
        return {**found[1]["run"], "ledger": provenance(found[1])}
    if ws.recorded_only or (paths := views()) is None:
        return None
    about = {"scene": scene, "seed": seed, "budget": ws.budget.name, "overrides": list(ws.budget.eth_overrides),
             "members": [ledger_key], "trained_by": None}
    return _merge(ws, f"eth_ucy {scene} seed {seed}: mirror TTA", "eth_mirror_tta_predict", list(paths), test,
                  {"seed": seed}, record, about)
