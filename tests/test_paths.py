"""`imr.io.atomic_output`: all-or-nothing writes with normal permissions."""

from __future__ import annotations

import os
import stat

import pytest

from imr.io import atomic_output


def test_success_replaces_with_umask_permissions(tmp_path):
    path = tmp_path / "sub" / "out.json"
    with atomic_output(path) as tmp:
        assert tmp.parent == path.parent and tmp != path
        tmp.write_text("new")
    umask = os.umask(0)
    os.umask(umask)
    assert path.read_text() == "new"
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask  # not mkstemp's 0600
    assert [p.name for p in path.parent.iterdir()] == ["out.json"]


def test_failure_keeps_the_previous_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "out.json"
    path.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_output(path) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_concurrent_atomic_writes_of_one_file_use_distinct_temp_names(tmp_path):
    path = tmp_path / "out.json"
    with atomic_output(path) as a, atomic_output(path) as b:
        assert a != b
        a.write_text("a")
        b.write_text("b")
    assert path.read_text() == "a"  # the last to finish wins
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]  # and no temp file is left
