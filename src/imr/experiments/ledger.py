"""The run ledger: what each finished ETH/UCY run measured, kept where a sitting's run folders are not.

A run folder (checkpoints, predictions) lives under ``--out`` and need not outlive the machine
it ran on; its record here is a few kB of JSON: the run's test metrics on both protocols, its val
learning curve, steps and clocks, and where it came from (commit, date, machine). ``imr
experiment eth_ucy|eth_ablation --ledger DIR`` takes a run's record instead of training it when
one with the same key is in DIR, and writes a record for every run it finishes, so one table can
gather runs of several sittings (its provenance table says which run came from where).

`ledger_key` is the training key of the run's settings with their paths left out (cache folders,
run root, name), the content keys of its train, val and test caches, the checkpoint scored and
`METRICS_VERSION`: the same run under another ``--out`` or on another machine has the same key,
and a record scored before the metrics changed is not used.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
from pathlib import Path

from imr.evaluation.evaluate import METRICS_VERSION
from imr.io import write_json
from imr.pipeline.machine import code_version, machine_info
from imr.pipeline.markers import stage_key
from imr.pipeline.stages import train_key

LEDGER_FIELDS = ("trained_by", "commit", "dirty", "recorded")
"""What a table shows of a run's record: the code that finished its training (`train_stage`'s
marker; None for a run trained before markers kept it), the code that recorded it, and when."""


def ledger_key(run_cfg, markers: dict[str, dict], checkpoint: str) -> str:
    """The location-independent key of one run (``markers``: the train, val and test caches')."""
    data = dataclasses.replace(run_cfg.data, train_cache="", val_cache="")
    settings = dataclasses.replace(run_cfg, data=data, run_root="", name="")
    return stage_key("ledger", train_key(settings, markers["train"], markers["val"]), markers["test"]["key"],
                     checkpoint, METRICS_VERSION)


def provenance(rec: dict) -> dict:
    """The `LEDGER_FIELDS` of a record, as tables show them beside the run."""
    return {k: rec["about"].get(k) for k in LEDGER_FIELDS}


def read_record(ledger: Path, key: str) -> dict | None:
    """The record of ``key`` in ``ledger``, or None; a record that is not valid JSON or lacks a
    field is an error naming the file (it is never silently retrained over)."""
    path = ledger / f"{key}.json"
    if not path.is_file():
        return None
    try:
        rec = json.loads(path.read_text())
        if rec["key"] != key or "run" not in rec or "about" not in rec:
            raise KeyError("key/run/about")
    except (json.JSONDecodeError, KeyError) as e:
        raise ValueError(f"{path}: not a run ledger record ({e}); move it away to train the run again") from None
    return rec


def write_record(ledger: Path, key: str, run: dict, about: dict) -> dict:
    """Write (atomically) and return the record of ``run``, with ``about`` (scene, seed,
    overrides, budget, trained_by) and the code version, date and machine of this process."""
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    rec = {"key": key, "run": run, "about": {**about, **code_version(), "recorded": now, "machine": machine_info()}}
    ledger.mkdir(parents=True, exist_ok=True)
    write_json(ledger / f"{key}.json", rec)
    return rec
