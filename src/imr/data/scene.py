"""`Scene`: one scenario in plain numpy, in the global city frame (no torch).

Every reader (AV2, synthetic world, ETH/UCY) produces this type, the cache stores it, and
`collate` turns a list of them into a `Batch`. ``T`` is every timestep of the source
(110 on AV2 train/val, 50 on the AV2 test split, 20 on ETH/UCY); rows at or after
``num_history`` are targets only and never feed the model's inputs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class SceneError(ValueError):
    """A scenario that cannot be turned into a Scene; the message names the file and problem."""


@dataclass
class Agents:
    """Tracks of a scene. ``A`` tracks, ``T`` timesteps."""

    track_id: np.ndarray  # [A] str (object dtype)
    type: np.ndarray  # [A] int64, `constants.ObjectType`
    category: np.ndarray  # [A] int64, `constants.TrackCategory`
    position: np.ndarray  # [A, T, 2] float64, metres, global frame (0 where invalid)
    heading: np.ndarray  # [A, T] float64, radians (0 where invalid)
    velocity: np.ndarray  # [A, T, 2] float64, m/s (0 where invalid)
    valid: np.ndarray  # [A, T] bool

    @property
    def num_agents(self) -> int:
        return int(self.track_id.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.valid.shape[1])


@dataclass
class MapFeatures:
    """Vectorised map. ``P`` polygons, ``N`` point vectors in all (sorted by polygon).

    Polygons: one per lane segment, two per pedestrian crossing (one per direction).
    Points: for each polygon the vectors of its left boundary, right boundary and
    centreline (crosswalks: their two edges and the centre line between them); a vector
    starts at ``point_position`` and has ``point_orientation`` / ``point_magnitude``.
    """

    polygon_id: np.ndarray  # [P] int64, map element id (crosswalks appear twice)
    polygon_position: np.ndarray  # [P, 2] float64, start point of the centreline
    polygon_orientation: np.ndarray  # [P] float64, heading of the first centreline vector
    polygon_type: np.ndarray  # [P] int64, `constants.PolygonType`
    polygon_is_intersection: np.ndarray  # [P] int64, `constants.IntersectionFlag`
    point_position: np.ndarray  # [N, 2] float64
    point_orientation: np.ndarray  # [N] float64
    point_magnitude: np.ndarray  # [N] float64
    point_type: np.ndarray  # [N] int64, `constants.PointType`
    point_side: np.ndarray  # [N] int64, `constants.PointSide`
    point_polygon: np.ndarray  # [N] int64, index of the owning polygon (non-decreasing)
    edge_index: np.ndarray  # [2, M] int64, lane-graph edges (src polygon i, dst polygon j)
    edge_type: np.ndarray  # [M] int64, `constants.PolygonRelation` of j seen from i
    drivable_areas: list[np.ndarray] = field(default_factory=list)  # each [n, 2], closed, for drawing

    @property
    def num_polygons(self) -> int:
        return int(self.polygon_position.shape[0])

    @staticmethod
    def empty() -> "MapFeatures":
        """A map with no polygons (ETH/UCY)."""
        f8, i8 = np.float64, np.int64
        return MapFeatures(
            polygon_id=np.zeros(0, i8),
            polygon_position=np.zeros((0, 2), f8),
            polygon_orientation=np.zeros(0, f8),
            polygon_type=np.zeros(0, i8),
            polygon_is_intersection=np.zeros(0, i8),
            point_position=np.zeros((0, 2), f8),
            point_orientation=np.zeros(0, f8),
            point_magnitude=np.zeros(0, f8),
            point_type=np.zeros(0, i8),
            point_side=np.zeros(0, i8),
            point_polygon=np.zeros(0, i8),
            edge_index=np.zeros((2, 0), i8),
            edge_type=np.zeros(0, i8),
        )


@dataclass
class Scene:
    """One scenario: agents and map in the global city frame."""

    scenario_id: str
    city: str
    agents: Agents
    map: MapFeatures
    focal_index: int  # index into agents of the focal track (-1 if none, e.g. ETH/UCY)
    av_index: int  # index of the ego track "AV" (-1 if none)
    num_history: int  # observed steps (50 on AV2, 8 on ETH/UCY)
    freq_hz: float = 10.0

    @property
    def num_future(self) -> int:
        """Target steps the source defines beyond the history (0 on the AV2 test split)."""
        return self.agents.num_steps - self.num_history
