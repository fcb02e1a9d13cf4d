"""collate -> Batch: shapes, masks, frames, padding invariance, local <-> global round trip."""

from __future__ import annotations

from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from imr.batch import Batch
from imr.constants import AV2_NUM_HISTORY, PolygonRelation, TrackCategory
from imr.data.dataset import SceneDataset, collate, scene_batches, scene_origin, to_agent_frame, to_global
from imr.data.scene import Agents, MapFeatures, Scene

CAT = TrackCategory


def make_scene(
    rng: np.random.Generator,
    num_agents: int,
    num_steps: int = 110,
    num_polygons: int = 3,
    sid: str = "s",
    offset: float = 5000.0,
) -> Scene:
    """A synthetic AV2-like scene far from the city origin (exercises float64 frames)."""
    a, t = num_agents, num_steps
    head0 = rng.uniform(-np.pi, np.pi, a)
    speed = rng.uniform(0.0, 15.0, a)
    steps = np.arange(t) / 10.0
    vel = np.stack([np.cos(head0), np.sin(head0)], -1)[:, None] * speed[:, None, None]
    pos = offset + rng.uniform(-50, 50, (a, 1, 2)) + vel * steps[None, :, None]
    valid = np.ones((a, t), bool)
    category = np.full(a, int(CAT.UNSCORED_TRACK))
    if a > 0:
        category[0] = CAT.FOCAL_TRACK
    if a > 2:
        category[1] = CAT.SCORED_TRACK
    if a > 3 and t > AV2_NUM_HISTORY:
        valid[3, :55] = False  # a fragment that exists only in the future
        valid[3, 65:] = False
    if a > 4 and t > AV2_NUM_HISTORY:
        valid[4, AV2_NUM_HISTORY:] = False  # present now, no future at all
    if a > 5:
        valid[5, 20:] = False  # left the scene during the history
    agents = Agents(
        track_id=np.array([f"{sid}-{i}" for i in range(a)], dtype=object),
        type=rng.integers(0, 10, a),
        category=category,
        position=np.where(valid[..., None], pos, 0.0),
        heading=np.where(valid, np.repeat(head0[:, None], t, 1), 0.0),
        velocity=np.where(valid[..., None], vel.repeat(t, 1), 0.0),
        valid=valid,
    )
    return Scene(sid, "city", agents, make_map(rng, num_polygons, offset), 0 if a else -1, -1, AV2_NUM_HISTORY)


def make_map(rng: np.random.Generator, p: int, offset: float) -> MapFeatures:
    if p == 0:
        return MapFeatures.empty()
    counts = rng.integers(1, 12, p)
    n = int(counts.sum())
    pp = np.repeat(np.arange(p), counts)
    edges = np.array([[i, (i + 1) % p] for i in range(p)]).T.reshape(2, -1)
    return MapFeatures(
        polygon_id=np.arange(p),
        polygon_position=offset + rng.normal(size=(p, 2)) * 30,
        polygon_orientation=rng.uniform(-3, 3, p),
        polygon_type=rng.integers(0, 4, p),
        polygon_is_intersection=rng.integers(0, 3, p),
        point_position=offset + rng.normal(size=(n, 2)) * 30,
        point_orientation=rng.uniform(-3, 3, n),
        point_magnitude=rng.uniform(0, 5, n),
        point_type=rng.integers(0, 17, n),
        point_side=rng.integers(0, 3, n),
        point_polygon=pp,
        edge_index=edges,
        edge_type=np.full(edges.shape[1], int(PolygonRelation.SUCCESSOR)),
    )


def tensor_fields(batch: Batch) -> dict[str, torch.Tensor]:
    return {f.name: getattr(batch, f.name) for f in fields(batch) if isinstance(getattr(batch, f.name), torch.Tensor)}


def assert_region_equal(small: Batch, big: Batch, b: int) -> None:
    """Every tensor of the one scene of ``small`` equals its un-padded region in ``big[b]``."""
    assert small.scenario_id[0] == big.scenario_id[b] and small.track_id[0] == big.track_id[b]
    for name, x in tensor_fields(small).items():
        y = getattr(big, name)[b]
        region = tuple(slice(0, n) for n in x[0].shape)
        assert torch.equal(x[0], y[region]), name
        # outside the region: zeros / False
        pad = y.clone()
        pad[region] = 0
        if name not in ("focal_index", "av_index"):
            assert not pad.any(), f"{name} padding is not zero"


def test_shapes_and_dtypes():
    rng = np.random.default_rng(0)
    scenes = [make_scene(rng, 7, sid="a"), make_scene(rng, 12, num_polygons=5, sid="b")]
    batch = collate(scenes)
    v = max(int(np.bincount(s.map.point_polygon).max()) for s in scenes)
    assert batch.agent_position.shape == (2, 12, 50, 2) and batch.agent_position.dtype == torch.float32
    assert batch.target.shape == (2, 12, 60, 2) and batch.target.dtype == torch.float32
    assert batch.agent_origin.dtype == torch.float64 and batch.agent_theta.dtype == torch.float64
    assert batch.origin.dtype == torch.float64
    assert batch.point_position.shape == (2, 5, v, 2) and batch.polygon_relation.shape == (2, 5, 5)
    assert batch.agent_mask.sum(1).tolist() == [7, 12]
    assert batch.polygon_valid.sum(1).tolist() == [3, 5]
    assert batch.point_valid.sum((1, 2)).tolist() == [s.map.point_polygon.size for s in scenes]
    assert batch.track_id[0] == list(scenes[0].agents.track_id)
    assert batch.num_history == 50 and batch.num_future == 60


def test_padding_changes_nothing():
    rng = np.random.default_rng(1)
    s1, s2 = make_scene(rng, 6, sid="a"), make_scene(rng, 20, num_polygons=9, sid="b")
    empty = make_scene(rng, 0, num_polygons=0, sid="e")
    alone = collate([s1])
    assert_region_equal(alone, collate([s1, s2]), 0)
    assert_region_equal(alone, collate([s2, s1, empty]), 1)


def test_round_trip_local_global_exact():
    rng = np.random.default_rng(2)
    scenes = [make_scene(rng, 9, sid="a", offset=1e5), make_scene(rng, 4, sid="b", offset=-3e4)]
    batch = collate(scenes)
    back = to_global(batch.target.unsqueeze(2), batch)[:, :, 0]  # [B, A, T_f, 2] f8
    assert back.dtype == torch.float64
    for b, s in enumerate(scenes):
        n = s.agents.num_agents
        tv = batch.target_valid[b, :n]
        truth = torch.from_numpy(s.agents.position[:, 50:])
        err = (back[b, :n] - truth).norm(dim=-1)[tv]
        assert tv.any() and err.max() < 1e-5
    # to_agent_frame is the inverse of to_global
    g = torch.from_numpy(np.stack([s.agents.position[:4, 50:] for s in scenes]))[:, :, None]  # [B, 4, 1, T, 2]
    sub = replace(batch, agent_origin=batch.agent_origin[:, :4], agent_theta=batch.agent_theta[:, :4])
    torch.testing.assert_close(to_global(to_agent_frame(g, sub), sub), g, rtol=0, atol=1e-9)


def test_agent_frame_and_scene_frame():
    rng = np.random.default_rng(3)
    s = make_scene(rng, 6)
    batch = collate([s])
    o = scene_origin(s)
    np.testing.assert_array_equal(o, s.agents.position[0, 49])  # the focal track's position now
    torch.testing.assert_close(batch.origin[0], torch.from_numpy(o))
    hv = s.agents.valid[:, :50]
    expect = np.where(hv[..., None], s.agents.position[:, :50] - o, 0).astype(np.float32)
    torch.testing.assert_close(batch.agent_position[0], torch.from_numpy(expect))
    # the agent frame sits at the agent at t = T_h - 1, x along its heading: first target step
    # of a straight constant-velocity track lies on the +x axis
    a = 1
    t0 = batch.target[0, a, 0]
    assert abs(t0[1]) < 1e-4 and t0[0] >= 0
    np.testing.assert_allclose(batch.agent_origin[0, a].numpy(), s.agents.position[a, 49])


def test_predict_and_score_masks_train_and_test():
    rng = np.random.default_rng(4)
    s = make_scene(rng, 8)
    batch = collate([s])
    pm, sm = batch.predict_mask[0], batch.score_mask[0]
    assert not pm[3]  # future-only fragment
    assert not pm[4]  # present now but no future
    assert not pm[5]  # gone before T_h - 1
    assert pm[[0, 1, 2, 6, 7]].all()
    assert sm.tolist() == [True, True] + [False] * 6
    assert not batch.target_valid[0, 3].any()  # its future rows are not targets either
    # test split: no future rows; every scored/focal track valid now is predicted
    t = make_scene(rng, 8, num_steps=50)
    t.agents.category[2] = CAT.SCORED_TRACK
    t.agents.valid[2, 49] = False
    tb = collate([t])
    assert tb.target.shape == (1, 8, 0, 2)
    assert tb.predict_mask[0].tolist() == [True, True] + [False] * 6
    assert torch.equal(tb.score_mask, tb.predict_mask)
    # mixing a test scene into a training batch pads its future with invalid steps
    mixed = collate([s, t])
    assert mixed.target.shape[2] == 60 and not mixed.target_valid[1].any()
    assert torch.equal(mixed.predict_mask[1, :8], tb.predict_mask[0])


def test_map_points_and_relations():
    rng = np.random.default_rng(5)
    s = make_scene(rng, 3, num_polygons=4)
    batch = collate([s])
    m, o = s.map, batch.origin[0].numpy()
    for p in range(4):
        pts = np.flatnonzero(m.point_polygon == p)
        k = pts.size
        assert batch.point_valid[0, p, :k].all() and not batch.point_valid[0, p, k:].any()
        np.testing.assert_allclose(batch.point_position[0, p, :k].numpy(), m.point_position[pts] - o, atol=1e-3)
        assert batch.point_type[0, p, :k].tolist() == m.point_type[pts].tolist()
    rel = batch.polygon_relation[0].numpy()
    expect = np.zeros((4, 4), np.int64)
    expect[m.edge_index[0], m.edge_index[1]] = m.edge_type
    np.testing.assert_array_equal(rel, expect)


def test_dataset_and_loader():
    rng = np.random.default_rng(6)
    scenes = [make_scene(rng, int(n), sid=str(i)) for i, n in enumerate(rng.integers(1, 10, 5))]
    ds = SceneDataset(scenes)
    assert len(ds) == 5 and ds[2] is scenes[2]
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate)
    ids = [sid for b in loader for sid in b.scenario_id]
    assert ids == [s.scenario_id for s in scenes]


def test_rejects_mixed_history():
    rng = np.random.default_rng(7)
    s = make_scene(rng, 3)
    e = make_scene(rng, 3, num_steps=20)
    e.num_history = 8
    with pytest.raises(ValueError, match="num_history"):
        collate([s, e])
    with pytest.raises(ValueError, match="empty"):
        collate([])


def test_eth_ucy_scenes_collate(shared_data: Path):
    from imr.data import eth_ucy

    scenes = eth_ucy.read_split(shared_data / "eth_ucy", "zara1", "test")[:16]
    batch = collate(scenes)
    a = max(s.agents.num_agents for s in scenes)
    assert batch.agent_position.shape == (16, a, 8, 2) and batch.target.shape == (16, a, 12, 2)
    assert batch.polygon_position.shape == (16, 0, 2) and batch.point_position.shape == (16, 0, 0, 2)
    assert batch.polygon_relation.shape == (16, 0, 0)
    assert torch.equal(batch.predict_mask, batch.agent_mask) and torch.equal(batch.score_mask, batch.agent_mask)
    assert (batch.focal_index == -1).all()
    # scene origin = mean of pedestrians at the last observed step
    o = np.stack([s.agents.position[:, 7].mean(0) for s in scenes])
    torch.testing.assert_close(batch.origin, torch.from_numpy(o))
    back = to_global(batch.target.unsqueeze(2), batch)[:, :, 0]
    for b, s in enumerate(scenes):
        n = s.agents.num_agents
        assert (back[b, :n] - torch.from_numpy(s.agents.position[:, 8:])).abs().max() < 1e-5


# --- real AV2 scenarios (the project reader) -------------------------------------------


@pytest.fixture(scope="module")
def av2_scenes(av2_dirs: list[Path]) -> list[Scene]:
    from imr.data.av2 import read_scenario

    if not av2_dirs:
        pytest.skip("no AV2 scenarios in the shared data")
    return [read_scenario(d) for d in av2_dirs]


def test_av2_shapes_and_masks(av2_scenes: list[Scene]):
    batch = collate(av2_scenes)  # mixes train (110 steps) and test (50 steps) scenarios
    b = len(av2_scenes)
    a = max(s.agents.num_agents for s in av2_scenes)
    p = max(s.map.num_polygons for s in av2_scenes)
    assert batch.agent_position.shape == (b, a, 50, 2) and batch.target.shape == (b, a, 60, 2)
    assert batch.polygon_relation.shape == (b, p, p) and batch.point_valid.shape[:2] == (b, p)
    for i, s in enumerate(av2_scenes):
        ag, n = s.agents, s.agents.num_agents
        now = ag.valid[:, 49]
        scored = np.isin(ag.category, [CAT.SCORED_TRACK, CAT.FOCAL_TRACK])
        if s.num_future:
            expect = now & ag.valid[:, 50:].any(1)
            future_only = ~ag.valid[:, :50].any(1) & ag.valid[:, 50:].any(1)
            assert not batch.predict_mask[i, :n][torch.from_numpy(future_only)].any()
            assert not batch.target_valid[i, :n][torch.from_numpy(future_only)].any()
            np.testing.assert_array_equal(batch.target_valid[i, :n, : s.num_future].numpy(), ag.valid[:, 50:] & now[:, None])
        else:
            expect = now & scored
            assert not batch.target_valid[i].any()
        np.testing.assert_array_equal(batch.predict_mask[i, :n].numpy(), expect)
        np.testing.assert_array_equal(batch.score_mask[i, :n].numpy(), expect & scored)
        assert not batch.predict_mask[i, n:].any() and not batch.agent_mask[i, n:].any()
        assert batch.score_mask[i, s.focal_index]  # the focal track is always scored
        np.testing.assert_array_equal(batch.agent_valid[i, :n].numpy(), ag.valid[:, :50])
        assert batch.point_valid[i].sum() == s.map.point_polygon.size
        assert batch.polygon_relation[i].count_nonzero() == np.unique(s.map.edge_index, axis=1).shape[1]
        torch.testing.assert_close(batch.origin[i], torch.from_numpy(ag.position[s.focal_index, 49]))


def test_av2_has_future_only_fragment(av2_scenes: list[Scene]):
    """The data README promises such a track; the mask test above is only meaningful with it."""
    assert any((~s.agents.valid[:, :50].any(1) & s.agents.valid[:, 50:].any(1)).any() for s in av2_scenes)


def test_av2_round_trip_exact(av2_scenes: list[Scene]):
    batch = collate(av2_scenes)
    back = to_global(batch.target.unsqueeze(2), batch)[:, :, 0]  # [B, A, T_f, 2] float64
    checked = 0
    for i, s in enumerate(av2_scenes):
        n, tf = s.agents.num_agents, s.num_future
        tv = batch.target_valid[i, :n, :tf]
        err = (back[i, :n, :tf] - torch.from_numpy(s.agents.position[:, 50:])).norm(dim=-1)[tv]
        checked += int(tv.sum())
        assert err.numel() == 0 or err.max() < 1e-5
    assert checked > 1000


def test_av2_padding_changes_nothing(av2_scenes: list[Scene]):
    big = collate(av2_scenes + [make_scene(np.random.default_rng(8), 70, num_polygons=200)])
    for i, s in enumerate(av2_scenes):
        assert_region_equal(collate([s]), big, i)


def test_scene_batches_collate_the_first_scenes_in_order():
    rng = np.random.default_rng(7)
    scenes = [make_scene(rng, 3 + i, sid=f"s{i}") for i in range(5)]
    ids = [b.scenario_id for b in scene_batches(scenes, 2)]
    assert ids == [["s0", "s1"], ["s2", "s3"], ["s4"]]
    assert [b.scenario_id for b in scene_batches(scenes, 2, limit=3)] == [["s0", "s1"], ["s2"]]
    whole = next(scene_batches(scenes, 8))
    torch.testing.assert_close(whole.agent_position, collate(scenes).agent_position, atol=0, rtol=0)
