"""`imr prep` trusts contents, not paths: changed inputs are re-read, failed ones retried, and
an output folder that is not its own cache is refused (and never loses a file)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from imr.cli import main
from imr.data.av2 import read_scenario
from imr.data.cache import CacheError, PrepError, SceneCache, prep

READ: list[str] = []  # inputs the counting reader was asked for (one worker: this process)
COUNTING_READER = f"{__name__}:counting_reader"


def counting_reader(path: Path):
    READ.append(path.name)
    return read_scenario(path)


@pytest.fixture
def raw(tmp_path, av2_dirs) -> Path:
    """Real copies (not links) of the shared AV2 scenario folders, so the test can edit them."""
    for d in av2_dirs:
        shutil.copytree(d, tmp_path / "raw" / d.parent.name / d.name)
    return tmp_path / "raw"


def snapshot(folder: Path) -> dict[str, tuple[bytes, int]]:
    """Every file under ``folder`` (recursively) with its bytes and mtime."""
    return {str(p.relative_to(folder)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _parquet(raw: Path) -> Path:
    return sorted(raw.glob("train/*/scenario_*.parquet"))[0]


def test_replaced_corrupt_input_is_retried_not_replayed(tmp_path, raw):
    target = _parquet(raw)
    good = target.read_bytes()
    target.write_bytes(good[: len(good) // 3])
    first = prep("av2", raw, tmp_path / "out", shard_size=1, progress=False)
    assert first.num_failed == 1 and first.num_scenes == 2
    target.write_bytes(good)  # the advice "re-download it" must work
    second = prep("av2", raw, tmp_path / "out", shard_size=1, progress=False)
    assert (second.num_failed, second.num_retried, second.num_skipped_done, second.num_scenes) == (0, 1, 2, 3)


def _cache_files(cache: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(cache.iterdir()) if p.name != ".lock"}


def test_only_the_failed_or_changed_input_of_a_chunk_is_read_again(tmp_path, raw):
    target = _parquet(raw)
    good = target.read_bytes()
    target.write_bytes(good[: len(good) // 3])
    out = tmp_path / "out"
    assert prep("av2", raw, out, shard_size=3, progress=False).num_failed == 1  # one chunk of three
    target.write_bytes(good)
    READ.clear()
    summary = prep("av2", raw, out, shard_size=3, progress=False, _reader=COUNTING_READER)
    assert READ == [target.parent.name], "only the failed input is read again"
    assert (summary.num_retried, summary.num_skipped_done, summary.num_failed, summary.num_scenes) == (1, 2, 0, 3)
    prep("av2", raw, tmp_path / "fresh", shard_size=3, progress=False)
    assert _cache_files(out) == _cache_files(tmp_path / "fresh")  # the copied scenes are exact
    target.write_bytes(good[:-1] + bytes([good[-1] ^ 1]))  # changed (and now unreadable)
    READ.clear()
    summary = prep("av2", raw, out, shard_size=3, progress=False, _reader=COUNTING_READER)
    assert READ == [target.parent.name], "only the changed input is read again"
    assert (summary.num_changed, summary.num_skipped_done, summary.num_failed) == (1, 2, 1)


def test_changed_input_is_reread_and_touched_one_reused(tmp_path, raw):
    out = tmp_path / "out"
    prep("av2", raw, out, shard_size=1, progress=False)
    target = _parquet(raw)
    os.utime(target, ns=(target.stat().st_atime_ns, target.stat().st_mtime_ns + 10**9))  # touched only
    summary = prep("av2", raw, out, shard_size=1, progress=False)
    assert (summary.num_skipped_done, summary.num_changed) == (3, 0)
    data = target.read_bytes()
    target.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))  # same size, new contents (now unreadable)
    summary = prep("av2", raw, out, shard_size=1, progress=False)
    assert (summary.num_skipped_done, summary.num_changed, summary.num_failed) == (2, 1, 1)
    assert "1 changed" in summary.line() and "2 reused" in summary.line()



def test_folder_of_other_files_is_refused_and_kept(tmp_path, raw, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    (out / ".draft.tmp").write_text("mine too")
    (out / "shard-7.json").write_text("{}")
    before = snapshot(out)
    argv = ["prep", "--source", "av2", "--raw", str(raw), "--out", str(out), "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("imr prep: error: ") and "notes.txt" in err and "--overwrite" in err
    assert len(err.splitlines()) == 1 and snapshot(out) == before
    assert main([*argv, "--overwrite"]) == 0
    assert len(SceneCache(out)) == 3
    after = snapshot(out)
    assert all(after[name] == kept for name, kept in before.items())  # written beside, nothing deleted


def test_cache_of_other_inputs_is_refused(tmp_path, raw):
    other = tmp_path / "other_raw"
    shutil.copytree(raw / "train", other / "train")
    out = tmp_path / "out"
    prep("av2", other, out, shard_size=1, progress=False)
    before = snapshot(out)
    with pytest.raises(CacheError, match="cache of other inputs.*--overwrite"):
        prep("av2", raw, out, shard_size=1, progress=False)
    assert snapshot(out) == before
    assert prep("av2", raw, out, shard_size=1, progress=False, overwrite=True).num_scenes == 3


def test_every_input_failing_is_an_error(tmp_path, raw, capsys):
    for p in raw.glob("*/*/scenario_*.parquet"):
        p.write_bytes(b"not parquet")
    assert main(["prep", "--source", "av2", "--raw", str(raw), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "every one of the 3 inputs failed" in err[0] and str(raw) in err[0]
    assert not (tmp_path / "out" / "index.json").exists()


def test_two_inputs_with_one_scenario_id_are_an_error(tmp_path, raw):
    first = sorted(raw.glob("train/*"))[0]
    shutil.copytree(first, raw / "copy" / first.name)
    with pytest.raises(PrepError, match=f"scenario id {first.name} comes from two inputs"):
        prep("av2", raw, tmp_path / "out", shard_size=2, progress=False)
    assert not (tmp_path / "out" / "index.json").exists()


def test_demo_marker_is_a_known_companion():
    from imr.data.cache_inputs import COMPANION_FILES
    from imr.pipeline.markers import MARKER

    assert MARKER in COMPANION_FILES  # the demo keeps its marker inside the cache folder


def test_edit_keeping_size_and_mtime_is_reread(tmp_path, raw):
    out = tmp_path / "out"
    prep("av2", raw, out, shard_size=1, progress=False)
    target = _parquet(raw)
    before, data = target.stat(), target.read_bytes()
    target.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    os.utime(target, ns=(before.st_atime_ns, before.st_mtime_ns))  # size and mtime as before the edit
    assert (target.stat().st_size, target.stat().st_mtime_ns) == (before.st_size, before.st_mtime_ns)
    summary = prep("av2", raw, out, shard_size=1, progress=False)
    assert (summary.num_changed, summary.num_skipped_done) == (1, 2), "a stale shard was reused"


def _edit_status(out: Path, chunk: int, edit) -> None:
    path = out / f"shard-{chunk:06d}.json"
    status = json.loads(path.read_text())
    edit(status)
    path.write_text(json.dumps(status))


def test_verify_hashes_inputs_whose_stat_is_unchanged_and_old_records_are_hashed(tmp_path, raw, capsys):
    out = tmp_path / "out"
    prep("av2", raw, out, shard_size=1, progress=False)
    # a filesystem whose ctime cannot be trusted: the record's stat matches, its hash does not
    _edit_status(out, 0, lambda st: st["fingerprints"][0][0].__setitem__(-1, "0" * 64))
    assert prep("av2", raw, out, shard_size=1, progress=False).num_changed == 0  # the stat is trusted
    argv = ["prep", "--source", "av2", "--raw", str(raw), "--out", str(out), "--shard-size", "1", "--no-progress",
            "--verify"]
    assert main(argv) == 0 and "1 changed" in capsys.readouterr().out
    # a record of the previous status format (no ctime) is compared by hash: reused, not re-read
    def to_v2(st):
        st["prep_version"] = 2
        st["fingerprints"] = [[[n, size, mtime, sha] for n, size, mtime, _, sha in fp] for fp in st["fingerprints"]]

    for chunk in range(3):
        _edit_status(out, chunk, to_v2)
    summary = prep("av2", raw, out, shard_size=1, progress=False)
    assert (summary.num_changed, summary.num_skipped_done) == (0, 3)
