"""`merge_caches`: join the part caches of ``imr prep --shard I/N`` runs into one cache.

Guarded like `prep` itself:

- every part is checked before anything is written: a readable index, the same source,
  shard size and inputs as the others, every listed chunk with an intact shard whose status
  agrees with the index, together every chunk exactly once, at least one scene and no
  scenario id from two inputs;
- the output folder must be new, empty, one of the parts, or a cache of the same inputs
  (`imr.data.cache_inputs.check_out_folder`), unless ``overwrite``;
- files are hard-linked (or copied) in atomically; an old ``index.json`` is removed first only
  if an existing file is about to be replaced, so at any moment the folder is either the old
  cache, or (interrupted) a folder without index that the same command finishes;
- only cache files are ever written or deleted (`imr.data.cache_inputs.is_cache_file`).
"""

from __future__ import annotations

import filecmp
import os
import shutil
import time
from pathlib import Path

from imr.data.cache_format import INDEX_NAME, CacheError, read_index, status_path
from imr.data.cache_inputs import check_out_folder, duplicate_scenario_id
from imr.data.cache_chunk import finished_status
from imr.data.cache_prep import CacheLock, PrepSummary, build_index, remove_stale_chunks
from imr.io import write_json

MERGE_KEYS = ("source", "shard_size", "num_inputs", "inputs_sha256", "num_chunks")
"""Index fields every part must share (one split, one --shard-size)."""
MAX_LISTED = 10


def _same_file(src: Path, dst: Path) -> bool:
    """True if ``dst`` already is ``src`` (a link) or has its exact bytes."""
    try:
        return os.path.samefile(src, dst) or filecmp.cmp(src, dst, shallow=False)
    except OSError:
        return False


def _copy_into(src: Path, dst: Path) -> None:
    """Hard-link (or copy) ``src`` to ``dst`` atomically (a temp name, then `os.replace`)."""
    tmp = dst.with_name(f".{dst.name}.merge{os.getpid()}.tmp")
    try:
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)


def _check_parts(parts: list[Path], indexes: list[dict]) -> dict[int, tuple[Path, dict]]:
    """chunk -> (part, status) for every chunk; `CacheError` naming the part at fault."""
    first = indexes[0]
    for p, ix in zip(parts[1:], indexes[1:]):
        for key in MERGE_KEYS:
            if ix.get(key) != first.get(key):
                raise CacheError(f"--merge {p}: has {key}={ix.get(key)!r} but {parts[0]} has {first.get(key)!r}; "
                                 "parts must come from one split with one --shard-size")
    found: dict[int, tuple[Path, dict]] = {}
    for p, ix in zip(parts, indexes):
        for entry in ix["shards"]:
            c = entry["chunk"]
            st = finished_status(p, c, ix["source"], None)
            if st is None or st["scenario_ids"] != entry["scenario_ids"]:
                raise CacheError(f"--merge {p}: lists chunk {c} but its shard or status is missing, damaged or "
                                 "disagrees with its index; rerun `imr prep` for that part")
            if c in found and found[c][1] != st:
                raise CacheError(f"--merge {p}: chunk {c} differs from the same chunk in {found[c][0]}; "
                                 "were the parts made from the same inputs?")
            found.setdefault(c, (p, st))
    missing = [c for c in range(first["num_chunks"]) if c not in found]
    if missing:
        shown = ", ".join(map(str, missing[:MAX_LISTED])) + (" ..." if len(missing) > MAX_LISTED else "")
        raise CacheError(f"--merge: chunks {shown} are in no part; run the missing `imr prep --shard I/N` parts first")
    statuses = [st for _, st in found.values()]
    if not any(st["num_scenes"] for st in statuses):
        raise CacheError(f"--merge {' '.join(map(str, parts))}: the parts hold no scenes, nothing to merge")
    duplicate = duplicate_scenario_id(statuses)
    if duplicate:
        raise CacheError(f"--merge: {duplicate}; a cache needs unique scenario ids")
    return found


def merge_caches(parts: list[Path], out: Path, *, overwrite: bool = False) -> PrepSummary:
    """Join the caches of ``imr prep --shard I/N`` runs into ``out``, equal to one full run.

    ``out`` may be one of the parts (its own files are then never replaced). Raises
    `CacheError` (nothing written) for bad parts or a foreign ``out`` (see module doc).
    """
    t0 = time.perf_counter()
    parts, out = [Path(p) for p in parts], Path(out)
    if not parts:
        raise CacheError("--merge: give at least one part cache")
    for p in parts:
        if not p.is_dir():
            raise CacheError(f"--merge {p}: not a folder")
    indexes = [read_index(p) for p in parts]
    own = next((i for i, p in enumerate(parts) if out.exists() and os.path.samefile(p, out)), None)
    if own is not None:  # take out's own chunks from out itself: they are never replaced
        parts.insert(0, parts.pop(own))
        indexes.insert(0, indexes.pop(own))
    found = _check_parts(parts, indexes)
    first = indexes[0]
    check_out_folder(out, first["source"], first.get("raw"), overwrite)
    meta = {key: first[key] for key in MERGE_KEYS} | {"raw": first.get("raw"), "part": None}
    index = build_index(meta, [st for _, st in found.values()])

    out.mkdir(parents=True, exist_ok=True)
    with CacheLock(out):
        copies = []
        for c, (p, st) in sorted(found.items()):
            names = ([st["shard"]] if st["shard"] is not None else []) + [status_path(p, c).name]
            copies += [(p / n, out / n) for n in names if not _same_file(p / n, out / n)]
        if any(dst.exists() for _, dst in copies):  # the old index would describe replaced files
            (out / INDEX_NAME).unlink(missing_ok=True)
        for src, dst in copies:
            _copy_into(src, dst)
        remove_stale_chunks(out, index["num_chunks"])
        write_json(out / INDEX_NAME, index, fsync=True)
    return PrepSummary(
        num_inputs=index["num_inputs"],
        num_scenes=index["num_scenes"],
        num_failed=len(index["failures"]),
        failures=[(rel, reason) for rel, reason in index["failures"]],
        elapsed=time.perf_counter() - t0,
        num_chunks=index["num_chunks"],
    )
