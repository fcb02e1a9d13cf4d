"""What a cache was made from, and whose a cache folder is: the checks behind `imr prep` reuse.

- `fingerprint` records, per input (a scenario folder or one file), every file's name, size,
  mtime, ctime and SHA-256. `unchanged` compares an input with its record: equal sizes, mtimes
  and ctimes are trusted; if any differs the contents are hashed, so a file that was only
  touched (or copied, moved, chmod-ed) is still reused and any edit, replacement or truncation
  is re-read. The ctime is what catches an edit that keeps size and mtime (``touch -r``,
  ``os.utime``, an editor or tool that restores the mtime): no user call can set it back.
  ``verify=True`` (``imr prep --verify``) hashes every input, for filesystems whose ctime
  cannot be trusted (some network or FUSE mounts).
- `check_out_folder` refuses an output folder that holds anything but a cache of the same
  source and raw folder (its own, to resume or update), unless ``overwrite``; even then only
  cache files are ever replaced or deleted (`is_cache_file`).
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

from imr.data.cache_format import FORMAT_NAME, INDEX_NAME, CacheError, read_json
from imr.io import TMP_SUFFIX

PREP_VERSION = 3
"""What a chunk status records about its inputs (2: fingerprints and per-input scenario ids;
3: fingerprints with the ctime)."""
READABLE_PREP_VERSIONS = (2, 3)
"""Status versions whose record `unchanged` can compare (2: by hash only, it has no ctime)."""
HASH_BLOCK_BYTES = 1 << 20
LOCK_NAME = ".lock"
CHUNK_FILE_RE = re.compile(r"shard-\d{6}\.(json|safetensors)")
# `imr.io.atomic_output` temp names: ".<file>.<mkstemp random>.tmp"
TMP_FILE_RE = re.compile(r"\.(index\.json|shard-\d{6}\.(json|safetensors))\.[A-Za-z0-9_]+" + re.escape(TMP_SUFFIX))
MAX_LISTED_FILES = 5
COMPANION_FILES = frozenset({".demo-done.json"})
"""Files other imr tools keep in a cache folder (`imr.pipeline.markers.MARKER`): allowed, never touched."""


def is_cache_file(name: str) -> bool:
    """True for the names `imr prep` writes: index, chunk shards and statuses, lock, temp files."""
    return name in (INDEX_NAME, LOCK_NAME) or bool(CHUNK_FILE_RE.fullmatch(name) or TMP_FILE_RE.fullmatch(name))


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(HASH_BLOCK_BYTES):
            h.update(block)
    return h.hexdigest()


def _files(path: Path) -> list[Path]:
    if path.is_dir():
        return sorted(p for p in path.iterdir() if p.is_file())
    return [path] if path.is_file() else []


def _stats(path: Path) -> list[list]:
    out = []
    for f in _files(path):
        st = f.stat()
        out.append([f.name, st.st_size, st.st_mtime_ns, st.st_ctime_ns])
    return out


def fingerprint(path: Path) -> list[list]:
    """``[[name, size, mtime_ns, ctime_ns, sha256], ...]`` of the input at ``path`` ([] if it is gone)."""
    try:
        return [[*stat, _sha256(path / stat[0] if path.is_dir() else path)] for stat in _stats(path)]
    except OSError:
        return []


def unchanged(path: Path, recorded: list[list] | None, verify: bool = False) -> bool:
    """True if the input at ``path`` still has the contents of ``recorded`` (see module doc).

    A record of `PREP_VERSION` 2 (no ctime) is always compared by hash."""
    if not recorded:
        return False
    try:
        if not verify and all(len(r) == 5 for r in recorded) and _stats(path) == [r[:4] for r in recorded]:
            return True
        now = fingerprint(path)
    except OSError:
        return False
    return [[f[0], f[-1]] for f in now] == [[r[0], r[-1]] for r in recorded]


def _cache_identity(out: Path, name: str) -> tuple[str | None, str | None] | None:
    """(source, raw) recorded in one cache file of ``out``; None if it is not readable as one."""
    try:
        data = read_json(out / name)
    except (OSError, CacheError):
        return None
    if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
        return None
    return data.get("source"), data.get("raw")


def check_out_folder(out: Path, source: str, raw: str, overwrite: bool) -> None:
    """Raise `CacheError` unless ``out`` is absent, empty, or a cache of ``source`` from ``raw``."""
    if not out.exists():
        return
    if not out.is_dir():
        raise CacheError(f"--out {out}: not a folder")
    names = sorted(os.listdir(out))
    foreign = [n for n in names if not is_cache_file(n) and n not in COMPANION_FILES]
    if foreign and not overwrite:
        shown = ", ".join(foreign[:MAX_LISTED_FILES]) + (" ..." if len(foreign) > MAX_LISTED_FILES else "")
        raise CacheError(f"--out {out}: holds files that are not an imr cache ({shown}); give an empty or new "
                         "--out, or --overwrite to write the cache beside them (they are never deleted)")
    if overwrite:
        return
    statuses = [n for n in names if CHUNK_FILE_RE.fullmatch(n) and n.endswith(".json")]
    for name in [n for n in names if n == INDEX_NAME] + statuses[:1]:  # one run writes them all alike
        found = _cache_identity(out, name)
        if found is None:
            continue
        other_source, other_raw = found
        if other_source != source or (other_raw is not None and other_raw != raw):
            raise CacheError(f"--out {out}: holds the cache of other inputs (--source {other_source} --raw "
                             f"{other_raw or '?'}); give another --out, or --overwrite to replace that cache")


def duplicate_scenario_id(statuses: list[dict]) -> str:
    """A message naming a scenario id that two inputs both hold, or "" if the ids are unique."""
    seen: dict[str, str] = {}
    for st in sorted(statuses, key=lambda s: s["chunk"]):
        for rel, ids in zip(st["inputs"], st.get("input_ids") or [[] for _ in st["inputs"]]):
            for sid in ids:
                if sid in seen and seen[sid] != rel:
                    return f"scenario id {sid} comes from two inputs, {seen[sid]} and {rel}"
                seen.setdefault(sid, rel)
    return ""
