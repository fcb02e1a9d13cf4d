"""`imr.io`: all-or-nothing writes with normal permissions, and the one JSON writer."""

from __future__ import annotations

import json
import math
import os
import stat

import numpy as np
import pytest
import torch

from imr.io import atomic_output, write_json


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


def test_write_json_is_strict_sorted_json_with_nan_as_null(tmp_path):
    path = write_json(tmp_path / "out.json", {
        "b": [1.5, float("nan"), math.inf, np.float32(2.5), np.int64(3), torch.tensor(0.25)],
        "a": {2: "two"}, "c": np.arange(3, dtype=np.int32),
    })
    text = path.read_text()
    assert text.endswith("}\n") and "NaN" not in text and "Infinity" not in text
    # strict JSON: the standard library's parser without its NaN extension reads it
    data = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard constant {c}"))
    assert data == {"a": {"2": "two"}, "b": [1.5, None, None, 2.5, 3, 0.25], "c": [0, 1, 2]}
    assert list(data) == ["a", "b", "c"] and text.index('"a"') < text.index('"b"')


def test_write_json_of_an_unserialisable_object_keeps_the_previous_file(tmp_path):
    path = tmp_path / "out.json"
    write_json(path, {"ok": 1})
    with pytest.raises(TypeError, match="object"):
        write_json(path, {"bad": object()})
    assert json.loads(path.read_text()) == {"ok": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]
