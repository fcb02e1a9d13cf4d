"""`reverse_scene`: an ETH/UCY window played backwards (training augmentation, ``data.reverse``).

A pedestrian's path walked the other way is as plausible as the path itself: with no map, no
lanes and no traffic rules, the backward window is another sample of the same world. It shows the
model each training path from its other end: the reversed window's 8 observed steps are the
original's last 8 and its 12 future steps the original's first 12, each latest first. Drawn
with probability 1/2 per training window by `imr.training.datamodule.EpochSampler`, like
``data.mirror``, and combinable with it.

Velocities stay the causal backward differences of the reversed positions: the original's
``v_t = (x_t - x_{t-1}) / dt_t`` give ``v'_t = -v_{T-t}`` for ``t >= 1`` and ``v'_0 = v'_1``
(`imr.data.eth_ucy.motion`'s rule, the time steps reversed with the rows). Headings are
recomputed from them by `imr.data.eth_ucy.causal_heading`, so reversing twice gives back an
ETH/UCY window exactly.

Only map-free windows whose every track is valid at every step (ETH/UCY's, by their
protocol): a vehicle driven backwards against its lane is not a plausible scene, and a track
that starts mid-window would end mid-window.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from imr.data.eth_ucy import causal_heading
from imr.data.scene import Scene, SceneError


def reverse_scene(scene: Scene) -> Scene:
    """``scene`` with time reversed (a new Scene; ``scene`` is unchanged). SceneError for a scene
    with a map or with a track not valid at every step."""
    ag = scene.agents
    if scene.map.num_polygons > 0:
        raise SceneError(f"scenario {scene.scenario_id}: time reversal (data.reverse) is for map-free "
                         f"windows (ETH/UCY); this one has {scene.map.num_polygons} map polygons")
    if not ag.valid.all():
        raise SceneError(f"scenario {scene.scenario_id}: time reversal (data.reverse) needs every track "
                         f"valid at every step; {int((~ag.valid).sum())} rows are not")
    vel = np.empty_like(ag.velocity)  # [A, T, 2]
    vel[:, 1:] = -ag.velocity[:, :0:-1] + 0.0  # v'_t = -v_{T-t}, t >= 1; + 0.0 turns -0.0 into 0.0
    vel[:, 0] = vel[:, 1]
    agents = dataclasses.replace(ag, position=ag.position[:, ::-1].copy(), velocity=vel,
                                 heading=causal_heading(vel))
    return dataclasses.replace(scene, agents=agents)
