"""`prep`: raw split -> scene cache, in worker processes, resumable, one shard per chunk.

The order of the cache is the order of the sorted input paths (relative to ``raw``), never
the order in which workers finish: input ``i`` belongs to chunk ``i // shard_size`` and each
chunk becomes one shard. A chunk is finished when its status JSON exists, names the same
source and inputs, and its shard file has the recorded size and scenario ids; a rerun
keeps finished chunks untouched (not even rewritten) and builds only the others, so a
killed run continues where it stopped and ends with the same cache as an uninterrupted one.
``shard=(I, N)`` builds only chunks ``c`` with ``c % N == I``; `merge_caches` joins parts.
One chunk (building it, checking a finished one): `imr.data.cache_chunk`.
"""

from __future__ import annotations

import hashlib
import multiprocessing
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

try:
    import fcntl
except ImportError:  # not POSIX (Windows): CacheLock does not lock
    fcntl = None

from tqdm import tqdm

from imr.data.cache_format import FORMAT_NAME, FORMAT_VERSION, INDEX_NAME
from imr.data.cache_chunk import build_chunk, finished_status, stale_inputs
from imr.data.cache_inputs import CHUNK_FILE_RE, TMP_FILE_RE, check_out_folder, duplicate_scenario_id
from imr.io import TMP_SUFFIX, write_json

# source -> "module:function" reading one input into a Scene or a list of Scenes.
READERS: dict[str, str] = {
    "av2": "imr.data.av2:read_scenario",
    "synth": "imr.data.av2:read_scenario",  # the synthetic world writes the exact AV2 layout
    "eth_ucy": "imr.data.eth_ucy:read_file",
}
DEFAULT_SHARD_SIZE = 256


class PrepError(RuntimeError):
    """``imr prep`` cannot start or (with ``strict``) some inputs failed; see ``summary``."""

    def __init__(self, message: str, summary: "PrepSummary | None" = None) -> None:
        super().__init__(message)
        self.summary = summary


@dataclass
class PrepSummary:
    """What one `prep` (or `merge_caches`) call produced; counts cover its part of the inputs."""

    num_inputs: int
    num_scenes: int
    num_failed: int
    failures: list[tuple[str, str]] = field(default_factory=list)  # (input path, reason)
    num_skipped_done: int = 0  # inputs whose chunk was already finished and reused
    elapsed: float = 0.0  # seconds
    num_chunks: int = 0
    num_chunks_reused: int = 0
    num_reread: int = 0  # changed inputs read again (the others of their chunk are copied, not read)
    num_changed: int = 0  # inputs whose contents differ from the cache's record (= num_reread)
    num_retried: int = 0  # inputs that had failed before and were read again

    def line(self) -> str:
        return (
            f"{self.num_inputs} inputs -> {self.num_scenes} scenes, {self.num_failed} failed, "
            f"{self.num_skipped_done} reused, {self.num_changed} changed (re-read), "
            f"{self.num_retried} retried ({self.num_chunks_reused}/{self.num_chunks} shards reused) "
            f"in {self.elapsed:.1f} s"
        )


# --- inputs and chunks ---------------------------------------------------------------------


def list_inputs(source: str, raw: Path) -> list[str]:
    """Sorted input paths relative to ``raw`` (posix): scenario folders for av2/synth, *.txt for eth_ucy."""
    if source not in READERS:
        raise PrepError(f"unknown source {source!r}; use one of {sorted(READERS)}")
    if not raw.is_dir():
        raise PrepError(f"--raw {raw}: not a folder")
    found = set()
    for folder, subdirs, files in os.walk(raw, followlinks=True):  # symlinked folders count
        if os.path.islink(folder):  # but a link to one of its own ancestors is a cycle: skip it
            real, up = os.path.realpath(folder), os.path.realpath(os.path.dirname(folder))
            if up == real or up.startswith(real + os.sep):
                subdirs.clear()
                continue
        rel = Path(folder).relative_to(raw)
        if source == "eth_ucy":
            found.update((rel / f).as_posix() for f in files if f.endswith(".txt"))
        elif any(f.startswith("scenario_") and f.endswith(".parquet") for f in files):
            found.add(rel.as_posix())
    if not found:
        what = "*.txt files" if source == "eth_ucy" else "scenario folders (scenario_*.parquet)"
        raise PrepError(f"--raw {raw}: no {what} found for source {source!r}")
    return sorted(found)


def chunk_inputs(inputs: list[str], shard_size: int) -> list[list[str]]:
    return [inputs[i : i + shard_size] for i in range(0, len(inputs), shard_size)]


# --- index ---------------------------------------------------------------------------------


def inputs_digest(inputs: list[str]) -> str:
    return hashlib.sha256("\n".join(inputs).encode()).hexdigest()


def build_index(meta: dict, statuses: list[dict]) -> dict:
    """The cache index from run-level ``meta`` and the chunk statuses (any order)."""
    statuses = sorted(statuses, key=lambda s: s["chunk"])
    shards = [
        {
            "chunk": s["chunk"],
            "file": s["shard"],
            "num_inputs": len(s["inputs"]),
            "num_scenes": s["num_scenes"],
            "scenario_ids": s["scenario_ids"],
        }
        for s in statuses
    ]
    return {
        **meta,
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "num_scenes": sum(s["num_scenes"] for s in statuses),
        "failures": [f for s in statuses for f in s["failures"]],
        "shards": shards,
    }


class CacheLock:
    """An exclusive lock on ``out/.lock`` so two runs never write one cache at once."""

    def __init__(self, out: Path) -> None:
        self.path = out / ".lock"

    def __enter__(self) -> "CacheLock":
        self._f = open(self.path, "a+b")
        try:
            if fcntl is not None:  # not POSIX: no lock
                fcntl.flock(self._f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            self._f.close()
            raise PrepError(f"{self.path.parent}: another `imr prep` is writing this cache ({e})") from e
        for tmp in self.path.parent.glob(f".*{TMP_SUFFIX}"):  # leftovers of a killed run (ours only)
            if TMP_FILE_RE.fullmatch(tmp.name):
                tmp.unlink(missing_ok=True)
        return self

    def __exit__(self, *exc) -> None:
        self._f.close()


def remove_stale_chunks(out: Path, num_chunks: int) -> None:
    """Delete shard and status files of chunks ``>= num_chunks`` (left by a run on more inputs)."""
    for path in out.glob("shard-*.*"):
        if CHUNK_FILE_RE.fullmatch(path.name) and int(path.name[6:12]) >= num_chunks:
            path.unlink(missing_ok=True)


def _run_jobs(jobs: list[dict], workers: int) -> Iterator[dict]:
    """Statuses of ``jobs`` as they finish; in-process for one worker, else a spawn pool."""
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            yield build_chunk(job)
        return
    pool = ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn"))
    try:
        pending = {pool.submit(build_chunk, job) for job in jobs}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                try:
                    status = fut.result()
                except BrokenProcessPool as e:
                    raise PrepError(f"a worker process died ({e}); finished shards are kept, "
                                    "rerun the same command to resume") from e
                yield status
    finally:  # on error or interrupt: drop queued chunks, let running ones finish their atomic writes
        pool.shutdown(wait=True, cancel_futures=True)


def prep(
    source: str,
    raw: Path,
    out: Path,
    workers: int = 1,
    strict: bool = False,
    shard: tuple[int, int] | None = None,
    shard_size: int = DEFAULT_SHARD_SIZE,
    progress: bool = True,
    *,
    overwrite: bool = False,
    verify: bool = False,
    _reader: str | None = None,
    _stop_after: int | None = None,
) -> PrepSummary:
    """Turn the raw split ``raw`` of ``source`` (av2 | synth | eth_ucy) into a cache at ``out``.

    ``workers`` processes build chunks of ``shard_size`` inputs; ``shard=(I, N)`` builds
    only this machine's part. A finished chunk is reused if its inputs are unchanged
    (`imr.data.cache_inputs`) and none of them failed; otherwise it is rebuilt, reading only
    the changed and failed inputs again (`imr.data.cache_chunk`). Failing
    inputs are skipped and listed in the summary; with ``strict`` a `PrepError` is raised
    after the cache is written. A `PrepError` without summary (nothing written to the index)
    when every input fails or two inputs hold one scenario id. ``out`` must be new, empty or
    a cache of the same source and raw folder, unless ``overwrite``. ``verify``: hash every
    input of a finished chunk, not only those whose size, mtime or ctime changed. ``_reader``
    ("module:function") and ``_stop_after`` (raise after that many chunks, simulating a
    kill) are for tests.
    """
    t0 = time.perf_counter()
    raw, out = Path(raw), Path(out)
    if shard_size < 1 or workers < 1:
        raise PrepError(f"--shard-size ({shard_size}) and --workers ({workers}) must be >= 1")
    if shard is not None and not (shard[1] >= 1 and 0 <= shard[0] < shard[1]):
        raise PrepError(f"--shard {shard[0]}/{shard[1]}: need 0 <= I < N")
    inputs = list_inputs(source, raw)
    raw_id = os.path.abspath(raw)
    check_out_folder(out, source, raw_id, overwrite)
    chunks = chunk_inputs(inputs, shard_size)
    mine = [c for c in range(len(chunks)) if shard is None or c % shard[1] == shard[0]]
    out.mkdir(parents=True, exist_ok=True)
    with CacheLock(out):
        statuses, old, changed, retried, reused = {}, {}, 0, 0, 0
        for c in mine:
            st = finished_status(out, c, source, chunks[c])
            if st is None:
                continue
            stale, failed_before = stale_inputs(st, raw, verify)
            changed, retried = changed + len(stale), retried + len(failed_before)
            reused += len(chunks[c]) - len(stale) - len(failed_before)
            if stale or failed_before:  # rebuilt, reading only these inputs again
                old[c] = (st, [rel for rel in chunks[c] if rel not in stale and rel not in failed_before])
            else:
                statuses[c] = st
        if len(statuses) < len(mine):  # the old index would no longer describe the shards
            (out / INDEX_NAME).unlink(missing_ok=True)
        remove_stale_chunks(out, len(chunks))
        jobs = [
            {"reader": _reader or READERS[source], "source": source, "raw": str(raw), "raw_id": raw_id,
             "out": str(out), "chunk": c, "inputs": chunks[c], "old": old.get(c, (None, []))[0],
             "keep": old.get(c, (None, []))[1]}
            for c in mine if c not in statuses
        ]
        bar = tqdm(total=sum(len(chunks[c]) for c in mine), initial=reused, unit="input", desc=f"prep {source}",
                   file=sys.stderr, disable=not progress, dynamic_ncols=True)
        failed = sum(len(st["failures"]) for st in statuses.values())
        try:
            for n_done, st in enumerate(_run_jobs(jobs, workers), start=1):
                statuses[st["chunk"]] = st
                bar.update(len(st["inputs"]) - len(old.get(st["chunk"], (None, []))[1]))
                failed += len(st["failures"])
                bar.set_postfix(failed=failed, refresh=False)
                if _stop_after is not None and n_done >= _stop_after:
                    raise PrepError(f"stopped after {n_done} chunks (test hook)")
        finally:
            bar.close()
        meta = {"source": source, "raw": raw_id, "shard_size": shard_size, "num_inputs": len(inputs),
                "inputs_sha256": inputs_digest(inputs), "num_chunks": len(chunks),
                "part": list(shard) if shard is not None else None}
        index = build_index(meta, list(statuses.values()))
        _check_result(index, raw, sum(len(chunks[c]) for c in mine), list(statuses.values()))
        write_json(out / INDEX_NAME, index, fsync=True)
    summary = PrepSummary(
        num_inputs=sum(len(chunks[c]) for c in mine),
        num_scenes=index["num_scenes"],
        num_failed=len(index["failures"]),
        failures=[(str(raw / rel), reason) for rel, reason in index["failures"]],
        num_skipped_done=reused,
        elapsed=time.perf_counter() - t0,
        num_chunks=len(mine),
        num_chunks_reused=len(mine) - len(jobs),
        num_reread=changed,
        num_changed=changed,
        num_retried=retried,
    )
    if strict and summary.num_failed:
        raise PrepError(f"{summary.num_failed} inputs failed (--strict); the others are cached in {out}", summary)
    return summary


def _check_result(index: dict, raw: Path, num_inputs: int, statuses: list[dict]) -> None:
    """Raise `PrepError` (no index is written) if the cache would be empty or ids repeat."""
    if num_inputs and index["num_scenes"] == 0:
        first = index["failures"][0] if index["failures"] else ("?", "no scenes")
        raise PrepError(f"--raw {raw}: every one of the {num_inputs} inputs failed, nothing to cache (first: "
                        f"{raw / first[0]}: {first[1]}); fix or re-download them and rerun (failed inputs are retried)")
    duplicate = duplicate_scenario_id(statuses)
    if duplicate:
        raise PrepError(f"--raw {raw}: {duplicate}; a cache needs unique scenario ids: remove one copy and rerun")
