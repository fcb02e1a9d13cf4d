"""ETH/UCY pedestrian files -> Scenes, with the two windowing protocols in use.

Files are tab-separated ``frame_id  ped_id  x  y`` (metres); frame ids step by
``ETH_UCY_FRAME_STEP`` per 0.4 s. The protocol (README of ``shared/data/eth_ucy``):

- a *window* is 20 consecutive **annotated** frames (the sorted unique frame ids of one
  file; stride one frame): 8 observed + 12 predicted steps at 2.5 Hz;
- a pedestrian belongs to a window only if it is annotated in all 20 of its frames;
- which windows are kept is the *protocol* (`PROTOCOLS`, `MIN_PEDESTRIANS`):
  ``"peers"`` (the default, the headline: AgentFormer, EqMotion, Trajectron++ and MID score
  every pedestrian with 8 observed and 12 future frames) keeps every window with at least one
  such pedestrian; ``"sgan"`` (Social-GAN's ``TrajectoryDataset``) keeps a window only if it
  has more than one.

The peers index time by frame id (``frame - i * skip`` must be annotated), this reader by
annotated frames; the two agree on these files because every track is contiguous (each
pedestrian's frame ids step by exactly ``ETH_UCY_FRAME_STEP``, checked on all 15 splits), so no
pedestrian can be in a window that spans a gap of the annotation. The ``sgan`` windows are
exactly the ``peers`` windows with two or more pedestrians (`keep_window`), which is how
`imr.experiments.eth` scores both protocols from one cache and one set of predictions.

Each kept window is one `Scene`. Pedestrian trajectories of the test splits,
``sum(scene.agents.num_agents)``, sgan vs peers: eth 181 vs 364, hotel 1053 vs 1197, univ
24334 vs 24334, zara1 2253 vs 2356, zara2 5833 vs 5910 (windows 70 vs 253, 301 vs 445, 947 vs
947, 602 vs 705, 921 vs 998); `count_windows` returns both numbers.

Scene conventions: every agent is a PEDESTRIAN with category SCORED (all of them are
evaluated); there is no focal track (``focal_index = -1``) and no ego (``av_index = -1``),
so the batch origin is the mean position at the last observed step. ``scenario_id`` is
``f"{file_stem}_{first_frame_id}"``, ``city`` the scene name (e.g. ``"zara1"``), the map is
empty.

Velocity is the *backward* finite difference ``(x_t - x_{t-1}) / dt`` (step 0 takes step
1's), so observed rows never see the future; ``dt`` comes from the actual frame ids, so
the rare window that spans a gap in the annotation stays metric. Heading is the direction of
that velocity; below ``REST_SPEED_MPS`` (annotation jitter of a standing person) the
previous heading is held, a person at rest from the start takes the first moving heading of
the observed steps (0 if it never moves while observed), so heading is causal and
consistent at rest.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from imr.constants import (
    ETH_UCY_FRAME_STEP,
    ETH_UCY_FREQ_HZ,
    ETH_UCY_NUM_FUTURE,
    ETH_UCY_NUM_HISTORY,
    ObjectType,
    TrackCategory,
)
from imr.data.scene import Agents, MapFeatures, Scene, SceneError

ETH_UCY_SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
ETH_UCY_SPLITS = ("train", "val", "test")
WINDOW_STEPS = ETH_UCY_NUM_HISTORY + ETH_UCY_NUM_FUTURE  # 20
PROTOCOLS = ("peers", "sgan")
DEFAULT_PROTOCOL = "peers"
# pedestrians (in all 20 frames) a window needs to be kept, per protocol
MIN_PEDESTRIANS: dict[str, int] = {"peers": 1, "sgan": 2}
REST_SPEED_MPS = 0.1  # below this a pedestrian is standing; its heading is held


def check_protocol(protocol: str) -> str:
    """``protocol`` if it is one of `PROTOCOLS`, else a ValueError listing them."""
    if protocol not in MIN_PEDESTRIANS:
        raise ValueError(f"unknown ETH/UCY protocol {protocol!r}; expected one of {PROTOCOLS}")
    return protocol


def keep_window(num_pedestrians: int, protocol: str = DEFAULT_PROTOCOL) -> bool:
    """Whether a window of ``num_pedestrians`` full-length pedestrians is scored under ``protocol``."""
    return num_pedestrians >= MIN_PEDESTRIANS[check_protocol(protocol)]


def load_table(path: Path) -> np.ndarray:
    """``[R, 4]`` float64 rows ``frame_id, ped_id, x, y`` of one file, checked."""
    path = Path(path)
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as err:
        raise SceneError(f"{path}: cannot read as 'frame_id ped_id x y' text: {err}") from err
    if rows.size == 0:
        return np.zeros((0, 4), np.float64)
    if rows.shape[1] != 4:
        raise SceneError(f"{path}: expected 4 tab-separated columns (frame_id ped_id x y), got {rows.shape[1]}")
    if not np.isfinite(rows).all():
        raise SceneError(f"{path}: non-finite values in the table")
    return rows


def _grid(rows: np.ndarray, path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Dense per-frame tables: ``frames [F]`` int64, ``peds [N]`` int64, ``xy [F, N, 2]``, ``present [F, N]``."""
    frame = np.rint(rows[:, 0]).astype(np.int64)
    ped = np.rint(rows[:, 1]).astype(np.int64)
    frames, fi = np.unique(frame, return_inverse=True)
    peds, pi = np.unique(ped, return_inverse=True)
    present = np.zeros((frames.size, peds.size), bool)
    present[fi, pi] = True
    if present.sum() != rows.shape[0]:
        flat = fi * peds.size + pi
        dup = np.flatnonzero(np.bincount(flat) > 1)[0]
        raise SceneError(f"{path}: pedestrian {peds[dup % peds.size]} appears twice in frame {frames[dup // peds.size]}")
    xy = np.zeros((frames.size, peds.size, 2), np.float64)
    xy[fi, pi] = rows[:, 2:4]
    return frames, peds, xy, present


def _windows(present: np.ndarray) -> np.ndarray:
    """``full [W, N]`` bool: pedestrian n is annotated in all frames of window w."""
    count = np.concatenate([np.zeros((1, present.shape[1]), np.int64), np.cumsum(present, 0)])  # [F+1, N]
    return (count[WINDOW_STEPS:] - count[:-WINDOW_STEPS]) == WINDOW_STEPS  # [F-19, N]


def motion(position: np.ndarray, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Causal velocity ``[M, T, 2]`` (m/s) and heading ``[M, T]`` of tracks ``position [M, T, 2]``.

    ``frames [M, T]`` are the frame ids of each row (rule in the module doc).
    """
    dt = np.diff(frames, axis=1) / (ETH_UCY_FRAME_STEP * ETH_UCY_FREQ_HZ)  # [M, T-1] seconds
    vel = np.diff(position, axis=1) / dt[..., None]  # [M, T-1, 2]
    vel = np.concatenate([vel[:, :1], vel], axis=1)  # [M, T, 2]
    return vel, causal_heading(vel)


def causal_heading(vel: np.ndarray) -> np.ndarray:
    """Heading ``[M, T]`` of velocities ``vel [M, T, 2]``: their direction, held below
    ``REST_SPEED_MPS``, the first moving observed direction before any movement (0 if none)."""
    moving = np.linalg.norm(vel, axis=-1) >= REST_SPEED_MPS  # [M, T]
    raw = np.arctan2(vel[..., 1], vel[..., 0])  # [M, T]
    steps = np.arange(moving.shape[1])
    last = np.maximum.accumulate(np.where(moving, steps, -1), axis=1)  # [M, T] last moving step so far
    rows = np.arange(moving.shape[0])[:, None]
    heading = raw[rows, np.maximum(last, 0)]
    obs = moving[:, :ETH_UCY_NUM_HISTORY]
    first = np.argmax(obs, axis=1)  # first moving observed step
    lead = np.where(obs.any(1), raw[rows[:, 0], first], 0.0)  # [M]
    return np.where(last < 0, lead[:, None], heading)


def read_file(path: Path, city: str | None = None, protocol: str = DEFAULT_PROTOCOL) -> list[Scene]:
    """Every window of one ETH/UCY file kept by ``protocol`` as a `Scene` (``T = 20``,
    ``num_history = 8``).

    ``city`` defaults to the scene folder name for the layout ``<scene>/<split>/<file>.txt``,
    else to the file stem.
    """
    path = Path(path)
    min_peds = MIN_PEDESTRIANS[check_protocol(protocol)]
    if city is None:
        city = path.parent.parent.name if path.parent.name in ETH_UCY_SPLITS else path.stem
    rows = load_table(path)
    if rows.shape[0] == 0:
        return []
    frames, peds, xy, present = _grid(rows, path)
    if frames.size < WINDOW_STEPS:
        return []
    full = _windows(present)  # [W, N]
    keep = np.flatnonzero(full.sum(1) >= min_peds)  # [W'] window starts
    win, ped = np.nonzero(full[keep])  # pairs, grouped by window
    start = keep[win]  # [M] first frame index of each pair's window
    t_idx = start[:, None] + np.arange(WINDOW_STEPS)  # [M, T]
    pos = xy[t_idx, ped[:, None]]  # [M, T, 2]
    fr = frames[t_idx]  # [M, T]
    vel, heading = motion(pos, fr)
    bounds = np.searchsorted(win, np.arange(keep.size + 1))  # pair range of each kept window
    ped_type, scored = int(ObjectType.PEDESTRIAN), int(TrackCategory.SCORED_TRACK)
    scenes = []
    for w in range(keep.size):
        sl = slice(bounds[w], bounds[w + 1])
        n = bounds[w + 1] - bounds[w]
        agents = Agents(
            track_id=np.array([str(x) for x in peds[ped[sl]]], dtype=object),
            type=np.full(n, ped_type, np.int64),
            category=np.full(n, scored, np.int64),
            position=pos[sl],
            heading=heading[sl],
            velocity=vel[sl],
            valid=np.ones((n, WINDOW_STEPS), bool),
        )
        scenes.append(
            Scene(
                scenario_id=f"{path.stem}_{frames[keep[w]]}",
                city=city,
                agents=agents,
                map=MapFeatures.empty(),
                focal_index=-1,
                av_index=-1,
                num_history=ETH_UCY_NUM_HISTORY,
                freq_hz=ETH_UCY_FREQ_HZ,
            )
        )
    return scenes


def split_files(root: Path, scene: str, split: str) -> list[Path]:
    """The sorted ``*.txt`` files of ``root/<scene>/<split>``; errors name what is missing."""
    if scene not in ETH_UCY_SCENES:
        raise ValueError(f"unknown ETH/UCY scene {scene!r}; expected one of {ETH_UCY_SCENES}")
    if split not in ETH_UCY_SPLITS:
        raise ValueError(f"unknown ETH/UCY split {split!r}; expected one of {ETH_UCY_SPLITS}")
    folder = Path(root) / scene / split
    files = sorted(folder.glob("*.txt"))
    if not files:
        raise FileNotFoundError(f"no *.txt files in {folder} (root should be <shared data>/eth_ucy)")
    return files


def read_split(root: Path, scene: str, split: str, protocol: str = DEFAULT_PROTOCOL) -> list[Scene]:
    """Every window (kept by ``protocol``) of ``root/<scene>/<split>/*.txt`` (root = ``shared_data_dir() / 'eth_ucy'``).

    ``city`` of every Scene is ``scene``, the held-out scene of the leave-one-out split.
    """
    return [s for f in split_files(root, scene, split) for s in read_file(f, city=scene, protocol=protocol)]


def count_windows(root: Path, scene: str, split: str, protocol: str = DEFAULT_PROTOCOL) -> tuple[int, int]:
    """``(windows, pedestrian trajectories)`` of a split under ``protocol``, without building Scenes."""
    min_peds = MIN_PEDESTRIANS[check_protocol(protocol)]
    n_win = n_ped = 0
    for f in split_files(root, scene, split):
        rows = load_table(f)
        if rows.shape[0] == 0:
            continue
        _, _, _, present = _grid(rows, f)
        if present.shape[0] < WINDOW_STEPS:
            continue
        per = _windows(present).sum(1)
        n_win += int((per >= min_peds).sum())
        n_ped += int(per[per >= min_peds].sum())
    return n_win, n_ped
