"""Lane-graph hypotheses (`imr.model.lanes`) on a hand-made fork: a lane that splits into a
straight lane and a left-turn arc of radius 15 m followed by a lane north."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from batch_factory import transform_batch
from imr.constants import AV2_NUM_HISTORY, ObjectType, PointSide, PointType, PolygonRelation, PolygonType, TrackCategory
from imr.data.dataset import collate
from imr.data.scene import Agents, MapFeatures, Scene
from imr.inference.baselines import Baseline
from imr.model.anchors import anchor_trajectories
from imr.model.lanes import PROFILES, LaneCache, arc_lengths, lane_hypotheses

T_F = 60
DT = 0.1
RADIUS = 15.0


def _lines() -> list[np.ndarray]:
    approach = np.stack([np.linspace(0.0, 20.0, 11), np.zeros(11)], -1)
    straight = np.stack([np.linspace(20.0, 100.0, 21), np.zeros(21)], -1)
    phi = np.linspace(0.0, math.pi / 2, 31)
    left = np.stack([20.0 + RADIUS * np.sin(phi), RADIUS * (1 - np.cos(phi))], -1)
    north = np.stack([np.full(21, 20.0 + RADIUS), np.linspace(RADIUS, RADIUS + 60.0, 21)], -1)
    return [approach, straight, left, north]


def _map() -> MapFeatures:
    pos, ori, mag, owner = [], [], [], []
    for p, line in enumerate(_lines()):
        d = np.diff(line, axis=0)
        pos.append(line[:-1]), ori.append(np.arctan2(d[:, 1], d[:, 0])), mag.append(np.hypot(*d.T))
        owner.append(np.full(len(d), p))
    n = sum(len(o) for o in owner)
    edges = np.array([[0, 0, 1, 2, 2], [1, 2, 0, 0, 3]])
    kinds = [PolygonRelation.SUCCESSOR, PolygonRelation.SUCCESSOR, PolygonRelation.PREDECESSOR,
             PolygonRelation.PREDECESSOR, PolygonRelation.SUCCESSOR]
    return MapFeatures(
        polygon_id=np.arange(4), polygon_position=np.stack([ln[0] for ln in _lines()]),
        polygon_orientation=np.zeros(4), polygon_type=np.full(4, int(PolygonType.VEHICLE)),
        polygon_is_intersection=np.zeros(4, np.int64),
        point_position=np.concatenate(pos), point_orientation=np.concatenate(ori),
        point_magnitude=np.concatenate(mag), point_type=np.full(n, int(PointType.CENTERLINE)),
        point_side=np.full(n, int(PointSide.CENTER)), point_polygon=np.concatenate(owner),
        edge_index=edges, edge_type=np.array([int(k) for k in kinds]),
    )


def _scene() -> Scene:
    """Agents at T_h - 1: a car at (10, 0.5) heading east at 10 m/s, a pedestrian beside it, a
    car 50 m off the road."""
    t = AV2_NUM_HISTORY + T_F
    steps = (np.arange(t) - (AV2_NUM_HISTORY - 1)) * DT  # 0 at T_h - 1
    speed = np.array([10.0, 1.2, 8.0])
    start = np.array([[10.0, 0.5], [10.0, 4.0], [0.0, 50.0]])
    vel = np.zeros((3, t, 2))
    vel[..., 0] = speed[:, None]
    pos = start[:, None] + vel * steps[None, :, None]
    kinds = [ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.VEHICLE]
    agents = Agents(track_id=np.array(["car", "walker", "far"], dtype=object), type=np.array([int(k) for k in kinds]),
                    category=np.array([int(TrackCategory.FOCAL_TRACK), int(TrackCategory.SCORED_TRACK),
                                       int(TrackCategory.SCORED_TRACK)]),
                    position=pos, heading=np.zeros((3, t)), velocity=vel, valid=np.ones((3, t), bool))
    return Scene("fork", "city", agents, _map(), 0, -1, AV2_NUM_HISTORY)


def _fan(batch) -> torch.Tensor:
    return anchor_trajectories(batch, "kinematic", 6, T_F).double()


def test_arc_lengths_stop_and_stay():
    arcs = arc_lengths(3.0, T_F, DT)  # [R, T_f]
    keep = [name for name, _ in PROFILES].index("keep")
    brake = [name for name, _ in PROFILES].index("brake")  # -2 m/s^2: stops after 1.5 s, 2.25 m
    assert arcs[keep, -1] == pytest.approx(18.0)
    assert arcs[brake, 14] == pytest.approx(2.25) and arcs[brake, -1] == pytest.approx(2.25)
    assert (np.diff(arcs, axis=1) >= -1e-12).all()


def test_a_car_at_a_fork_follows_both_lanes():
    batch = collate([_scene()])
    fan = _fan(batch)
    loc, on_lane = lane_hypotheses(batch, fan, T_F, DT)  # [1, A, K, T_f, 2]
    assert on_lane[0, 0].all()
    names = [name for name, _ in PROFILES]
    # worlds: profiles outer, paths inner, straight first
    k_straight, k_left = 2 * names.index("keep"), 2 * names.index("keep") + 1
    end = loc[0, 0, :, -1]  # [K, 2] agent frame, agent at (10, 0.5) heading east
    assert end[k_straight].tolist() == pytest.approx([60.0, -0.5], abs=1e-6)
    # 10 m to the fork, a quarter circle (31 points: 0.02 m shorter), then north
    rest = 60.0 - 10.0 - RADIUS * math.pi / 2
    assert end[k_left].tolist() == pytest.approx([20.0 + RADIUS - 10.0, RADIUS + rest - 0.5], abs=0.1)
    # the first step starts at the agent (the lateral offset fades out, it is not a jump)
    assert loc[0, 0, :, 0].norm(dim=-1).max() < 1.05  # one step of 1 m at most, 0.5 / 30 m sideways


def test_pedestrians_and_cars_off_the_road_keep_the_fan():
    batch = collate([_scene()])
    fan = _fan(batch)
    loc, on_lane = lane_hypotheses(batch, fan, T_F, DT)
    assert not on_lane[0, 1:].any()
    assert torch.equal(loc[0, 1:], fan[0, 1:])


def test_lane_hypotheses_move_and_turn_with_the_scene():
    batch = collate([_scene()])
    moved = transform_batch(batch, 0.9, (120.0, -40.0))
    a, _ = lane_hypotheses(batch, _fan(batch), T_F, DT)
    b, _ = lane_hypotheses(moved, _fan(moved), T_F, DT)
    assert torch.allclose(a, b, atol=1e-3)


def test_lane_anchor_model_starts_on_the_lanes_and_baseline_uses_them():
    from imr.model import IMR
    from imr.model.config import ModelConfig

    batch = collate([_scene()])
    cfg = ModelConfig(hidden_dim=16, num_heads=2, head_dim=8, num_freq_bands=4, num_iterations=2,
                      num_layers_per_block=1, num_agent_layers=1, anchor="lane")
    with torch.no_grad():
        out = IMR(cfg).eval()(batch)
    anchors = anchor_trajectories(batch, "lane", 6, T_F)
    assert torch.allclose(out.loc[-1][0], anchors[0], atol=1e-5)  # untrained heads emit the anchors
    pred = Baseline("lane", T_F, 6, DT)(batch)
    assert torch.allclose(pred.loc[0, 0, 0].double(), lane_hypotheses(batch, _fan(batch), T_F, DT)[0][0, 0], atol=1e-4)
    assert torch.softmax(pred.world_logits[0].double(), 0).sum().item() == pytest.approx(1.0)


def test_lane_hypotheses_stay_on_the_real_av2_drivable_area(av2_dirs):
    """On the real AV2 samples, the lane worlds of every road vehicle found on a lane stay on the
    map's drivable area (the official polygons, point in polygon) more than the kinematic fan's
    same worlds do."""
    from imr.data.av2 import read_scenario
    from imr.data.dataset import SceneDataset, to_global
    from imr.evaluation.drivable import inside_drivable_area
    from imr.inference.predict import open_scenes

    if not av2_dirs:
        pytest.skip("no AV2 scenario folders in the shared data")
    for d in av2_dirs:
        batch = collate([SceneDataset(open_scenes(d))[0]])
        fan = _fan(batch)
        loc, on_lane = lane_hypotheses(batch, fan, T_F, DT)
        m = on_lane[0].numpy()  # [A, K]
        assert m[int(batch.focal_index[0])].any(), f"{d.name}: the focal agent found no lane"
        areas = read_scenario(d).map.drivable_areas
        lane_in = inside_drivable_area(to_global(loc.float(), batch)[0].numpy()[m], areas).mean()
        fan_in = inside_drivable_area(to_global(fan.float(), batch)[0].numpy()[m], areas).mean()
        assert lane_in >= 0.95 and lane_in >= fan_in, (d.name, lane_in, fan_in)


def test_anchor_query_lets_each_world_see_its_anchor():
    """With ``anchor_query`` the first iteration's queries depend on the anchors: two lane
    worlds with different paths get different hidden states even before training, while the
    untrained output still equals the anchors (the heads start at zero)."""
    from imr.model import IMR
    from imr.model.config import ModelConfig

    batch = collate([_scene()])
    kw = dict(hidden_dim=16, num_heads=2, head_dim=8, num_freq_bands=4, num_iterations=2,
              num_layers_per_block=1, num_agent_layers=1, anchor="lane")
    torch.manual_seed(0)
    plain = IMR(ModelConfig(**kw)).eval()
    torch.manual_seed(0)
    seen = IMR(ModelConfig(**kw, anchor_query=True)).eval()
    assert set(plain.state_dict()) == set(seen.state_dict())  # no new parameters
    with torch.no_grad():
        a, b = plain(batch), seen(batch)
    anchors = anchor_trajectories(batch, "lane", 6, T_F)
    assert torch.allclose(b.loc[0][0], anchors[0], atol=1e-5)
    # the mode logits read the queries: with the anchors encoded they change
    assert not torch.allclose(a.mode_logits, b.mode_logits, atol=1e-6)


@pytest.fixture(scope="module")
def synth_batches():
    """Three synthetic scenes, batched two ways: scene 0 alone, and after the other two (other
    padding, other batch row)."""
    from imr.bench.common import synth_scenes

    scenes = synth_scenes(3, seed=0)
    return collate(scenes[:1]), collate(scenes[1:] + scenes[:1])


def test_lane_cache_gives_the_same_anchors_in_any_batch_and_hits_on_a_seen_scene(synth_batches):
    alone, mixed = synth_batches
    assert mixed.agent_position.shape[1] > alone.agent_position.shape[1]  # other padding
    fans = [_fan(b) for b in (alone, mixed)]
    plain = [lane_hypotheses(b, f, T_F, DT) for b, f in zip((alone, mixed), fans)]
    assert plain[0][1].any()  # the scene has lane followers: there is something to cache
    cache = LaneCache()
    cached = [lane_hypotheses(b, f, T_F, DT, cache=cache) for b, f in zip((alone, mixed), fans)]
    assert (cache.misses, cache.hits) == (3, 1)  # scene 0 searched once, then found in another batch
    for (loc, on), (loc_c, on_c) in zip(plain, cached):
        assert torch.equal(loc, loc_c) and torch.equal(on, on_c)
    again = lane_hypotheses(mixed, fans[1], T_F, DT, cache=cache)
    assert cache.hits == 4 and torch.equal(again[0], plain[1][0])


def test_lane_cache_misses_on_a_changed_scene_and_keeps_its_byte_bound(synth_batches):
    alone, _ = synth_batches
    moved = transform_batch(alone, 0.3, (5.0, 0.0))  # the same scene, turned and moved
    calls = [(alone, DT), (moved, DT), (alone, DT - 0.05)]  # the last with other search arguments
    cache = LaneCache()
    sizes = []
    for b, dt in calls:
        before = cache.bytes
        lane_hypotheses(b, _fan(b), T_F, dt, cache=cache)
        sizes.append(cache.bytes - before)
    assert (cache.misses, cache.hits, len(cache)) == (3, 0, 3) and min(sizes) > 0
    small = LaneCache(max_bytes=sizes[1] + sizes[2])  # room for the last two only
    for b, dt in calls + [(moved, DT), (alone, DT)]:
        lane_hypotheses(b, _fan(b), T_F, dt, cache=small)
    # the first was dropped when the third came (so the last call missed), the second was kept
    assert (small.misses, small.hits) == (4, 1) and small.bytes <= small.max_bytes


def test_lane_anchor_model_gives_the_same_output_from_its_cache(synth_batches):
    from imr.model import IMR
    from imr.model.config import ModelConfig

    _, mixed = synth_batches
    cfg = ModelConfig(hidden_dim=16, num_heads=2, head_dim=8, num_freq_bands=4, num_iterations=2,
                      num_layers_per_block=1, num_agent_layers=1, anchor="lane")
    torch.manual_seed(0)
    model = IMR(cfg).eval()
    with torch.no_grad():
        first = model(mixed).loc
        second = model(mixed).loc
        model.lane_cache = None
        uncached = model(mixed).loc
    assert torch.equal(first, second) and torch.equal(first, uncached)
