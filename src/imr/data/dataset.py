"""Scenes -> `Batch`: padding, frames, targets and the masks that say what to predict.

`collate` is the one place where numpy Scenes (global city frame, float64) become torch
tensors; `to_global` / `to_agent_frame` are the one place where agent-frame trajectories
go back to (or come from) the city frame.

Choices made here (the paper and AV2 leave them open):

- **Scene origin**: the focal track's position at ``t = T_h - 1`` if it has one there, else
  the mean of the agents valid at ``T_h - 1``, else the mean of every valid history
  position, else ``(0, 0)``. Scene-frame inputs are ``float32(global - origin)``.
- **Agent frame**: origin and heading at ``t = T_h - 1``. An agent not valid there gets its
  last valid history pose (zeros if it has no history, e.g. a fragment that exists only in
  the future); such agents are never predicted and their targets are masked out.
- **Targets**: future rows in the agent frame, computed in float64 and cast to float32;
  ``target_valid`` = the future row is valid *and* the agent is valid at ``T_h - 1`` (so a
  target is only ever valid in a meaningful frame). Zero where not valid.
- **predict_mask**: valid at ``T_h - 1`` and at least one valid future step; on a scene
  with no future rows (AV2 test split) every SCORED/FOCAL track valid at ``T_h - 1``.
  ``score_mask`` = predicted and SCORED/FOCAL.
- **All agent types are kept** (static, background, construction, ...), as QCNet does: they
  are context for the encoder, and predicted under the same rule as everyone else (on AV2
  they are almost always fragments/unscored, so they never reach the metrics).
- **No map** (ETH/UCY): ``P = 0`` and ``V = 0``; the map tensors have zero-size axes
  (``[B, 0, 2]``, ``[B, 0, 0]``, ...). A batch mixing scenes with and without maps pads
  the map-less ones with ``polygon_valid = False``.
- A batch may mix scenes of different lengths ``T`` (train + test): ``T_f`` is the longest
  future in the batch, shorter ones are padded with ``target_valid = False``. All scenes
  must share ``num_history``.

Padding is zeros everywhere with masks False; each scene is written into preallocated
numpy arrays with vectorised slices, then wrapped by ``torch.from_numpy`` (no copies).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import torch

from imr import geometry
from imr.batch import Batch
from imr.constants import SCORED_CATEGORIES
from imr.data.mirror import mirror_scene
from imr.data.reverse import reverse_scene
from imr.data.scene import Scene

MIRROR, REVERSE = 1, 2
"""Bits of a `SceneDataset` view code: index ``code * N + i`` is scene ``i`` mirrored (bit 1)
and / or time-reversed (bit 2)."""


class SceneDataset(torch.utils.data.Dataset):
    """Map-style dataset over any sequence of Scenes (a list, or a lazy cache).

    Only ``len(scenes)`` and ``scenes[i] -> Scene`` are used. Pair it with
    ``DataLoader(..., collate_fn=collate)``. Index ``code * N + i`` (``N = len(scenes)``,
    ``code`` in 0-3) is a view of scene ``i``: with bit `MIRROR` its mirror image
    (`imr.data.mirror.mirror_scene`; so ``N + i`` is the mirror image), with bit `REVERSE` played
    backwards (`imr.data.reverse.reverse_scene`; reversed, then mirrored: the same scene as the
    other order, headings equal modulo 2 pi). A sampler asks for them when it augments
    (`imr.training.datamodule.EpochSampler`); ``len`` stays ``N``.
    """

    def __init__(self, scenes: Sequence[Scene]):
        self.scenes = scenes

    def __len__(self) -> int:
        return len(self.scenes)

    def __getitem__(self, index: int) -> Scene:
        code, i = divmod(index, len(self.scenes))
        if not 0 <= code <= MIRROR | REVERSE:
            raise IndexError(f"SceneDataset: index {index} is past its {4 * len(self.scenes)} views")
        scene = self.scenes[i]
        if code & REVERSE:
            scene = reverse_scene(scene)
        return mirror_scene(scene) if code & MIRROR else scene


def scene_origin(scene: Scene) -> np.ndarray:
    """``[2]`` float64: global position of the scene frame's origin (rule in the module doc)."""
    ag, t = scene.agents, scene.num_history - 1
    f = scene.focal_index
    if 0 <= f < ag.num_agents and ag.valid[f, t]:
        return ag.position[f, t].astype(np.float64)
    now = ag.valid[:, t]
    if now.any():
        return ag.position[now, t].mean(0)
    hist = ag.valid[:, : scene.num_history]
    if hist.any():
        return ag.position[:, : scene.num_history][hist].mean(0)
    return np.zeros(2, np.float64)


def _agent_frames(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Agent frames ``origin [A, 2]``, ``theta [A]`` (float64): the last valid history pose."""
    ag, th = scene.agents, scene.num_history
    valid = ag.valid[:, :th]  # [A, T_h]
    last = th - 1 - np.argmax(valid[:, ::-1], axis=1)  # [A] last valid history step
    rows = np.arange(ag.num_agents)
    has = valid.any(1)
    origin = np.where(has[:, None], ag.position[rows, last], 0.0)  # [A, 2]
    theta = np.where(has, ag.heading[rows, last], 0.0)  # [A]
    return origin, theta


def _check(scenes: Sequence[Scene]) -> int:
    if len(scenes) == 0:
        raise ValueError("collate: got an empty list of scenes")
    th = {s.num_history for s in scenes}
    if len(th) != 1:
        ids = [(s.scenario_id, s.num_history) for s in scenes]
        raise ValueError(f"collate: scenes disagree on num_history {sorted(th)}: {ids}; batch one source at a time")
    t_h = th.pop()
    for s in scenes:
        if s.agents.num_steps < t_h:
            raise ValueError(f"collate: scene {s.scenario_id} has {s.agents.num_steps} steps < num_history {t_h}")
    return t_h


def _allocate(b: int, a: int, t_h: int, t_f: int, p: int, v: int) -> dict[str, np.ndarray]:
    """Zero-filled padded arrays for every tensor field of `Batch`, keyed by field name."""
    f4, f8, i8, bo = np.float32, np.float64, np.int64, bool
    shapes = {
        "origin": ((b, 2), f8),
        "agent_position": ((b, a, t_h, 2), f4),
        "agent_heading": ((b, a, t_h), f4),
        "agent_velocity": ((b, a, t_h, 2), f4),
        "agent_valid": ((b, a, t_h), bo),
        "agent_type": ((b, a), i8),
        "agent_category": ((b, a), i8),
        "agent_mask": ((b, a), bo),
        "agent_origin": ((b, a, 2), f8),
        "agent_theta": ((b, a), f8),
        "target": ((b, a, t_f, 2), f4),
        "target_valid": ((b, a, t_f), bo),
        "predict_mask": ((b, a), bo),
        "score_mask": ((b, a), bo),
        "focal_index": ((b,), i8),
        "av_index": ((b,), i8),
        "polygon_position": ((b, p, 2), f4),
        "polygon_orientation": ((b, p), f4),
        "polygon_type": ((b, p), i8),
        "polygon_is_intersection": ((b, p), i8),
        "polygon_valid": ((b, p), bo),
        "polygon_relation": ((b, p, p), i8),
        "point_position": ((b, p, v, 2), f4),
        "point_orientation": ((b, p, v), f4),
        "point_magnitude": ((b, p, v), f4),
        "point_type": ((b, p, v), i8),
        "point_side": ((b, p, v), i8),
        "point_valid": ((b, p, v), bo),
    }
    return {k: np.zeros(shape, dt) for k, (shape, dt) in shapes.items()}


def collate(scenes: Sequence[Scene]) -> Batch:
    """Pad ``B`` scenes into one `Batch` (shapes in `imr.batch.Batch`; rules in the module doc)."""
    t_h = _check(scenes)
    a = max(s.agents.num_agents for s in scenes)
    t_f = max(s.num_future for s in scenes)
    p = max(s.map.num_polygons for s in scenes)
    v = max((int(np.bincount(s.map.point_polygon).max()) if s.map.point_polygon.size else 0) for s in scenes)
    out = _allocate(len(scenes), a, t_h, t_f, p, v)
    for i, s in enumerate(scenes):
        o = scene_origin(s)
        out["origin"][i] = o
        out["focal_index"][i] = s.focal_index
        out["av_index"][i] = s.av_index
        _fill_agents(i, s, o, out)
        _fill_map(i, s, o, out)
    return Batch(
        scenario_id=[s.scenario_id for s in scenes],
        city=[s.city for s in scenes],
        track_id=[[str(x) for x in s.agents.track_id] for s in scenes],
        **{k: torch.from_numpy(x) for k, x in out.items()},
    )


def _fill_agents(i: int, s: Scene, o: np.ndarray, out: dict[str, np.ndarray]) -> None:
    """Write scene ``i``'s tracks, targets and masks into the padded arrays in ``out``."""
    ag, n, t_h = s.agents, s.agents.num_agents, s.num_history
    hv = ag.valid[:, :t_h]  # [n, T_h] history rows only feed inputs
    out["agent_position"][i, :n] = np.where(hv[..., None], ag.position[:, :t_h] - o, 0.0)
    out["agent_heading"][i, :n] = np.where(hv, ag.heading[:, :t_h], 0.0)
    out["agent_velocity"][i, :n] = np.where(hv[..., None], ag.velocity[:, :t_h], 0.0)
    out["agent_valid"][i, :n] = hv
    out["agent_type"][i, :n] = ag.type
    out["agent_category"][i, :n] = ag.category
    out["agent_mask"][i, :n] = True
    a_o, a_t = _agent_frames(s)  # [n, 2], [n] float64
    out["agent_origin"][i, :n] = a_o
    out["agent_theta"][i, :n] = a_t
    now = hv[:, t_h - 1]  # [n]
    scored = np.isin(ag.category, SCORED_CATEGORIES)  # [n]
    if s.num_future > 0:
        fv = ag.valid[:, t_h:] & now[:, None]  # [n, T_f_s]
        local = geometry.to_local(ag.position[:, t_h:], a_o[:, None], a_t[:, None])  # [n, T_f_s, 2] f8
        tf_s = fv.shape[1]
        out["target"][i, :n, :tf_s] = np.where(fv[..., None], local, 0.0)
        out["target_valid"][i, :n, :tf_s] = fv
        pred = now & fv.any(1)
    else:  # test split: no future rows, predict every scored/focal track present now
        pred = now & scored
    out["predict_mask"][i, :n] = pred
    out["score_mask"][i, :n] = pred & scored


def _fill_map(i: int, s: Scene, o: np.ndarray, out: dict[str, np.ndarray]) -> None:
    """Write scene ``i``'s polygons and point vectors into the padded arrays in ``out``."""
    m, p = s.map, s.map.num_polygons
    if p == 0:
        return
    out["polygon_position"][i, :p] = m.polygon_position - o
    out["polygon_orientation"][i, :p] = m.polygon_orientation
    out["polygon_type"][i, :p] = m.polygon_type
    out["polygon_is_intersection"][i, :p] = m.polygon_is_intersection
    out["polygon_valid"][i, :p] = True
    if m.edge_index.size:
        out["polygon_relation"][i, m.edge_index[0], m.edge_index[1]] = m.edge_type
    pp = m.point_polygon  # [N] non-decreasing
    if pp.size == 0:
        return
    if np.any(np.diff(pp) < 0) or pp.max() >= p or pp.min() < 0:
        raise ValueError(f"collate: scene {s.scenario_id}: point_polygon must be sorted indices into its {p} polygons")
    start = np.searchsorted(pp, np.arange(p))  # [P] first point of each polygon
    rank = np.arange(pp.size) - start[pp]  # [N] position of each point within its polygon
    out["point_position"][i, pp, rank] = m.point_position - o
    out["point_orientation"][i, pp, rank] = m.point_orientation
    out["point_magnitude"][i, pp, rank] = m.point_magnitude
    out["point_type"][i, pp, rank] = m.point_type
    out["point_side"][i, pp, rank] = m.point_side
    out["point_valid"][i, pp, rank] = True


def to_global(loc: torch.Tensor, batch: Batch) -> torch.Tensor:
    """Agent-frame trajectories ``loc [..., B, A, K, T, 2]`` -> global city frame, float64.

    The single place where predictions go back to the city frame (metrics, submission and
    plots all use its output). Use ``loc.unsqueeze(-3)`` for ``[B, A, T, 2]`` inputs.
    """
    origin = batch.agent_origin.to(loc.device)[:, :, None, None]  # [B, A, 1, 1, 2] f8
    theta = batch.agent_theta.to(loc.device)[:, :, None, None]  # [B, A, 1, 1] f8
    return geometry.to_global(loc.double(), origin, theta)


def to_agent_frame(xy_global: torch.Tensor, batch: Batch) -> torch.Tensor:
    """Global ``xy_global [..., B, A, K, T, 2]`` -> each agent's frame, float64 (inverse of `to_global`)."""
    origin = batch.agent_origin.to(xy_global.device)[:, :, None, None]  # [B, A, 1, 1, 2]
    theta = batch.agent_theta.to(xy_global.device)[:, :, None, None]  # [B, A, 1, 1]
    return geometry.to_local(xy_global.double(), origin, theta)


def scene_batches(scenes: Sequence[Scene], batch_size: int, limit: int | None = None) -> Iterator[Batch]:
    """The first ``limit`` (default all) of ``scenes`` (e.g. a `imr.data.cache.SceneCache`),
    `collate`-d in order, ``batch_size`` at a time; each scene is read when its batch is made."""
    n = len(scenes) if limit is None else min(limit, len(scenes))
    for i in range(0, n, batch_size):
        yield collate([scenes[j] for j in range(i, min(i + batch_size, n))])
