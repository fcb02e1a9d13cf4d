"""Drawing the vector map of a `Scene` on a matplotlib axis (used by `imr.viz.scene`).

Layers, bottom to top: drivable areas (light grey fill), pedestrian crossings (hatched),
centrelines (faint dotted), lane boundaries styled by their AV2 mark type: yellow marks in
amber, white marks in mid grey (white would vanish on the light background), blue in blue;
dashed marks dashed, double marks thicker, virtual boundaries (NONE / UNKNOWN) thin and faint.
Only map elements that touch the drawn box are added.
"""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.patches import Polygon

from imr.constants import PointSide, PointType, PolygonType
from imr.data.scene import MapFeatures

DRIVABLE_COLOR = "#e9e9eb"
CROSSWALK_COLOR = "#9a9a9a"
CENTERLINE_COLOR = "#b9b9c4"
YELLOW, WHITE, BLUE, VIRTUAL = "#d89b00", "#7a7a7a", "#3b6fd1", "#c9c9c9"

# mark type -> (colour, linestyle, linewidth); types not listed are drawn as VIRTUAL
_P = PointType
MARK_STYLE: dict[int, tuple[str, object, float]] = {
    _P.SOLID_YELLOW: (YELLOW, "-", 1.2),
    _P.DASHED_YELLOW: (YELLOW, (0, (4, 4)), 1.2),
    _P.DOUBLE_SOLID_YELLOW: (YELLOW, "-", 2.2),
    _P.DOUBLE_DASH_YELLOW: (YELLOW, (0, (4, 4)), 2.2),
    _P.DASH_SOLID_YELLOW: (YELLOW, (0, (6, 2)), 2.0),
    _P.SOLID_DASH_YELLOW: (YELLOW, (0, (6, 2)), 2.0),
    _P.SOLID_WHITE: (WHITE, "-", 1.0),
    _P.DASHED_WHITE: (WHITE, (0, (4, 4)), 1.0),
    _P.DOUBLE_SOLID_WHITE: (WHITE, "-", 1.9),
    _P.DOUBLE_DASH_WHITE: (WHITE, (0, (4, 4)), 1.9),
    _P.DASH_SOLID_WHITE: (WHITE, (0, (6, 2)), 1.7),
    _P.SOLID_DASH_WHITE: (WHITE, (0, (6, 2)), 1.7),
    _P.SOLID_BLUE: (BLUE, "-", 1.0),
}
VIRTUAL_STYLE = (VIRTUAL, "-", 0.6)


def polylines(m: MapFeatures) -> list[tuple[int, int, int, np.ndarray]]:
    """The map's polylines as ``(polygon, side, point_type, xy [n + 1, 2])``.

    A polyline is the run of point vectors of one (polygon, side): their start points plus the
    end of the last vector (start + magnitude * direction). ``point_type`` is its first vector's.
    """
    if m.point_position.shape[0] == 0:
        return []
    key = m.point_polygon * len(PointSide) + m.point_side  # [N]
    order = np.argsort(key, kind="stable")
    bounds = np.flatnonzero(np.diff(key[order])) + 1
    out = []
    for rows in np.split(order, bounds):
        start = m.point_position[rows]  # [n, 2]
        last = rows[-1]
        end = m.point_position[last] + m.point_magnitude[last] * np.array(
            [np.cos(m.point_orientation[last]), np.sin(m.point_orientation[last])]
        )
        out.append((int(m.point_polygon[rows[0]]), int(m.point_side[rows[0]]), int(m.point_type[rows[0]]), np.vstack([start, end])))
    return out


def _touches(xy: np.ndarray, box: tuple[float, float, float, float]) -> bool:
    x0, x1, y0, y1 = box
    return bool(xy[:, 0].max() >= x0 and xy[:, 0].min() <= x1 and xy[:, 1].max() >= y0 and xy[:, 1].min() <= y1)


def _shoelace(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def crosswalk_outline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """``[4+, 2]`` outline of a crossing from its two edges, in whichever order is not self-crossing."""
    a, b = np.vstack([left, right[::-1]]), np.vstack([left, right])
    return a if _shoelace(a) >= _shoelace(b) else b


def draw_map(ax: Axes, m: MapFeatures, box: tuple[float, float, float, float] | None = None) -> None:
    """Draw ``m`` on ``ax``: drivable areas, crossings, centrelines and styled lane boundaries."""
    keep = (lambda xy: True) if box is None else (lambda xy: _touches(xy, box))
    areas = [Polygon(a, closed=True) for a in m.drivable_areas if len(a) >= 3 and keep(a)]
    if areas:
        ax.add_collection(PatchCollection(areas, facecolor=DRIVABLE_COLOR, edgecolor="none", zorder=0))
    lines = polylines(m)
    crossing = np.asarray(m.polygon_type) == int(PolygonType.PEDESTRIAN)  # [P]
    edges: dict[int, dict[int, np.ndarray]] = {}
    centre, by_style = [], {}
    for poly, side, ptype, xy in lines:
        if not keep(xy):
            continue
        if crossing[poly]:
            if side != PointSide.CENTER:
                edges.setdefault(int(m.polygon_id[poly]), {})[side] = xy  # the two directions share an id
            continue
        if side == PointSide.CENTER:
            centre.append(xy)
        else:
            by_style.setdefault(MARK_STYLE.get(ptype, VIRTUAL_STYLE), []).append(xy)
    walks = [Polygon(crosswalk_outline(e[PointSide.LEFT], e[PointSide.RIGHT]), closed=True)
             for e in edges.values() if len(e) == 2]
    if walks:
        ax.add_collection(PatchCollection(walks, facecolor="none", edgecolor=CROSSWALK_COLOR,
                                          hatch="////", linewidth=0.6, zorder=1))
    if centre:
        ax.add_collection(LineCollection(centre, colors=CENTERLINE_COLOR, linestyles=(0, (1, 2.5)),
                                         linewidths=0.6, zorder=1))
    for (color, style, width), segs in sorted(by_style.items(), key=lambda kv: kv[0][2]):
        ax.add_collection(LineCollection(segs, colors=color, linestyles=style, linewidths=width, zorder=2,
                                         capstyle="butt"))
