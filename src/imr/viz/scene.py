"""Pictures of a scene and its predicted worlds (matplotlib, Agg backend; no display needed).

`draw_scene(ax, scene, pred)` draws, bottom to top: the map (`imr.viz.map`), the predicted
worlds in blue (opacity and width grow with the world's probability; the focal agent's
endpoints carry the probabilities), the ground-truth future in orange, the observed history in
green (scored agents bold, other moving agents faint), the agents' boxes at ``t = T_h - 1``
(focal in red with a halo, ego ``AV`` in dark grey), a legend and a scale bar, in equal aspect and cropped
around the scored agents (`crop_box`). `scene_figure` makes one such panel, `iterations_figure`
one panel per decoder iteration (same crop), to show the refinement.

Probabilities: ``benchmark="multi"`` reads world ``k`` of every agent with the scene's world
probability; ``"single"`` uses each agent's own mode probabilities.
"""

from __future__ import annotations

import math
from typing import Literal, Sequence

import matplotlib

matplotlib.use("Agg", force=False)  # no display; harmless if a backend is already chosen

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Rectangle
from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

from imr.constants import DYNAMIC_OBJECT_TYPES, SCORED_CATEGORIES, ObjectType
from imr.data.scene import Scene
from imr.inference.predictions import ScenePrediction
from imr.io import atomic_output
from imr.viz.map import draw_map

HISTORY, FUTURE, PREDICTED, FOCAL, EGO, OTHER = "#2ca02c", "#ff7f0e", "#1f5fbf", "#d62728", "#444444", "#8fbf8f"
ROUTE = "#8e44ad"  # synthetic route alternatives (purple: amber dashes are lane marks)
SCORED = SCORED_CATEGORIES
BOX_SIZE = {  # (length, width) in metres of the drawn agent boxes
    int(ObjectType.VEHICLE): (4.6, 1.9), int(ObjectType.BUS): (11.0, 2.6),
    int(ObjectType.PEDESTRIAN): (0.7, 0.7), int(ObjectType.CYCLIST): (1.8, 0.7),
    int(ObjectType.MOTORCYCLIST): (2.0, 0.8),
}
DEFAULT_BOX = (1.0, 1.0)
MARGIN_M = 12.0  # space kept around the scored agents
MIN_SIZE_M = 40.0  # smallest side of the drawn box (scenes with a map)
MIN_SIZE_NO_MAP_M = 8.0  # the same for map-less (pedestrian) scenes
LABEL_SPACING = 0.03  # probability labels closer than this fraction of the box width are merged away
Benchmark = Literal["multi", "single"]


class VizError(ValueError):
    """Predictions that do not fit the scene to draw; the message says what to do."""


def _scored(scene: Scene) -> np.ndarray:
    """Indices of the scene's scored/focal agents with some observed step (all observed agents if none)."""
    ag, H = scene.agents, scene.num_history
    seen = ag.valid[:, :H].any(1)
    idx = np.flatnonzero(np.isin(ag.category, SCORED) & seen)
    return idx if len(idx) else np.flatnonzero(seen)


def check_prediction(scene: Scene, pred: ScenePrediction | None, num_future: int | None = None) -> None:
    """Raise `VizError` unless ``pred`` belongs to ``scene`` (id, tracks, horizon)."""
    if pred is None:
        return
    if pred.scenario_id != scene.scenario_id:
        raise VizError(f"prediction of scenario {pred.scenario_id} given for scene {scene.scenario_id}")
    unknown = sorted(set(map(str, pred.track_id)) - set(map(str, scene.agents.track_id)))
    if unknown:
        raise VizError(f"scenario {scene.scenario_id}: predicted tracks {unknown[:5]} are not in the data; "
                       "draw the predictions with the data they were made for")
    T_f = pred.trajectory.shape[2] if num_future is None else num_future
    if scene.num_future and scene.num_future != T_f:
        raise VizError(f"scenario {scene.scenario_id}: predictions cover {T_f} future steps, the data "
                       f"{scene.num_future}; predict with the dataset's horizon")


def crop_box(scene: Scene, pred: ScenePrediction | None = None, margin: float = MARGIN_M,
             min_size: float | None = None, aspect: float = 1.0, routes: dict | None = None) -> tuple[float, float, float, float]:
    """``(x0, x1, y0, y1)`` around the scored agents' history, ground-truth future and predictions
    (and their synthetic route alternatives ``routes``, track id -> `RouteAlternatives`, if given).

    Padded by ``margin`` metres (a third of it without a map), at least ``min_size`` on its
    shorter side (default `MIN_SIZE_M`, or `MIN_SIZE_NO_MAP_M` for a scene without a map),
    widened to ``aspect`` = width / height.
    """
    if scene.map.num_polygons == 0:
        margin = margin / 3 if margin == MARGIN_M else margin
        min_size = MIN_SIZE_NO_MAP_M if min_size is None else min_size
    min_size = MIN_SIZE_M if min_size is None else min_size
    ag = scene.agents
    idx = _scored(scene)
    pts = [ag.position[idx][ag.valid[idx]]]  # observed and future rows of the scored agents
    if pred is not None:
        mine = np.isin(pred.track_id.astype(str), ag.track_id[idx].astype(str))
        pts.append(pred.trajectory[mine].reshape(-1, 2))
    for tid in ag.track_id[idx] if routes else []:
        if str(tid) in routes:
            pts.append(np.asarray(routes[str(tid)].futures).reshape(-1, 2))
    pts = np.concatenate(pts) if sum(len(p) for p in pts) else ag.position[ag.valid]
    if len(pts) == 0:
        pts = np.zeros((1, 2))
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    centre, size = (lo + hi) / 2, np.maximum(hi - lo, min_size)
    w, h = size
    w, h = max(w, h * aspect), max(h, w / aspect)
    return (float(centre[0] - w / 2), float(centre[0] + w / 2), float(centre[1] - h / 2), float(centre[1] + h / 2))


def _box(ax: Axes, xy: np.ndarray, heading: float, size: tuple[float, float], **style) -> None:
    """An oriented rectangle ``size = (length, width)`` centred on ``xy``."""
    L, W = size
    c, s = math.cos(heading), math.sin(heading)
    corner = xy - np.array([c * L / 2 - s * W / 2, s * L / 2 + c * W / 2])
    ax.add_patch(Rectangle(tuple(corner), L, W, angle=math.degrees(heading), rotation_point="xy", **style))


def _nice_length(width: float) -> float:
    """A round scale-bar length about a fifth of ``width``."""
    target = width / 5
    return float(max(v for v in (1, 2, 5, 10, 20, 25, 50, 100, 200, 500) if v <= max(target, 1)))


def draw_scene(ax: Axes, scene: Scene, pred: ScenePrediction | None = None, benchmark: Benchmark = "multi",
               box: tuple[float, float, float, float] | None = None, agents: Literal["scored", "all"] = "scored",
               title: str | None = None, legend: bool = True, label_probabilities: bool = True,
               routes: dict | None = None) -> tuple[float, float, float, float]:
    """Draw ``scene`` with ``pred`` (its global-frame prediction, or None) on ``ax``; returns the box used.

    ``agents``: draw predictions of the scored/focal agents only (default) or of every predicted agent.
    ``routes``: synthetic route alternatives (``read_sidecar``), drawn dashed in purple: the
    futures the agent would have driven on each open route (probability > 0).
    Layers, bottom to top, each one helper: map, predictions, routes, tracks, focal marker,
    then the frame (crop, scale bar), the legend and the title.
    """
    check_prediction(scene, pred)
    box = crop_box(scene, pred, routes=routes) if box is None else box
    draw_map(ax, scene.map, box)
    scored = set(_scored(scene).tolist())
    if pred is not None:
        _draw_predictions(ax, scene, pred, benchmark, scored if agents == "scored" else None,
                          box if label_probabilities else None)
    _draw_routes(ax, scene, routes or {})
    _draw_tracks(ax, scene, scored)
    _draw_focal_marker(ax, scene, box)
    _frame(ax, box)
    if legend:
        _legend(ax, scene, pred, benchmark, bool(routes))
    if title is not None:
        ax.set_title(title, fontsize=9)
    return box


def _now(scene: Scene) -> np.ndarray:
    """``[A]`` bool: the agent is observed at ``t = T_h - 1`` (its box is drawn)."""
    return scene.agents.valid[:, scene.num_history - 1]


def _draw_predictions(ax: Axes, scene: Scene, pred: ScenePrediction, benchmark: Benchmark, only: set[int] | None,
                      label_box: tuple[float, float, float, float] | None) -> None:
    """Every predicted agent's K trajectories (``only``: scene agent indices to draw, None = all);
    the focal agent's (else the first predicted agent's) endpoints get probability labels
    unless ``label_box`` (the crop, which sets the label spacing) is None."""
    ag, H = scene.agents, scene.num_history
    now = _now(scene)
    prob = pred.world_probability[None].repeat(pred.num_agents, 0) if benchmark == "multi" else pred.mode_probability  # [A_s, K]
    rows = {str(t): i for i, t in enumerate(ag.track_id)}
    for a, tid in enumerate(pred.track_id):
        i = rows[str(tid)]
        if only is not None and i not in only:
            continue
        start = ag.position[i, H - 1] if now[i] else pred.trajectory[a, 0, 0]
        if label_box is not None and (i == scene.focal_index or (scene.focal_index < 0 and a == 0)):
            _label_endpoints(ax, pred.trajectory[a, :, -1], prob[a], label_box)
        _draw_modes(ax, start, pred.trajectory[a], prob[a])


def _label_endpoints(ax: Axes, ends: np.ndarray, prob: np.ndarray, box: tuple[float, float, float, float]) -> None:
    """Probability labels at the endpoints ``ends [K, 2]``, most likely first; a label that would
    cover another (closer than `LABEL_SPACING` of the box width) is left out."""
    labelled: list[np.ndarray] = []
    for k in np.argsort(-prob, kind="stable"):
        end = ends[k]
        if all(np.linalg.norm(end - e) > LABEL_SPACING * (box[1] - box[0]) for e in labelled):
            labelled.append(end)
            ax.annotate(f"{prob[k]:.2f}", end, xytext=(4, 3), textcoords="offset points", fontsize=7,
                        color=PREDICTED, zorder=7, clip_on=True,
                        bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.75))


def _draw_modes(ax: Axes, start: np.ndarray, traj: np.ndarray, prob: np.ndarray) -> None:
    """One agent's K trajectories ``traj [K, T_f, 2]`` from ``start [2]``; opacity and width grow
    with ``prob [K]`` relative to the most likely, which is drawn last (on top)."""
    p = prob / max(prob.max(), 1e-12)  # [K]
    for k in np.argsort(prob, kind="stable"):
        xy = np.vstack([start, traj[k]])  # [T_f + 1, 2]
        ax.plot(xy[:, 0], xy[:, 1], color=PREDICTED, alpha=0.25 + 0.75 * p[k], lw=0.8 + 1.6 * p[k],
                zorder=4, solid_capstyle="round")
        ax.plot(*xy[-1], "o", color=PREDICTED, ms=2.5 + 2.5 * p[k], alpha=0.35 + 0.65 * p[k], zorder=4)


def _draw_routes(ax: Axes, scene: Scene, routes: dict) -> None:
    """The synthetic route alternatives (track id -> `RouteAlternatives`) with probability > 0,
    from the agent's position at ``T_h - 1``, dashed."""
    ag, H = scene.agents, scene.num_history
    now = _now(scene)
    for tid, alt in routes.items():
        rows = np.flatnonzero(ag.track_id.astype(str) == str(tid))
        if not len(rows) or not now[rows[0]]:
            continue
        start = ag.position[rows[0], H - 1]
        for fut, p_r in zip(alt.futures, alt.probabilities):
            if p_r > 0:
                xy = np.vstack([start, fut])
                ax.plot(xy[:, 0], xy[:, 1], color=ROUTE, lw=1.5, ls=(0, (3, 2)), alpha=0.95, zorder=4.6)


def _draw_tracks(ax: Axes, scene: Scene, scored: set[int]) -> None:
    """History of every observed moving or scored agent; ground-truth future of the scored ones;
    boxes at ``T_h - 1``. One agent after the other (the draw order of equal layers)."""
    ag, H = scene.agents, scene.num_history
    now = _now(scene)
    dynamic = np.isin(ag.type, [int(t) for t in DYNAMIC_OBJECT_TYPES])
    for i in range(ag.num_agents):
        hist = ag.valid[i, :H]
        if not hist.any() or not (dynamic[i] or i in scored):
            continue
        main = i in scored
        _draw_history(ax, scene, i, main)
        if main and ag.valid[i, H:].any():
            _draw_future(ax, scene, i)
        if now[i]:
            _draw_box(ax, scene, i, main)


def _draw_history(ax: Axes, scene: Scene, i: int, main: bool) -> None:
    """Agent ``i``'s observed positions: bold (focal red, else green) if ``main``, else faint."""
    ag, H = scene.agents, scene.num_history
    color = FOCAL if i == scene.focal_index else HISTORY
    h = ag.position[i, :H][ag.valid[i, :H]]
    ax.plot(h[:, 0], h[:, 1], color=color if main else OTHER, lw=2.2 if main else 1.0, alpha=1.0 if main else 0.8,
            zorder=5, solid_capstyle="round")


def _draw_future(ax: Axes, scene: Scene, i: int) -> None:
    """Agent ``i``'s valid ground-truth future (joined to ``T_h - 1`` if observed there) and its end star."""
    ag, H = scene.agents, scene.num_history
    fut = ag.valid[i, H:]
    f = np.vstack([ag.position[i, H - 1:H], ag.position[i, H:][fut]]) if _now(scene)[i] else ag.position[i, H:][fut]
    ax.plot(f[:, 0], f[:, 1], color=FUTURE, lw=2.0, zorder=4.5, solid_capstyle="round")
    ax.plot(*f[-1], "*", color=FUTURE, ms=10, mec="black", mew=0.5, zorder=4.5)


def _draw_box(ax: Axes, scene: Scene, i: int, main: bool) -> None:
    """Agent ``i``'s box at ``T_h - 1``, sized by its type: focal red, ego dark grey, others green."""
    ag, H = scene.agents, scene.num_history
    size = BOX_SIZE.get(int(ag.type[i]), DEFAULT_BOX)
    face = FOCAL if i == scene.focal_index else EGO if i == scene.av_index else (HISTORY if main else "#b8d8b8")
    _box(ax, ag.position[i, H - 1], float(ag.heading[i, H - 1]), size, facecolor=face, edgecolor="black",
         lw=0.6, zorder=3, alpha=0.8)


def _draw_focal_marker(ax: Axes, scene: Scene, box: tuple[float, float, float, float]) -> None:
    """A halo and a ``focal`` label on the focal agent at ``T_h - 1`` (its box can hide under lines)."""
    ag, f_i = scene.agents, scene.focal_index
    if not (0 <= f_i < ag.num_agents and _now(scene)[f_i]):
        return
    xy = ag.position[f_i, scene.num_history - 1]
    ax.add_patch(Circle(tuple(xy), 0.025 * (box[1] - box[0]), facecolor="none", edgecolor=FOCAL, lw=1.6, zorder=6))
    ax.annotate("focal", xy, xytext=(-10, 10), textcoords="offset points", fontsize=8,
                color=FOCAL, weight="bold", zorder=7, ha="right", clip_on=True,
                bbox=dict(boxstyle="round,pad=0.15", fc="white", ec=FOCAL, lw=0.6, alpha=0.85))


def _frame(ax: Axes, box: tuple[float, float, float, float]) -> None:
    """Crop to ``box`` in equal aspect, no ticks, white background, and a scale bar."""
    x0, x1, y0, y1 = box
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_facecolor("white")
    bar = _nice_length(x1 - x0)
    ax.add_artist(AnchoredSizeBar(ax.transData, bar, f"{bar:g} m", "lower left", pad=0.5, sep=3, frameon=True,
                                  size_vertical=(y1 - y0) / 250, fontproperties={"size": 8}))


def _legend(ax: Axes, scene: Scene, pred: ScenePrediction | None, benchmark: Benchmark, routes: bool) -> None:
    """A legend with an entry for each kind of thing drawn."""
    handles = [
        Line2D([], [], color=HISTORY, lw=2.2, label="history (scored)"),
        Line2D([], [], color=OTHER, lw=1.0, label="history (others)"),
    ]
    if scene.num_future > 0:
        handles.append(Line2D([], [], color=FUTURE, lw=2.0, marker="*", ms=8, mec="black", mew=0.5, label="ground truth"))
    if routes:
        handles.append(Line2D([], [], color=ROUTE, lw=1.4, ls=(0, (3, 2)), label="possible routes"))
    if pred is not None:
        handles.append(Line2D([], [], color=PREDICTED, lw=2.0, marker="o", ms=4,
                              label="predicted worlds" if benchmark == "multi" else "predicted modes"))
    if scene.focal_index >= 0:
        handles.append(Line2D([], [], color=FOCAL, lw=2.2, marker="s", mec="black", mew=0.5, ms=6, label="focal agent"))
    if scene.av_index >= 0 and _now(scene)[scene.av_index]:
        handles.append(Patch(facecolor=EGO, edgecolor="black", label="ego (AV)"))
    ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.85)


def _title(scene: Scene, pred: ScenePrediction | None, extra: str = "") -> str:
    head = f"{scene.scenario_id} ({scene.city})"
    if pred is None:
        return head + extra
    n = pred.num_agents
    return f"{head}\nK={pred.trajectory.shape[1]}, {n} predicted agent{'s' if n != 1 else ''}{extra}"


def scene_figure(scene: Scene, pred: ScenePrediction | None = None, benchmark: Benchmark = "multi",
                 size_in: float = 8.0, **kwargs) -> Figure:
    """One panel: `draw_scene` (``kwargs`` go to it) on a square figure with a title."""
    fig = Figure(figsize=(size_in, size_in), layout="constrained")
    ax = fig.add_subplot()
    draw_scene(ax, scene, pred, benchmark, title=_title(scene, pred), **kwargs)
    return fig


def iterations_figure(scene: Scene, preds: Sequence[ScenePrediction], iterations: Sequence[int],
                      benchmark: Benchmark = "multi", panel_in: float = 5.0, **kwargs) -> Figure:
    """One panel per decoder iteration (``preds[i]`` from iteration ``iterations[i]``), same crop."""
    if not preds:
        raise VizError(f"scenario {scene.scenario_id}: no per-iteration predictions to draw")
    n = len(preds)
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig = Figure(figsize=(panel_in * cols, panel_in * rows + 0.4), layout="constrained")
    box = crop_box(scene, preds[-1], routes=kwargs.get("routes"))
    for j, (pred, it) in enumerate(zip(preds, iterations)):
        ax = fig.add_subplot(rows, cols, j + 1)
        draw_scene(ax, scene, pred, benchmark, box=box, title=f"iteration {it + 1} of {n}", legend=j == 0, **kwargs)
    fig.suptitle(f"{scene.scenario_id} ({scene.city}): decoder refinement", fontsize=10)
    return fig


def save_figure(fig: Figure, path, dpi: int = 130) -> None:
    """Write ``fig`` as PNG at ``path`` atomically (temp file in the same folder, then replace)."""
    with atomic_output(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
