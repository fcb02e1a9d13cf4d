"""On-disk format of the scene cache: safetensors shards plus JSON, no pickle.

A cache folder holds, for each chunk ``c`` of the sorted inputs (input ``i`` is in chunk
``i // shard_size``):

- ``shard-{c:06d}.safetensors``: the chunk's scenes. Every numeric array field of every
  scene is flattened and appended to one 1-D tensor per ``(field, dtype)``, named
  ``"agents.position/float64"``; the header metadata holds, per scene, a JSON record
  (sliced out of one string by offset) with each field's dtype, shape and offset, the
  strings (track ids) and the scalars (with their Python / numpy type), so one scene is
  decoded from the memory-mapped file without touching the others.
- ``shard-{c:06d}.json``: the chunk's status, written after its shard (the commit marker):
  inputs, scenario ids, failures, shard size. A chunk without scenes has no shard file.
- ``index.json``: built from the statuses at the end of a run; what `SceneCache` opens.

Every file is written atomically (`imr.io.atomic_output` with fsync).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from safetensors import safe_open
from safetensors.numpy import save as save_safetensors
from safetensors.numpy import save_file as save_safetensors_file

from imr.data.scene import Agents, MapFeatures, Scene
from imr.io import atomic_output

FORMAT_NAME = "imr-scene-cache"
FORMAT_VERSION = 1
INDEX_NAME = "index.json"

# Scene fields that are dataclasses of arrays, by the class expected there.
_PARTS: dict[str, type] = {"agents": Agents, "map": MapFeatures}


class CacheError(ValueError):
    """A cache folder or file that cannot be used; the message names the file and what to do."""


def shard_path(out: Path, chunk: int) -> Path:
    return out / f"shard-{chunk:06d}.safetensors"


def status_path(out: Path, chunk: int) -> Path:
    return out / f"shard-{chunk:06d}.json"


def read_json(path: Path) -> Any:
    try:
        return orjson.loads(path.read_bytes())
    except FileNotFoundError:
        raise
    except (OSError, orjson.JSONDecodeError) as e:
        raise CacheError(f"{path}: unreadable JSON ({e}); delete it and rerun `imr prep`") from e


def read_index(path: Path) -> dict:
    """The index of the cache folder ``path``, checked for format and version."""
    file = path / INDEX_NAME
    try:
        index = read_json(file)
    except FileNotFoundError:
        if any(path.glob("shard-*.json")):
            raise CacheError(f"{path}: no {INDEX_NAME}: an `imr prep` run into it was interrupted or is running; "
                             "rerun the same command to finish it (finished shards are reused)") from None
        raise CacheError(f"{path}: no {INDEX_NAME}; not a scene cache (build one with `imr prep`)") from None
    if not isinstance(index, dict) or index.get("format") != FORMAT_NAME:
        raise CacheError(f"{file}: not an {FORMAT_NAME} index")
    if index.get("version") != FORMAT_VERSION:
        raise CacheError(f"{file}: cache version {index.get('version')}, this code reads {FORMAT_VERSION}; rerun `imr prep`")
    return index


# --- encode ------------------------------------------------------------------------------


def _scalar(value: Any, where: str) -> list:
    """A scalar as ``[type, value]`` so that ints, floats, bools and numpy scalars come back as-is."""
    if isinstance(value, np.generic):
        item = value.item()
        return [f"np.{value.dtype.str}", repr(item) if isinstance(item, float) else item]
    if isinstance(value, float):  # repr is exact and keeps nan / inf, which JSON cannot hold
        return ["float", repr(value)]
    if isinstance(value, (bool, int, str)) or value is None:
        return [type(value).__name__, value]
    raise CacheError(f"cannot cache {where} of type {type(value).__name__}")


def _unscalar(spec: list) -> Any:
    kind, value = spec
    if kind.startswith("np."):
        dtype = np.dtype(kind[3:])
        return dtype.type(float(value) if dtype.kind == "f" else value)
    return {"bool": bool, "int": int, "float": float, "str": str, "NoneType": lambda v: v}[kind](value)


class _Packer:
    """Appends arrays to one flat buffer list per ``(field, dtype)`` and remembers offsets."""

    def __init__(self) -> None:
        self.parts: dict[str, list[np.ndarray]] = {}
        self.sizes: dict[str, int] = {}

    def add(self, name: str, array: np.ndarray) -> list:
        dtype = array.dtype.newbyteorder("<") if array.dtype.byteorder == ">" else array.dtype
        key = f"{name}/{dtype.name}"
        flat = np.ascontiguousarray(array, dtype=dtype).reshape(-1)
        offset = self.sizes.get(key, 0)
        self.parts.setdefault(key, []).append(flat)
        self.sizes[key] = offset + flat.size
        return [key, list(array.shape), offset]

    def tensors(self) -> dict[str, np.ndarray]:
        return {k: np.concatenate(v) if len(v) > 1 else v[0] for k, v in self.parts.items()}


def _encode_array(packer: _Packer, name: str, value: np.ndarray) -> dict:
    if value.dtype.kind in "OU":  # strings: kept in the JSON record
        values = value.reshape(-1).tolist()
        if not all(isinstance(v, str) for v in values):
            raise CacheError(f"cannot cache {name}: object array holding non-strings")
        return {"strings": values, "dtype": value.dtype.str, "shape": list(value.shape)}
    if value.dtype.kind not in "biuf":
        raise CacheError(f"cannot cache {name}: dtype {value.dtype} is not numeric or string")
    return {"array": packer.add(name, value)}


def _encode_scene(scene: Scene, packer: _Packer) -> dict:
    record: dict[str, Any] = {}
    for f in dataclasses.fields(scene):
        value = getattr(scene, f.name)
        if f.name in _PARTS:
            if not isinstance(value, _PARTS[f.name]):
                raise CacheError(f"cannot cache scene.{f.name}: {type(value).__name__}, not {_PARTS[f.name].__name__}")
            part: dict[str, Any] = {"class": type(value).__name__}
            for g in dataclasses.fields(value):
                name, v = f"{f.name}.{g.name}", getattr(value, g.name)
                if isinstance(v, np.ndarray):
                    part[g.name] = _encode_array(packer, name, v)
                elif isinstance(v, list) and all(isinstance(x, np.ndarray) for x in v):
                    part[g.name] = {"list": [_encode_array(packer, name, x) for x in v]}
                else:
                    part[g.name] = {"scalar": _scalar(v, name)}
            record[f.name] = part
        else:
            record[f.name] = {"scalar": _scalar(value, f.name)}
    return record


class ShardWriter:
    """Collects the scenes of one chunk and serialises them as one safetensors shard."""

    def __init__(self, chunk: int) -> None:
        self.chunk = chunk
        self._packer = _Packer()
        self._records: list[bytes] = []
        self._ids: list[str] = []

    def add_all(self, scenes: list[Scene]) -> None:
        """Append ``scenes`` (one input's), all or none: on error the writer is unchanged."""
        p = self._packer
        saved = {k: (len(v), p.sizes[k]) for k, v in p.parts.items()}
        try:
            records = [orjson.dumps(_encode_scene(s, p)) for s in scenes]
        except Exception:
            for k in list(p.parts):
                if k not in saved:
                    del p.parts[k], p.sizes[k]
                else:
                    del p.parts[k][saved[k][0] :]
                    p.sizes[k] = saved[k][1]
            raise
        self._records.extend(records)
        self._ids.extend(s.scenario_id for s in scenes)

    def _contents(self) -> tuple[dict[str, np.ndarray], dict[str, str]]:
        """Tensors and metadata. The one metadata entry ``"imr"`` is the scene records back to
        back, a newline, then a JSON header with the format, scenario ids and record offsets
        (one entry, because safetensors writes several in a random order and shards must be
        byte-reproducible)."""
        texts = [r.decode() for r in self._records]
        offsets = [0]
        for t in texts:
            offsets.append(offsets[-1] + len(t))
        header = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "chunk": self.chunk,
            "scenario_ids": self._ids,
            "record_offsets": offsets,
        }
        return self._packer.tensors(), {"imr": "".join(texts) + "\n" + orjson.dumps(header).decode()}

    def to_bytes(self) -> bytes:
        tensors, metadata = self._contents()
        return save_safetensors(tensors, metadata=metadata)

    def write(self, path: Path) -> int:
        """Write the shard atomically to ``path`` (no extra copy in memory); return its size in bytes."""
        tensors, metadata = self._contents()
        with atomic_output(path, fsync=True) as tmp:
            save_safetensors_file(tensors, str(tmp), metadata=metadata)
        return path.stat().st_size


# --- decode ------------------------------------------------------------------------------


class ShardReader:
    """One open shard: a memory map of its tensors and its per-scene JSON records."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self._file = safe_open(str(path), framework="numpy")
            self._meta: str = (self._file.metadata() or {}).get("imr", "")
            cut = self._meta.rfind("\n")
            self._header = orjson.loads(self._meta[cut + 1 :]) if cut >= 0 else None
        except Exception as e:  # the Rust reader raises its own error types
            raise CacheError(f"{path}: unreadable shard ({e}); delete it and rerun `imr prep`") from e
        if not isinstance(self._header, dict) or (self._header.get("format"), self._header.get("version")) != (
            FORMAT_NAME,
            FORMAT_VERSION,
        ):
            raise CacheError(
                f"{path}: not an {FORMAT_NAME} v{FORMAT_VERSION} shard; rebuild the cache with `imr prep`"
            )

    @property
    def scenario_ids(self) -> list[str]:
        return list(self._header["scenario_ids"])

    def __len__(self) -> int:
        return len(self._header["scenario_ids"])

    def _array(self, spec: list) -> np.ndarray:
        key, shape, offset = spec
        dtype = np.dtype(key.rsplit("/", 1)[1])
        n = int(np.prod(shape, dtype=np.int64))
        if n == 0:  # safetensors refuses empty slices
            return np.zeros(shape, dtype)
        return np.asarray(self._file.get_slice(key)[offset : offset + n], dtype=dtype).reshape(shape)

    def _decode_array(self, spec: dict) -> np.ndarray:
        if "strings" in spec:
            dtype = np.dtype(spec["dtype"])
            out = np.empty(len(spec["strings"]), dtype=dtype)
            out[:] = spec["strings"]
            return out.reshape(spec["shape"])
        return self._array(spec["array"])

    def scene(self, j: int) -> Scene:
        """Scene ``j`` of this shard, decoded exactly (fields, dtypes, shapes, strings)."""
        if not 0 <= j < len(self):
            raise CacheError(f"{self.path}: no scene {j}; the cache index does not match, rerun `imr prep`")
        offsets = self._header["record_offsets"]
        record = orjson.loads(self._meta[offsets[j] : offsets[j + 1]])
        kwargs: dict[str, Any] = {}
        for name, spec in record.items():
            if name in _PARTS:
                values = {}
                for g, s in spec.items():
                    if g == "class":
                        continue
                    if "scalar" in s:
                        values[g] = _unscalar(s["scalar"])
                    elif "list" in s:
                        values[g] = [self._decode_array(x) for x in s["list"]]
                    else:
                        values[g] = self._decode_array(s)
                kwargs[name] = values
            else:
                kwargs[name] = _unscalar(spec["scalar"])
        try:
            for name, cls in _PARTS.items():
                kwargs[name] = cls(**kwargs[name])
            return Scene(**kwargs)
        except (TypeError, KeyError) as e:
            raise CacheError(f"{self.path}: scene {j} does not match the Scene type ({e}); rebuild the cache") from e


# --- comparison ----------------------------------------------------------------------------


def _value_differences(name: str, a: Any, b: Any) -> list[str]:
    if type(a) is not type(b):
        return [f"{name}: type {type(a).__name__} != {type(b).__name__}"]
    if isinstance(a, np.ndarray):
        if a.dtype != b.dtype or a.shape != b.shape:
            return [f"{name}: {a.dtype}{list(a.shape)} != {b.dtype}{list(b.shape)}"]
        same = np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
        return [] if same else [f"{name}: values differ"]
    if isinstance(a, list):
        if len(a) != len(b):
            return [f"{name}: {len(a)} items != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _value_differences(f"{name}[{i}]", x, y)]
    if dataclasses.is_dataclass(a):
        return [
            d
            for f in dataclasses.fields(a)
            for d in _value_differences(f"{name}.{f.name}" if name else f.name, getattr(a, f.name), getattr(b, f.name))
        ]
    same = a == b or (isinstance(a, float) and a != a and b != b)
    return [] if same else [f"{name}: {a!r} != {b!r}"]


def scene_differences(a: Scene, b: Scene) -> list[str]:
    """Every difference between two scenes (field, type, dtype, shape, value); [] if identical."""
    return _value_differences("", a, b)
