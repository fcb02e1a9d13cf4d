"""Reflection augmentation: `mirror_scene`, and the sampler and loader that draw it (data.mirror)."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
import torch

from imr.constants import PointSide, PointType, PolygonRelation, PolygonType
from imr.data.dataset import SceneDataset, collate
from imr.data.mirror import mirror_scene
from imr.data.scene import Scene
from imr.training.datamodule import EpochSampler, SceneDataModule
from imr.training.run_config import DataConfig

FLIP = np.array([1.0, -1.0])


@pytest.fixture(scope="module")
def av2_scene(av2_dirs: list[Path]) -> Scene:
    from imr.data.av2 import read_scenario

    if not av2_dirs:
        pytest.skip("no AV2 scenarios in the shared data")
    return read_scenario(av2_dirs[0])


def _arrays(s: Scene) -> dict[str, np.ndarray]:
    out = {f"agents.{f.name}": getattr(s.agents, f.name) for f in fields(s.agents)}
    out.update({f"map.{f.name}": getattr(s.map, f.name) for f in fields(s.map) if f.name != "drivable_areas"})
    return out


def test_mirroring_twice_gives_the_scene_back_and_once_flips_y(av2_scene: Scene):
    m = mirror_scene(av2_scene)
    back = mirror_scene(m)
    for name, x in _arrays(av2_scene).items():
        assert np.array_equal(_arrays(back)[name], x), name
    assert all(np.array_equal(a, b) for a, b in zip(back.map.drivable_areas, av2_scene.map.drivable_areas))
    ag = av2_scene.agents
    assert np.array_equal(m.agents.position, ag.position * FLIP) and np.array_equal(m.agents.heading, -ag.heading)
    assert np.array_equal(m.agents.velocity[..., 1], -ag.velocity[..., 1])
    assert np.array_equal(m.map.point_orientation, -av2_scene.map.point_orientation)
    assert m.scenario_id == av2_scene.scenario_id and m.focal_index == av2_scene.focal_index
    # the input is left as it was
    assert not np.shares_memory(m.agents.position, ag.position)


def _left_of(direction: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Whether ``offset [n, 2]`` points to the left of unit ``direction [n, 2]`` (cross product > 0)."""
    return direction[:, 0] * offset[:, 1] - direction[:, 1] * offset[:, 0] > 0


def _left_boundaries_on_the_left(s: Scene) -> float:
    """Share of lanes whose left boundary starts left of the centreline's start vector."""
    mp = s.map
    lanes = np.flatnonzero(mp.polygon_type != PolygonType.PEDESTRIAN)
    direction = np.stack([np.cos(mp.polygon_orientation), np.sin(mp.polygon_orientation)], -1)  # [P, 2]
    hits = []
    for p in lanes:
        left = mp.point_position[(mp.point_polygon == p) & (mp.point_side == PointSide.LEFT)]
        if len(left):
            hits.append(_left_of(direction[p][None], left[:1] - mp.polygon_position[p])[0])
    assert len(hits) > 10
    return float(np.mean(hits))


def _left_neighbours_on_the_left(s: Scene) -> float:
    mp = s.map
    pairs = mp.edge_index[:, mp.edge_type == PolygonRelation.LEFT]  # [2, M] (i, j): j is i's left neighbour
    assert pairs.shape[1] > 3
    direction = np.stack([np.cos(mp.polygon_orientation), np.sin(mp.polygon_orientation)], -1)
    centre = np.stack([mp.point_position[(mp.point_polygon == p) & (mp.point_side == PointSide.CENTER)].mean(0)
                       for p in range(mp.num_polygons)])  # [P, 2]
    return float(_left_of(direction[pairs[0]], centre[pairs[1]] - centre[pairs[0]]).mean())


def test_left_stays_left_in_the_mirror_image(av2_scene: Scene):
    # geometry, not labels: what is called left must lie on the left, before and after
    m = mirror_scene(av2_scene)
    assert _left_boundaries_on_the_left(av2_scene) > 0.99 and _left_boundaries_on_the_left(m) > 0.99
    assert _left_neighbours_on_the_left(av2_scene) > 0.99 and _left_neighbours_on_the_left(m) > 0.99
    # (without the swap the mirror image's LEFT points are the old left boundary, now on the right)
    assert np.array_equal(m.map.point_side == PointSide.LEFT, av2_scene.map.point_side == PointSide.RIGHT)


def test_asymmetric_lane_marks_swap_and_symmetric_ones_stay():
    from imr.data.scene import Agents, MapFeatures

    types = np.array([PointType.DASH_SOLID_YELLOW, PointType.SOLID_DASH_YELLOW, PointType.DASH_SOLID_WHITE,
                      PointType.SOLID_DASH_WHITE, PointType.DOUBLE_SOLID_YELLOW, PointType.CENTERLINE], np.int64)
    empty = MapFeatures.empty()
    n = len(types)
    mp = MapFeatures(**{**{f.name: getattr(empty, f.name) for f in fields(empty)}, "point_type": types,
                        "point_position": np.zeros((n, 2)), "point_orientation": np.zeros(n),
                        "point_magnitude": np.ones(n), "point_side": np.full(n, int(PointSide.LEFT)),
                        "point_polygon": np.zeros(n, np.int64)})
    agents = Agents(np.array(["a"], object), np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros((1, 2, 2)),
                    np.zeros((1, 2)), np.zeros((1, 2, 2)), np.ones((1, 2), bool))
    m = mirror_scene(Scene("s", "c", agents, mp, -1, -1, 1))
    assert m.map.point_type.tolist() == [PointType.SOLID_DASH_YELLOW, PointType.DASH_SOLID_YELLOW,
                                         PointType.SOLID_DASH_WHITE, PointType.DASH_SOLID_WHITE,
                                         PointType.DOUBLE_SOLID_YELLOW, PointType.CENTERLINE]
    assert (m.map.point_side == PointSide.RIGHT).all()


def test_mirror_image_in_the_agent_frame_is_the_targets_reflected(shared_data: Path):
    from imr.data import eth_ucy

    scenes = eth_ucy.read_split(shared_data / "eth_ucy", "zara1", "test")[:8]
    b, bm = collate(scenes), collate([mirror_scene(s) for s in scenes])
    flip = torch.tensor([1.0, -1.0])
    # each agent's frame is reflected with it, so its future is its old future with y negated
    torch.testing.assert_close(bm.target, b.target * flip, atol=1e-5, rtol=0)
    torch.testing.assert_close(bm.agent_position, b.agent_position * flip, atol=1e-5, rtol=0)
    torch.testing.assert_close(bm.origin, b.origin * flip.double())
    for name in ("target_valid", "agent_valid", "predict_mask", "score_mask"):
        assert torch.equal(getattr(bm, name), getattr(b, name)), name


def test_sampler_mirrors_half_the_scenes_in_the_same_order():
    plain = EpochSampler(200, shuffle=True, seed=5)
    mirrored = EpochSampler(200, shuffle=True, seed=5, mirror=True)
    for epoch in (0, 1):
        plain.set_epoch(epoch), mirrored.set_epoch(epoch)
        order = mirrored.indices()
        assert [i % 200 for i in order] == plain.indices()  # the shuffle is the one without mirror
        assert max(order) < 400 and 70 < sum(i >= 200 for i in order) < 130
    again = EpochSampler(200, shuffle=True, seed=5, mirror=True)
    again.set_epoch(1)
    assert again.indices() == mirrored.indices()  # a function of (seed, epoch): survives a resume
    again.set_epoch(2)
    assert [i >= 200 for i in again.indices()] != [i >= 200 for i in mirrored.indices()]


def test_loader_mirrors_training_scenes_only(shared_data: Path):
    from imr.data import eth_ucy

    scenes = eth_ucy.read_split(shared_data / "eth_ucy", "zara1", "val")[:12]
    dm = SceneDataModule(DataConfig(source="eth_ucy", batch_size=4, val_batch_size=4, num_workers=0, mirror=True),
                         seed=0)
    dm.train_scenes = dm.val_scenes = scenes
    ds = SceneDataset(scenes)
    loader = dm.train_dataloader()
    order = loader.sampler.indices()
    assert {i >= len(scenes) for i in order} == {True, False}  # both forms are drawn
    for batch, idx in zip(loader, np.array_split(order, 3)):
        torch.testing.assert_close(batch.agent_position, collate([ds[int(i)] for i in idx]).agent_position)
    for batch, want in zip(dm.val_dataloader(), (collate(scenes[i:i + 4]) for i in range(0, 12, 4))):
        torch.testing.assert_close(batch.agent_position, want.agent_position)
