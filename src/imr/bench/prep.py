"""``imr bench prep``: how much a full Scene costs over merely reading the files.

For the same AV2 scenario folders, in one run:
(a) the floor: ``pyarrow.parquet.read_table`` of the parquet + ``orjson.loads`` of the map bytes;
(b) the full `Scene` from `imr.data.av2.read_scenario`; and their ratio b/a (target <= 2.0);
(c) end-to-end ``imr prep`` (`imr.data.cache.prep`) throughput in scenarios/s with 1 worker
    and with ``--workers`` (default: all cores), on ``--copies`` copies of each scenario
    (folders of symlinks in a temporary directory; nothing is copied), caches in a temp dir.
(a) is also timed single-threaded (the reader itself reads single-threaded, and pyarrow's
thread pool suffers most on a loaded machine). (a) and (b) alternate within every repetition
so that both see the same machine load; the figures are medians over ``--repeat``
repetitions of the whole scenario set.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import tempfile
import time
from pathlib import Path

import orjson
import pyarrow.parquet as pq

from imr.data.av2 import find_scenario_files, read_scenario
from imr.data.cache import prep
from imr.paths import shared_data_dir

DEFAULT_REPEAT = 300  # ~6 s for (a) + (b) on the three shared samples
DEFAULT_COPIES = 128  # inputs per scenario for (c)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--raw", type=Path, default=None,
                        help="folder holding AV2 scenario folders, searched recursively (default: shared data av2/)")
    parser.add_argument("--repeat", type=int, default=DEFAULT_REPEAT, help=f"repetitions for (a), (b) (default {DEFAULT_REPEAT})")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="workers for the parallel (c) run (default: all cores)")
    parser.add_argument("--copies", type=int, default=DEFAULT_COPIES, help=f"copies of each scenario fed to imr prep in (c) (default {DEFAULT_COPIES})")


def scenario_dirs(raw: Path) -> list[Path]:
    """Every folder under ``raw`` holding a ``scenario_*.parquet``, sorted."""
    return sorted({p.parent for p in raw.rglob("scenario_*.parquet")})


def read_floor(parquet: Path, json: Path, use_threads: bool = True) -> None:
    """What any reader must pay: the parquet table (all columns) and the parsed JSON."""
    pq.read_table(parquet, use_threads=use_threads)
    orjson.loads(json.read_bytes())


def time_read(dirs: list[Path], repeat: int) -> dict[str, list[float]]:
    """Per repetition, seconds for all ``dirs``: floor (pyarrow's default threaded read),
    floor single-threaded, and full Scenes → ``{"floor", "floor_1t", "full"}``, [repeat] each."""
    files = [find_scenario_files(d) for d in dirs]
    for d, (p, j) in zip(dirs, files):  # warm-up: imports, page cache
        read_floor(p, j)
        read_scenario(d)
    out = {"floor": [], "floor_1t": [], "full": []}
    for _ in range(repeat):
        t0 = time.perf_counter()
        for p, j in files:
            read_floor(p, j)
        t1 = time.perf_counter()
        for p, j in files:
            read_floor(p, j, use_threads=False)
        t2 = time.perf_counter()
        for d in dirs:
            read_scenario(d)
        t3 = time.perf_counter()
        out["floor"].append(t1 - t0)
        out["floor_1t"].append(t2 - t1)
        out["full"].append(t3 - t2)
    return out


def _replicate(dirs: list[Path], copies: int, root: Path) -> Path:
    """``root/raw/<k>_<name>/`` folders of symlinks to the files of ``dirs``, ``copies`` times."""
    raw = root / "raw"
    for k in range(copies):
        for d in dirs:
            dst = raw / f"{k:04d}_{d.name}"
            dst.mkdir(parents=True)
            for f in find_scenario_files(d):
                (dst / f.name).symlink_to(f.resolve())
    return raw


def time_prep(dirs: list[Path], copies: int, workers: int) -> list[tuple[int, float, int]]:
    """End-to-end ``imr prep`` → [(workers, scenarios/s, inputs)] for 1 and ``workers``."""
    out = []
    with tempfile.TemporaryDirectory(prefix="imr_bench_prep_") as tmp:
        raw = _replicate(dirs, copies, Path(tmp))
        n = copies * len(dirs)
        shard_size = max(1, math.ceil(n / (4 * max(workers, 1))))  # same chunks for both runs
        for w in sorted({1, workers}):
            t0 = time.perf_counter()
            summary = prep("av2", raw, Path(tmp) / f"cache_w{w}", workers=w, shard_size=shard_size, progress=False)
            dt = time.perf_counter() - t0
            if summary.num_failed:
                raise ValueError(f"imr prep failed on {summary.num_failed} inputs: {summary.failures[:1]}")
            out.append((w, summary.num_scenes / dt, n))
    return out


def run(args: argparse.Namespace) -> int:
    raw = Path(args.raw) if args.raw is not None else shared_data_dir() / "av2"
    dirs = scenario_dirs(raw)
    if not dirs:
        raise ValueError(f"no scenario folders (scenario_*.parquet) under {raw}")
    if args.repeat < 1 or args.copies < 1 or args.workers < 1:
        raise ValueError("--repeat, --copies and --workers must be >= 1")
    n = len(dirs)
    print(f"imr bench prep: {n} AV2 scenarios under {raw}, {args.repeat} repetitions, medians")
    t = time_read(dirs, args.repeat)
    ms = {k: statistics.median(v) / n * 1e3 for k, v in t.items()}
    print(f"(a) read parquet + JSON (floor):   {ms['floor']:7.3f} ms/scenario  (pq.read_table default threads)")
    print(f"    same, single-threaded:         {ms['floor_1t']:7.3f} ms/scenario  (pq.read_table(use_threads=False))")
    print(f"(b) full Scene (read_scenario):    {ms['full']:7.3f} ms/scenario")
    for k, label in (("floor", "ratio b/a"), ("floor_1t", "ratio b/a, single-threaded floor")):
        per_rep = statistics.median(f / r for f, r in zip(t["full"], t[k]))
        print(f"    {label}: {ms['full'] / ms[k]:.2f} (median of per-repetition ratios {per_rep:.2f}; target <= 2.0)")
    res = time_prep(dirs, args.copies, args.workers)
    for w, rate, total in res:
        print(f"(c) imr prep end to end, {w} worker{'s' if w > 1 else ''}: {rate:7.1f} scenarios/s "
              f"({total} inputs, incl. worker start-up and cache writes)")
    return 0
