"""`imr prep --merge` is guarded like plain prep: it checks every part before writing, refuses
a foreign output folder, is atomic, and never deletes a file it did not write."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

import imr.data.cache_merge as cache_merge
from imr.cli import main
from imr.data.cache import CacheError, SceneCache, merge_caches, prep
from imr.data.cache_format import INDEX_NAME, shard_path, status_path


def snapshot(folder: Path) -> dict[str, tuple[bytes, int]]:
    return {str(p.relative_to(folder)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


def cache_files(cache: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(cache.iterdir()) if p.name != ".lock"}


@pytest.fixture
def raw(tmp_path, av2_dirs) -> Path:
    for d in av2_dirs:
        (tmp_path / "raw" / d.parent.name).mkdir(parents=True, exist_ok=True)
        (tmp_path / "raw" / d.parent.name / d.name).symlink_to(d, target_is_directory=True)
    return tmp_path / "raw"


@pytest.fixture
def parts(tmp_path, raw) -> list[Path]:
    out = [tmp_path / "p0", tmp_path / "p1"]
    for i, p in enumerate(out):
        prep("av2", raw, p, shard=(i, 2), shard_size=1, progress=False)
    return out


def _merge(parts: list[Path], out: Path, *extra: str) -> tuple[int, list[str]]:
    import io
    from contextlib import redirect_stderr

    err = io.StringIO()
    with redirect_stderr(err):
        rc = main(["prep", "--merge", *map(str, parts), "--out", str(out), *extra])
    return rc, err.getvalue().strip().splitlines()


def test_folder_of_other_files_is_refused_and_kept(tmp_path, parts):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    (out / "shard-12.json").write_text("{}")  # not a cache name
    before = snapshot(out)
    rc, err = _merge(parts, out)
    assert rc == 2 and len(err) == 1 and str(out) in err[0] and "notes.txt" in err[0], err
    assert snapshot(out) == before
    rc, _ = _merge(parts, out, "--overwrite")
    assert rc == 0 and len(SceneCache(out)) == 3
    after = snapshot(out)
    assert all(after[name] == kept for name, kept in before.items())  # written beside, nothing deleted


def test_cache_of_other_inputs_is_refused_byte_identical(tmp_path, raw, parts):
    other = tmp_path / "other"
    shutil.copytree(raw / "train", other / "train", symlinks=True)
    prep("av2", other, tmp_path / "theirs", shard_size=1, progress=False)
    before = snapshot(tmp_path / "theirs")
    rc, err = _merge(parts, tmp_path / "theirs")
    assert rc == 2 and len(err) == 1 and "cache of other inputs" in err[0], err
    assert snapshot(tmp_path / "theirs") == before


@pytest.mark.parametrize("damage", ["truncated-shard", "no-index", "other-shard-size", "index-disagrees",
                                    "not-a-folder"])
def test_a_bad_part_is_named_and_nothing_is_written(tmp_path, raw, parts, damage):
    bad = parts[1]
    if damage == "truncated-shard":
        shard_path(bad, 1).write_bytes(shard_path(bad, 1).read_bytes()[:-10])
    elif damage == "no-index":
        (bad / INDEX_NAME).unlink()
    elif damage == "other-shard-size":
        shutil.rmtree(bad)
        prep("av2", raw, bad, shard=(1, 2), shard_size=2, progress=False)
    elif damage == "index-disagrees":
        status = status_path(bad, 1)
        status.write_text(status.read_text().replace('"scenario_ids": [', '"scenario_ids": ["x", ', 1))
    else:
        shutil.rmtree(bad)
        bad.write_text("a file")
    before = {p: snapshot(p) for p in parts if p.is_dir()}
    rc, err = _merge(parts, tmp_path / "merged")
    assert rc == 2 and len(err) == 1 and str(bad) in err[0], err
    assert not (tmp_path / "merged").exists()
    assert {p: snapshot(p) for p in parts if p.is_dir()} == before


def test_missing_part_and_options_of_plain_prep_are_refused(tmp_path, raw, parts):
    rc, err = _merge(parts[:1], tmp_path / "merged")
    assert rc == 2 and "in no part" in err[0] and not (tmp_path / "merged").exists()
    rc, err = _merge(parts, tmp_path / "merged", "--raw", str(raw))
    assert rc == 2 and err[0].startswith("imr prep: error: --raw") and not (tmp_path / "merged").exists()


def test_interrupted_merge_leaves_old_cache_or_no_index_and_reruns(tmp_path, raw, parts, monkeypatch):
    reference = tmp_path / "ref"
    prep("av2", raw, reference, shard_size=1, progress=False)
    out = tmp_path / "merged"
    prep("av2", raw, out, shard_size=2, progress=False)  # an old cache of the same inputs, other chunks
    real, calls = cache_merge._copy_into, []

    def dies_after_one(src, dst):
        if calls:
            raise OSError(28, "No space left on device")
        calls.append(dst)
        real(src, dst)

    monkeypatch.setattr(cache_merge, "_copy_into", dies_after_one)
    with pytest.raises(OSError):
        merge_caches(parts, out)
    assert not (out / INDEX_NAME).exists()  # never an index describing other files
    with pytest.raises(CacheError, match="interrupted"):
        SceneCache(out)
    monkeypatch.setattr(cache_merge, "_copy_into", real)
    assert merge_caches(parts, out).num_scenes == 3
    assert cache_files(out) == cache_files(reference)


def test_merge_into_a_part_never_replaces_its_own_files(tmp_path, raw, parts):
    own = {p.name: p.stat().st_ino for p in parts[1].iterdir() if p.name != INDEX_NAME}  # chunks, lock
    assert merge_caches(parts, parts[1]).num_scenes == 3
    assert {n: (parts[1] / n).stat().st_ino for n in own} == own
    prep("av2", raw, tmp_path / "ref", shard_size=1, progress=False)
    assert cache_files(parts[1]) == cache_files(tmp_path / "ref")
