"""Step counts, type vocabularies and categories, written once.

The vocabularies follow the official Argoverse 2 API (``av2.datasets.motion_forecasting.
data_schema`` and ``av2.map.lane_segment``) so that an index here means the same thing
everywhere in the project (reader, synthetic world, model embeddings, submission).
"""

from __future__ import annotations

import enum

# --- Argoverse 2 motion forecasting -------------------------------------------------------
AV2_FREQ_HZ = 10
AV2_NUM_HISTORY = 50  # observed steps: timestep 0..49
AV2_NUM_FUTURE = 60  # steps to predict: 50..109
AV2_NUM_STEPS = AV2_NUM_HISTORY + AV2_NUM_FUTURE
AV2_MAX_WORLDS = 6  # the leaderboard accepts at most 6 predictions
NUM_KINEMATIC_ANCHORS = 20  # (speed, turn) hypotheses in imr.model.anchors: the most worlds it serves
AV2_MISS_THRESHOLD_M = 2.0  # FDE above which a prediction is a miss
AV2_COLLISION_THRESHOLD_M = 1.0  # two actors closer than this at one step collide
AV_TRACK_ID = "AV"

# --- ETH/UCY (standard protocol) ---------------------------------------------------------
ETH_UCY_FREQ_HZ = 2.5
ETH_UCY_NUM_HISTORY = 8
ETH_UCY_NUM_FUTURE = 12
ETH_UCY_FRAME_STEP = 10  # frame ids advance by 10 per 0.4 s


class ObjectType(enum.IntEnum):
    """AV2 object types, in the order of ``av2``'s ``ObjectType``."""

    VEHICLE = 0
    PEDESTRIAN = 1
    MOTORCYCLIST = 2
    CYCLIST = 3
    BUS = 4
    STATIC = 5
    BACKGROUND = 6
    CONSTRUCTION = 7
    RIDERLESS_BICYCLE = 8
    UNKNOWN = 9

    @property
    def av2_name(self) -> str:
        """The string used in AV2 parquet files (``object_type`` column)."""
        return self.name.lower()


OBJECT_TYPE_BY_NAME: dict[str, int] = {t.av2_name: int(t) for t in ObjectType}
# Types that move on their own; the rest are static clutter in AV2.
DYNAMIC_OBJECT_TYPES = (
    ObjectType.VEHICLE,
    ObjectType.PEDESTRIAN,
    ObjectType.MOTORCYCLIST,
    ObjectType.CYCLIST,
    ObjectType.BUS,
)


class TrackCategory(enum.IntEnum):
    """AV2 track categories (``object_category`` column)."""

    TRACK_FRAGMENT = 0
    UNSCORED_TRACK = 1
    SCORED_TRACK = 2
    FOCAL_TRACK = 3


SCORED_CATEGORIES: tuple[int, ...] = (int(TrackCategory.SCORED_TRACK), int(TrackCategory.FOCAL_TRACK))
"""The categories the benchmarks score (AV2 multi-agent: scored + focal tracks); the one
definition every module uses (``np.isin(category, SCORED_CATEGORIES)``)."""


class PolygonType(enum.IntEnum):
    """Map polygon types: the three AV2 lane types plus pedestrian crossings."""

    VEHICLE = 0
    BIKE = 1
    BUS = 2
    PEDESTRIAN = 3


LANE_TYPE_BY_NAME: dict[str, int] = {"VEHICLE": 0, "BIKE": 1, "BUS": 2}


class IntersectionFlag(enum.IntEnum):
    """Whether a polygon lies in an intersection (crosswalks: unknown)."""

    TRUE = 0
    FALSE = 1
    UNKNOWN = 2


class PointType(enum.IntEnum):
    """Type of a map point vector: the AV2 lane mark types, then centreline and crosswalk."""

    DASH_SOLID_YELLOW = 0
    DASH_SOLID_WHITE = 1
    DASHED_WHITE = 2
    DASHED_YELLOW = 3
    DOUBLE_SOLID_YELLOW = 4
    DOUBLE_SOLID_WHITE = 5
    DOUBLE_DASH_YELLOW = 6
    DOUBLE_DASH_WHITE = 7
    SOLID_YELLOW = 8
    SOLID_WHITE = 9
    SOLID_DASH_WHITE = 10
    SOLID_DASH_YELLOW = 11
    SOLID_BLUE = 12
    NONE = 13
    UNKNOWN = 14
    CROSSWALK = 15
    CENTERLINE = 16


MARK_TYPE_BY_NAME: dict[str, int] = {t.name: int(t) for t in PointType if t <= PointType.UNKNOWN}


class PointSide(enum.IntEnum):
    """Which polyline of a polygon a point vector belongs to."""

    LEFT = 0
    RIGHT = 1
    CENTER = 2


class PolygonRelation(enum.IntEnum):
    """Lane-graph relation of polygon j to polygon i (``polygon_relation[i, j]``)."""

    NONE = 0
    PREDECESSOR = 1
    SUCCESSOR = 2
    LEFT = 3
    RIGHT = 4


NUM_OBJECT_TYPES = len(ObjectType)
NUM_TRACK_CATEGORIES = len(TrackCategory)
NUM_POLYGON_TYPES = len(PolygonType)
NUM_POINT_TYPES = len(PointType)
NUM_POINT_SIDES = len(PointSide)
NUM_POLYGON_RELATIONS = len(PolygonRelation)
