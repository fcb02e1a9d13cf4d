"""Statistics of a synthetic dataset: route-choice entropy of the focal agents, categories, types."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import orjson
import pyarrow.parquet as pq

from imr.constants import AV2_NUM_HISTORY, TrackCategory


def entropy_bits(p: np.ndarray) -> float:
    """Shannon entropy of probabilities ``p [R]`` in bits."""
    p = np.asarray(p, np.float64)
    p = p[p > 0]
    return float(-(p * np.log2(p)).sum())


def dataset_stats(root: str | Path) -> dict:
    """Statistics over every scenario folder under ``root`` that has a route sidecar."""
    root = Path(root)
    dirs = sorted(d for d in root.iterdir() if d.is_dir() and (d / f"routes_{d.name}.json").is_file())
    if not dirs:
        raise FileNotFoundError(f"{root}: no synthetic scenario folders (routes_<id>.json) found")
    ent, multi, late, n_alt, cat, typ, tracks = [], [], [], [], Counter(), Counter(), []
    for d in dirs:
        side = orjson.loads((d / f"routes_{d.name}.json").read_bytes())["agents"]
        t = pq.read_table(d / f"scenario_{d.name}.parquet",
                          columns=["track_id", "object_type", "object_category", "focal_track_id"])
        focal = t.column("focal_track_id")[0].as_py()
        f = side[focal]
        ent.append(entropy_bits(f["probabilities"]))
        multi.append(len(f["probabilities"]) >= 2)
        late.append(f["branch_step"] < 0 or f["branch_step"] >= AV2_NUM_HISTORY)
        n_alt += [len(a["probabilities"]) for a in side.values()]
        seen = {}
        cols = (t.column(k).to_pylist() for k in ("track_id", "object_type", "object_category"))
        for tid, ty, c in zip(*cols):
            seen[tid] = (ty, c)
        tracks.append(len(seen))
        for ty, c in seen.values():
            typ[ty] += 1
            cat[TrackCategory(c).name.lower()] += 1
    return {
        "scenes": len(dirs),
        "focal_route_entropy_bits_mean": float(np.mean(ent)),
        "focal_multi_route_share": float(np.mean(multi)),
        "focal_branch_after_history_share": float(np.mean(late)),
        "alternatives_per_scored_agent_mean": float(np.mean(n_alt)),
        "tracks_per_scene_mean": float(np.mean(tracks)),
        "tracks_by_category": dict(sorted(cat.items())),
        "tracks_by_type": dict(sorted(typ.items())),
    }
