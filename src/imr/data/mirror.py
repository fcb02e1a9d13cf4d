"""`mirror_scene`: a `Scene` reflected across the city frame's x-axis (training augmentation).

The encoder is invariant to moving and rotating a scene (tests/test_model.py), so rotation
augmentation adds nothing; it is not invariant to a reflection, whose relative angles change
sign. Reflecting a training scene with probability 1/2 (``data.mirror``, drawn by
`imr.training.datamodule.EpochSampler`) shows the model the mirror image of every motion it
sees. The axis does not matter: any other reflection is this one followed by a rotation and a
shift, which the encoder does not see.

Everything chiral is mapped to its mirror image: ``y -> -y`` for positions and velocities,
``angle -> -angle`` for headings and orientations, left and right swapped in the point sides, the
lane-graph neighbours and the asymmetric lane marks (``DASH_SOLID`` means dashed on the left,
solid on the right). On a right-hand-traffic map (AV2) the mirror image is a left-hand-traffic
map; that is why ``data.mirror`` is off by default.

At test time, ``imr.inference.predict.predict(..., mirror=True)`` predicts on the mirror images
and reflects the trajectories back (`imr.inference.predictions.mirror_predictions`): a second
view of each scene, merged with the plain one by `imr.inference.ensemble`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from imr.constants import PointSide, PointType, PolygonRelation
from imr.data.scene import Scene

FLIP_Y = np.array([1.0, -1.0])
"""``xy * FLIP_Y`` is the mirror image of points ``xy [..., 2]`` (its own inverse)."""


def _swap(values: np.ndarray, pairs: tuple[tuple[int, int], ...]) -> np.ndarray:
    """``values`` with each pair ``(a, b)`` exchanged (a new array; other values as they were)."""
    out = values.copy()
    for a, b in pairs:
        out[values == a] = b
        out[values == b] = a
    return out


POINT_SIDE_PAIRS = ((int(PointSide.LEFT), int(PointSide.RIGHT)),)
RELATION_PAIRS = ((int(PolygonRelation.LEFT), int(PolygonRelation.RIGHT)),)
MARK_PAIRS = (
    (int(PointType.DASH_SOLID_YELLOW), int(PointType.SOLID_DASH_YELLOW)),
    (int(PointType.DASH_SOLID_WHITE), int(PointType.SOLID_DASH_WHITE)),
)
"""The lane marks that differ from their mirror image (the others are symmetric)."""


def mirror_scene(scene: Scene) -> Scene:
    """``scene`` reflected across the x-axis of its city frame (a new Scene; ``scene`` is unchanged).

    Invalid rows stay zero; ids, types, categories, masks and the lane graph's edges stay as
    they are. Angles are negated, not re-wrapped (a heading of -pi becomes pi; every consumer
    reads angles through cos and sin), so mirroring twice gives back ``scene`` exactly.
    """
    ag, m = scene.agents, scene.map
    agents = dataclasses.replace(ag, position=ag.position * FLIP_Y, heading=-ag.heading,  # [A, T, 2], [A, T]
                                 velocity=ag.velocity * FLIP_Y)
    new_map = dataclasses.replace(
        m,
        polygon_position=m.polygon_position * FLIP_Y,  # [P, 2]
        polygon_orientation=-m.polygon_orientation,  # [P]
        point_position=m.point_position * FLIP_Y,  # [N, 2]
        point_orientation=-m.point_orientation,  # [N]
        point_type=_swap(m.point_type, MARK_PAIRS),
        point_side=_swap(m.point_side, POINT_SIDE_PAIRS),
        edge_type=_swap(m.edge_type, RELATION_PAIRS),
        drivable_areas=[a * FLIP_Y for a in m.drivable_areas],
    )
    return dataclasses.replace(scene, agents=agents, map=new_map)
