"""`imr prep`: resumable, parallel and sharded runs give the same cache; bad inputs are skipped."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from imr.cli import main
from imr.data.cache import CacheError, PrepError, SceneCache, merge_caches, prep
from imr.data.cache_format import scene_differences, shard_path
from imr.data.eth_ucy import read_file
from train_helpers import link_raw




def files(cache: Path) -> dict[str, bytes]:
    """Every cache file (not the lock) by name, with its bytes."""
    return {p.name: p.read_bytes() for p in sorted(cache.iterdir()) if p.name != ".lock"}


@pytest.fixture
def raw(tmp_path, av2_dirs) -> Path:
    return link_raw(av2_dirs, tmp_path / "raw")


@pytest.fixture
def reference(tmp_path, raw) -> Path:
    """An uninterrupted single-process run, one input per shard."""
    prep("av2", raw, tmp_path / "ref", shard_size=1, progress=False)
    return tmp_path / "ref"


def test_killed_run_resumes_without_redoing_work(tmp_path, raw, reference):
    out = tmp_path / "out"
    with pytest.raises(PrepError, match="test hook"):
        prep("av2", raw, out, shard_size=1, progress=False, _stop_after=1)
    assert not (out / "index.json").exists()
    first = shard_path(out, 0).stat()
    # a kill in the middle of a write leaves a temp file and maybe a shard without its status
    (out / ".shard-000001.safetensors.999.tmp").write_bytes(b"partial")
    shutil.copyfile(shard_path(reference, 2), shard_path(out, 2))
    summary = prep("av2", raw, out, shard_size=1, progress=False)
    assert (summary.num_skipped_done, summary.num_chunks_reused, summary.num_scenes) == (1, 1, 3)
    again = shard_path(out, 0).stat()
    assert (again.st_ino, again.st_mtime_ns) == (first.st_ino, first.st_mtime_ns)  # not rewritten
    assert files(out) == files(reference)  # byte-for-byte, temp file gone
    summary = prep("av2", raw, out, shard_size=1, progress=False)
    assert summary.num_skipped_done == 3 and files(out) == files(reference)


def test_damaged_or_changed_chunks_are_rebuilt(tmp_path, raw, reference):
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    shard_path(out, 1).write_bytes(shard_path(out, 1).read_bytes()[:-10])  # truncated shard
    summary = prep("av2", raw, out, shard_size=1, progress=False)
    assert summary.num_chunks_reused == 2 and files(out) == files(reference)
    summary = prep("av2", raw, out, shard_size=2, progress=False)  # other chunking: nothing matches
    assert summary.num_chunks_reused == 0
    prep("av2", raw, tmp_path / "fresh", shard_size=2, progress=False)
    assert files(out) == files(tmp_path / "fresh")  # chunk 2 of the old chunking is gone


def test_two_workers_equal_one(tmp_path, raw, reference):
    summary = prep("av2", raw, tmp_path / "w2", workers=2, shard_size=1, progress=False)
    assert summary.num_scenes == 3
    assert files(tmp_path / "w2") == files(reference)


def test_shard_parts_merge_into_the_full_cache(tmp_path, raw, reference):
    parts = [tmp_path / "p0", tmp_path / "p1"]
    s0 = prep("av2", raw, parts[0], shard=(0, 2), shard_size=1, progress=False)
    s1 = prep("av2", raw, parts[1], shard=(1, 2), shard_size=1, progress=False)
    assert (s0.num_inputs, s1.num_inputs) == (2, 1)
    assert len(SceneCache(parts[0])) == 2
    with pytest.raises(CacheError, match="missing|in no part"):
        merge_caches(parts[:1], tmp_path / "bad")
    summary = merge_caches(parts, tmp_path / "merged")
    assert summary.num_scenes == 3
    assert files(tmp_path / "merged") == files(reference)
    assert main(["prep", "--merge", *map(str, parts), "--out", str(parts[0])]) == 0  # merge into a part
    assert files(parts[0]) == files(reference)


def test_bad_inputs_are_reported_skipped_and_strict_fails(tmp_path, raw, av2_dirs, capsys):
    good = av2_dirs[1]
    truncated = raw / "bad" / "truncated"
    truncated.mkdir(parents=True)
    for f in good.iterdir():
        data = f.read_bytes()
        (truncated / f.name).write_bytes(data[: len(data) // 3] if f.suffix == ".parquet" else data)
    no_map = raw / "bad" / "no_map"
    no_map.mkdir()
    parquet = next(good.glob("scenario_*.parquet"))
    (no_map / parquet.name).symlink_to(parquet)

    out = tmp_path / "out"
    summary = prep("av2", raw, out, shard_size=2, progress=False)
    assert (summary.num_inputs, summary.num_scenes, summary.num_failed) == (5, 3, 2)
    assert sorted(p for p, _ in summary.failures) == [str(no_map), str(truncated)]
    assert all(reason for _, reason in summary.failures)
    cache = SceneCache(out)
    assert sorted(cache.scenario_ids) == sorted(d.name for d in av2_dirs)

    assert main(["prep", "--source", "av2", "--raw", str(raw), "--out", str(out), "--shard-size", "2",
                 "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert str(truncated) in captured.err and str(no_map) in captured.err
    assert "3 scenes, 2 failed, 3 reused, 0 changed (re-read), 2 retried" in captured.out  # failed: read again

    with pytest.raises(PrepError) as err:
        prep("av2", raw, out, shard_size=2, progress=False, strict=True)
    assert err.value.summary.num_failed == 2
    assert main(["prep", "--source", "av2", "--raw", str(raw), "--out", str(out), "--shard-size", "2",
                 "--strict", "--no-progress"]) == 1
    assert len(SceneCache(out)) == 3  # nothing cached is lost


def test_eth_ucy_file_becomes_its_windows(tmp_path, shared_data, capsys):
    src = shared_data / "eth_ucy" / "eth" / "test" / "biwi_eth.txt"
    raw = tmp_path / "raw"
    (raw / "eth" / "test").mkdir(parents=True)  # the reader names the city after <scene>/<split>/
    os.symlink(src, raw / "eth" / "test" / src.name)
    assert main(["prep", "--source", "eth_ucy", "--raw", str(raw), "--out", str(tmp_path / "out")]) == 0
    captured = capsys.readouterr()
    assert "prep eth_ucy" in captured.err  # the progress bar, on stderr
    want = read_file(src)
    cache = SceneCache(tmp_path / "out")
    assert len(cache) == len(want) > 1
    assert f"1 inputs -> {len(want)} scenes, 0 failed" in captured.out
    for i in (0, len(want) // 2, len(want) - 1):
        assert scene_differences(want[i], cache[i]) == []


def test_synthetic_world_round_trips(tmp_path):
    """`--source synth` reads the AV2-layout folders of the synthetic world (route sidecars ignored)."""
    from imr.data.av2 import read_scenario
    from imr.data.synth import generate_dataset

    ids = generate_dataset(tmp_path / "raw", 1, seed=0, progress=False)
    summary = prep("synth", tmp_path / "raw", tmp_path / "out", workers=1, progress=False)
    cache = SceneCache(tmp_path / "out")
    assert summary.num_scenes == 1 and cache.scenario_ids == ids
    for i, sid in enumerate(cache.scenario_ids):
        assert scene_differences(read_scenario(tmp_path / "raw" / sid), cache[i]) == []


def test_cli_rejects_bad_arguments(tmp_path, capsys):
    assert main(["prep", "--source", "av2", "--raw", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "no scenario folders" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["prep", "--source", "av2", "--raw", str(tmp_path), "--out", str(tmp_path), "--shard", "2/2"])


HOLD_READER = '''
import os, time
from pathlib import Path
from imr.data.av2 import read_scenario

def read(path):
    """The real reader, but the last input waits while HOLD exists (so the run can be killed there)."""
    if path.name.startswith("0a1e6f0a"):
        while Path(os.environ["HOLD"]).exists():
            time.sleep(0.05)
    return read_scenario(path)
'''


def test_sigkilled_parallel_run_resumes(tmp_path, raw, reference):
    """A real kill (SIGKILL of the whole process group, workers included) loses nothing finished."""
    (tmp_path / "hold_reader.py").write_text(HOLD_READER)
    (tmp_path / "hold").touch()
    out = tmp_path / "out"
    code = (f"from imr.data.cache import prep; prep('av2', {str(raw)!r}, {str(out)!r}, workers=2, "
            "shard_size=1, progress=False, _reader='hold_reader:read')")
    env = {**os.environ, "HOLD": str(tmp_path / "hold"), "PYTHONPATH": str(tmp_path)}
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not ((out / "shard-000000.json").exists() and (out / "shard-000001.json").exists()):
            assert proc.poll() is None and time.monotonic() < deadline, "prep ended or stalled before the kill"
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert not (out / "index.json").exists() and not (out / "shard-000002.json").exists()
    before = [shard_path(out, c).stat().st_mtime_ns for c in (0, 1)]
    summary = prep("av2", raw, out, shard_size=1, progress=False)
    assert summary.num_chunks_reused == 2
    assert [shard_path(out, c).stat().st_mtime_ns for c in (0, 1)] == before
    assert files(out) == files(reference)
