"""One chunk of `imr prep`: build its shard, tell whether a finished one is still valid.

A chunk is finished when its status JSON exists, names the same source and inputs, and its
shard file has the recorded size and scenario ids (`finished_status`). It is reused as is when
none of its inputs changed or failed (`stale_inputs`). Otherwise it is rebuilt, but only the
changed and the failed inputs are read again: the scenes of the others are copied from the old
shard (``job["keep"]``), which decodes them exactly, so the new shard has the bytes a fresh
run would write.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any, Callable

from imr.data.cache_format import (
    FORMAT_NAME,
    FORMAT_VERSION,
    CacheError,
    ShardReader,
    ShardWriter,
    read_json,
    shard_path,
    status_path,
)
from imr.data.cache_inputs import PREP_VERSION, READABLE_PREP_VERSIONS, fingerprint, unchanged
from imr.data.scene import Scene, SceneError
from imr.io import write_json


def _load_reader(spec: str) -> Callable[[Path], Any]:
    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name)


def _kept_scenes(out: Path, old: dict | None, keep: list[str]) -> dict[str, tuple[list[Scene], list]]:
    """input -> (its scenes read back from the old shard, its recorded fingerprint)."""
    if not keep or old is None:
        return {}
    reader = ShardReader(out / old["shard"]) if old["shard"] is not None else None
    found, position = {}, 0
    for rel, ids, fp in zip(old["inputs"], old["input_ids"], old["fingerprints"]):
        if rel in keep:
            found[rel] = ([reader.scene(position + j) for j in range(len(ids))], fp)
        position += len(ids)
    return found


def build_chunk(job: dict) -> dict:
    """Read one chunk's inputs, write its shard and then its status; return the status.

    Runs in a worker process. A failing input is recorded with its reason and skipped. Inputs
    in ``job["keep"]`` are not read: their scenes come from the chunk's old status
    ``job["old"]`` and its shard.
    """
    reader = _load_reader(job["reader"])
    raw, out, chunk = Path(job["raw"]), Path(job["out"]), job["chunk"]
    kept = _kept_scenes(out, job.get("old"), job.get("keep") or [])
    writer, failures, ids = ShardWriter(chunk), [], []
    fingerprints, input_ids = [], []
    for rel in job["inputs"]:
        path = raw / rel
        input_ids.append([])
        if rel in kept:
            scenes, fp = kept[rel]
            fingerprints.append(fp)
            writer.add_all(scenes)
            ids.extend(s.scenario_id for s in scenes)
            input_ids[-1] = [s.scenario_id for s in scenes]
            continue
        fingerprints.append(fingerprint(path))  # before reading: a later change is seen next run
        try:
            got = reader(path)
            scenes = [got] if isinstance(got, Scene) else list(got)
            for s in scenes:
                if not isinstance(s, Scene):
                    raise SceneError(f"{path}: reader returned {type(s).__name__}, not a Scene")
            writer.add_all(scenes)
        except (SceneError, CacheError) as e:
            failures.append([rel, str(e)])
        except Exception as e:  # an unexpected reader bug: keep going, name the input
            failures.append([rel, f"{type(e).__name__}: {e}"])
        else:
            ids.extend(s.scenario_id for s in scenes)
            input_ids[-1] = [s.scenario_id for s in scenes]
    status = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "prep_version": PREP_VERSION,
        "source": job["source"],
        "raw": job["raw_id"],
        "fingerprints": fingerprints,
        "input_ids": input_ids,
        "chunk": chunk,
        "inputs": job["inputs"],
        "num_scenes": len(ids),
        "scenario_ids": ids,
        "failures": failures,
        "shard": None,
        "shard_bytes": 0,
    }
    if ids:
        size = writer.write(shard_path(out, chunk))
        status["shard"], status["shard_bytes"] = shard_path(out, chunk).name, size
    write_json(status_path(out, chunk), status, fsync=True)  # the commit marker, after the shard
    return status


def stale_inputs(st: dict, raw: Path, verify: bool = False) -> tuple[list[str], list[str]]:
    """(changed, failed) inputs of a finished chunk status: it is reused only if both are empty.

    ``verify``: hash every input instead of trusting an unchanged stat (`unchanged`)."""
    if st.get("prep_version") not in READABLE_PREP_VERSIONS:
        return list(st["inputs"]), []  # written by older code: no record of what it was made from
    failed = [rel for rel, _ in st["failures"]]
    changed = [rel for rel, fp in zip(st["inputs"], st["fingerprints"])
               if rel not in failed and not unchanged(raw / rel, fp, verify=verify)]
    return changed, failed


def finished_status(out: Path, chunk: int, source: str | None, inputs: list[str] | None) -> dict | None:
    """The status of a finished, valid chunk in ``out``, or None if it must be (re)built.

    Checks the shard only; whether its inputs changed since is `stale_inputs`."""
    try:
        st = read_json(status_path(out, chunk))
    except (FileNotFoundError, CacheError):
        return None
    ok = (
        isinstance(st, dict)
        and st.get("format") == FORMAT_NAME
        and st.get("version") == FORMAT_VERSION
        and st.get("chunk") == chunk
        and (source is None or st.get("source") == source)
        and (inputs is None or st.get("inputs") == inputs)
    )
    if not ok:
        return None
    if st["shard"] is None:
        return st if st["num_scenes"] == 0 else None
    path = out / st["shard"]
    try:
        if path.stat().st_size != st["shard_bytes"] or ShardReader(path).scenario_ids != st["scenario_ids"]:
            return None
    except (OSError, CacheError):
        return None
    return st
