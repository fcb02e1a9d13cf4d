"""Properties of the IMR model on tiny configs (CPU, seconds): invariance to moving and
rotating the scene, padding, shapes, early exit, weight sharing, the baseline decoder,
gradients, symmetry over agents and worlds."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from batch_factory import pad_batch, random_batch, transform_batch
from imr.model import IMR
from model_helpers import T_F, T_H, close, dummy_loss, model, tiny

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@torch.no_grad()
@pytest.mark.parametrize("kw", [{"decoder": "iterative"}, {"decoder": "propose_refine"},
                                {"traj_patch": 3}, {"displacement_basis": 2}],
                         ids=["iterative", "propose_refine", "patch3", "basis2"])
def test_moving_and_rotating_the_scene_leaves_agent_frame_outputs_unchanged(kw):
    cfg = tiny(**kw)
    m = model(cfg, torch.float64)
    batch = random_batch(dtype=torch.float64, t_h=T_H, t_f=T_F)
    p = m(batch)
    for theta, shift in [(1.3, (40.0, -25.0)), (-2.9, (-300.0, 120.0))]:
        close(p, m(transform_batch(batch, theta, shift)), atol=1e-8, unit=1.0)
    # float32, as the model runs for real: moving the scene rounds its inputs (~4e-6 m); the
    # outputs agree to 1 mm
    m32 = model(cfg)
    b32 = random_batch(t_h=T_H, t_f=T_F)
    close(m32(b32), m32(transform_batch(b32, 2.1, (35.0, 18.0))), atol=1e-3, unit=1.0)


@torch.no_grad()
def test_padding_agents_polygons_and_points_changes_nothing_real():
    m = model(tiny())
    batch = random_batch(t_h=T_H, t_f=T_F)
    padded = pad_batch(batch, extra_agents=3, extra_polygons=4, extra_points=2)
    a = batch.agent_mask.shape[1]
    assert padded.agent_mask.shape[1] == a + 3 and padded.polygon_valid.shape[1] == 10
    padded.agent_position[:, a:] = float("nan")  # even NaN in padding must not leak
    close(m(batch), m(padded), atol=1e-5, agents=a)


@torch.no_grad()
def test_map_less_batch_equals_fully_masked_map():
    m = model(tiny())
    batch = random_batch(t_h=T_H, t_f=T_F)
    masked = dataclasses.replace(batch, polygon_valid=torch.zeros_like(batch.polygon_valid))
    empty = dataclasses.replace(
        batch, **{n: getattr(batch, n)[:, :0] for n in (
            "polygon_position", "polygon_orientation", "polygon_type", "polygon_is_intersection",
            "polygon_valid", "point_position", "point_orientation", "point_magnitude",
            "point_type", "point_side", "point_valid")},
        polygon_relation=batch.polygon_relation[:, :0, :0])
    p = m(empty)
    assert torch.isfinite(p.loc).all()
    close(p, m(masked), atol=1e-5)
    no_map = model(tiny(use_map=False))
    assert torch.isfinite(no_map(empty).loc).all()
    assert sum(x.numel() for x in no_map.parameters()) < sum(x.numel() for x in m.parameters())


@torch.no_grad()
def test_shapes_and_early_exit_is_a_prefix_of_the_full_run():
    cfg = tiny(num_iterations=3, num_segments=3, num_modes=4)
    m = model(cfg)
    batch = random_batch(b=2, a=5, t_h=T_H, t_f=T_F)
    full = m(batch)
    assert full.loc.shape == (3, 2, 5, 4, T_F, 2) and full.scale.shape == full.loc.shape
    assert full.world_logits.shape == (2, 4) and full.mode_logits.shape == (2, 5, 4)
    assert (full.scale >= cfg.min_scale).all()
    for n in (1, 2):
        part = m(batch, iterations=n)
        assert part.num_iterations == n
        torch.testing.assert_close(part.loc, full.loc[:n])
        torch.testing.assert_close(part.scale, full.scale[:n])
    with pytest.raises(ValueError, match="iterations"):
        m(batch, iterations=4)


def test_config_and_input_checks():
    with pytest.raises(ValueError, match="divisible"):
        tiny(num_future=7, num_segments=2)
    with pytest.raises(ValueError, match="anchor 'kinematic'"):
        tiny(anchor="kinematic", num_modes=99)
    with pytest.raises(ValueError, match="traj_patch=4"):
        tiny(traj_patch=4)  # does not divide T_f = 6
    m = model(tiny())
    with pytest.raises(ValueError, match="num_history"):
        m(random_batch(t_h=T_H + 2, t_f=T_F))


def test_propose_refine_runs_and_exits_early():
    m = model(tiny(decoder="propose_refine"))
    batch = random_batch(t_h=T_H, t_f=T_F)
    with torch.no_grad():
        p = m(batch)
        assert p.loc.shape == (2, 2, 5, 3, T_F, 2) and torch.isfinite(p.loc).all()
        torch.testing.assert_close(m(batch, iterations=1).loc, p.loc[:1])


@pytest.mark.parametrize("kw", [{}, {"decoder": "propose_refine"}, {"traj_patch": 2}])
def test_gradients_reach_every_parameter(kw):
    m = model(tiny(dropout=0.1, **kw)).train()
    p = m(random_batch(t_h=T_H, t_f=T_F))
    dummy_loss(p).backward()
    missing = [n for n, q in m.named_parameters() if q.grad is None or not q.grad.abs().sum() > 0]
    assert not missing, f"no gradient for {missing}"
    assert all(torch.isfinite(q.grad).all() for q in m.parameters())


@pytest.mark.parametrize("what, layers", [("except_decoder_blocks", 1), ("all", 1),
                                         ("except_decoder_blocks", 2)])
def test_activation_checkpointing_gives_the_same_gradients(what, layers):
    """Recomputation (with dropout on: the masks must replay) changes no gradient, whether
    or not the decoder blocks are among the recomputed parts."""
    batch = random_batch(t_h=T_H, t_f=T_F)
    grads = []
    for ckpt in ("none", what):
        m = model(tiny(activation_checkpointing=ckpt, dropout=0.1, num_agent_layers=layers,
                       time_span=2, decoder_history_span=3)).train()  # model() seeds:
        # the same masks in both runs
        p = m(batch)
        dummy_loss(p).backward()
        grads.append({n: q.grad.clone() for n, q in m.named_parameters()})
    for n in grads[0]:
        torch.testing.assert_close(grads[0][n], grads[1][n], atol=1e-6, rtol=1e-4, msg=n)


@torch.no_grad()
def test_permuting_agents_permutes_outputs_and_worlds_are_symmetric():
    m = model(tiny())
    batch = random_batch(t_h=T_H, t_f=T_F)
    p = m(batch)
    perm = torch.tensor([3, 0, 4, 1, 2])
    per_agent = {n: getattr(batch, n)[:, perm] for n in (
        "agent_position", "agent_heading", "agent_velocity", "agent_valid", "agent_type",
        "agent_category", "agent_mask", "agent_origin", "agent_theta", "target",
        "target_valid", "predict_mask", "score_mask")}
    q = m(dataclasses.replace(batch, **per_agent))
    u = 10.0  # positions compared in units of 10 m
    torch.testing.assert_close(q.loc / u, p.loc[:, :, perm] / u, atol=1e-5, rtol=0)
    torch.testing.assert_close(q.world_logits, p.world_logits, atol=1e-5, rtol=0)
    # swapping two world embeddings swaps those worlds everywhere
    wperm = torch.tensor([2, 0, 1])
    m.decoder.query_init.mode_emb.copy_(m.decoder.query_init.mode_emb[wperm])
    r = m(batch)
    torch.testing.assert_close(r.loc / u, p.loc[:, :, :, wperm] / u, atol=1e-5, rtol=0)
    torch.testing.assert_close(r.world_logits, p.world_logits[:, wperm], atol=1e-5, rtol=0)
    assert not torch.allclose(p.loc[..., 0, :, :], p.loc[..., 1, :, :])  # worlds differ


def _real_scenes(source: str, shared_data):
    """AV2 train scenarios, or 12 ETH/UCY test windows of every scene (the peers' windows: some
    have a single pedestrian), with the tiny config their lengths need."""
    if source == "av2":
        av2 = pytest.importorskip("imr.data.av2")
        scenes = [av2.read_scenario(d) for d in sorted((shared_data / "av2").glob("train/*")) if d.is_dir()]
        kw = dict(num_future=60, num_segments=3, decoder_history_span=30, time_span=10)
    else:
        from imr.data import eth_ucy

        root = shared_data / "eth_ucy"
        scenes = [] if not root.is_dir() else [
            s for name in eth_ucy.ETH_UCY_SCENES for s in eth_ucy.read_split(root, name, "test")[::97][:12]]
        kw = dict(num_future=12, num_segments=3, decoder_history_span=8, time_span=8, anchor="kinematic",
                  anchor_min_step=0.2)
    if not scenes:
        pytest.skip(f"no {source} scenes in the shared data")
    return scenes, kw


@torch.no_grad()
@pytest.mark.parametrize("source", ["av2", "eth_ucy"])
def test_model_runs_on_real_scenes_and_stays_invariant(source, shared_data):
    """The invariance of the first test on real geometry: AV2 scenarios with their map, and
    ETH/UCY pedestrian windows (no map, kinematic anchors with the still-step floor), so rotation
    augmentation is not needed on either.

    ETH/UCY's 1 cm annotation puts input angles at exactly +-pi in most windows: a pedestrian
    that never walks faster than the reader's rest speed has heading exactly 0 and can creep, or
    have a neighbour, exactly along -x. The periodic angle embedding (the default) is invariant
    there too; QCNet's raw-angle embedding (``angle_embedding="linear"``) is not, since rounding
    after a rotation puts the angle on either side of its 2 pi jump: checked on those windows."""
    dataset = pytest.importorskip("imr.data.dataset")
    scenes, kw = _real_scenes(source, shared_data)
    axis = [bool(np.any(np.isin(s.agents.heading[:, : s.num_history], (0.0, math.pi, -math.pi)))) for s in scenes]
    if source == "eth_ucy":
        assert 8 <= sum(axis) < len(scenes)  # windows at the discontinuity, and others
    batch = _double(dataset.collate(scenes))
    cfg = tiny(num_history=batch.num_history, **kw)
    imr = _offsets_on(model(cfg, torch.float64))
    p = imr(batch)
    assert p.loc.shape[1:4] == (len(scenes), batch.agent_mask.shape[1], 3)
    assert torch.isfinite(p.loc).all() and torch.isfinite(p.world_logits).all()
    # invariance on real geometry as well (float32 scene frames, real map)
    for theta, shift in [(0.8, (20.0, -10.0)), (-2.3, (-7.0, 3.0))]:
        q = imr(transform_batch(batch, theta, shift))
        for name in ("loc", "scale", "world_logits"):
            torch.testing.assert_close(getattr(q, name), getattr(p, name), atol=1e-6, rtol=0)
    if source == "eth_ucy":  # the raw-angle form breaks on the axis-aligned windows
        on_axis = _double(dataset.collate([s for s, bad in zip(scenes, axis) if bad]))
        linear = _offsets_on(model(tiny(num_history=batch.num_history, angle_embedding="linear", **kw), torch.float64))
        p, q = linear(on_axis), linear(transform_batch(on_axis, 0.8, (20.0, -10.0)))
        gaps = [float((getattr(q, n) - getattr(p, n)).abs().max()) for n in ("loc", "scale", "world_logits")]
        assert min(gaps) > 1e-3, gaps


def _offsets_on(m: IMR) -> IMR:
    """``m`` with every all-zero parameter (biases, and the position heads, zero at init so that
    kinematic worlds start exactly at their anchors) set to small random values: positions
    then depend on the whole network."""
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for p in m.parameters():
            if not p.any():
                p.copy_(0.05 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return m


def _double(batch):
    """``batch`` with its float32 tensors in float64: on real geometry float32 rounding can flip
    near-ties of the nearest-E choice."""
    return dataclasses.replace(batch, **{
        f.name: getattr(batch, f.name).double() for f in dataclasses.fields(batch)
        if isinstance(getattr(batch, f.name), torch.Tensor)
        and getattr(batch, f.name).dtype == torch.float32})


@torch.no_grad()
@pytest.mark.parametrize("decoder", ["iterative", "propose_refine"])
def test_invalid_steps_and_absent_agents_change_no_real_output(decoder):
    """Only valid tokens / pairs / query rows are computed: garbage (NaN) at the invalid steps
    of real agents changes no output of a real query, and agents absent at T_h - 1 get
    finite placeholders."""
    batch = pad_batch(random_batch(t_h=T_H, t_f=T_F, dtype=torch.float64), extra_agents=2)
    m = model(tiny(decoder=decoder), torch.float64)
    p = m(batch)
    query = batch.agent_valid[:, :, -1] & batch.agent_mask  # [B, A]
    assert (~query).any() and (~batch.agent_valid[batch.agent_mask]).any()
    invalid = ~batch.agent_valid
    noisy = dataclasses.replace(
        batch, agent_position=batch.agent_position.masked_fill(invalid[..., None], float("nan")),
        agent_heading=batch.agent_heading.masked_fill(invalid, 1e6),
        agent_velocity=batch.agent_velocity.masked_fill(invalid[..., None], -1e6))
    q = m(noisy)
    torch.testing.assert_close(q.loc[:, query], p.loc[:, query], atol=1e-12, rtol=0)
    torch.testing.assert_close(q.scale[:, query], p.scale[:, query], atol=1e-12, rtol=0)
    torch.testing.assert_close(q.mode_logits[query], p.mode_logits[query], atol=1e-12, rtol=0)
    torch.testing.assert_close(q.world_logits, p.world_logits, atol=1e-12, rtol=0)
    assert (p.loc[:, ~query] == 0).all() and (p.scale[:, ~query] == 1).all()


def _count_calls(m: IMR, batch, fn_name: str, cls) -> int:
    calls = []
    orig = getattr(cls, fn_name)

    def wrapped(self, *args, **kwargs):
        calls.append(1)
        return orig(self, *args, **kwargs)

    setattr(cls, fn_name, wrapped)
    try:
        with torch.no_grad():
            m(batch)
    finally:
        setattr(cls, fn_name, orig)
    return len(calls)


def test_relations_are_embedded_once_and_projected_once_per_layer_module():
    from imr.model.attention import RelationAttention
    from imr.model.layers import FourierEmbedding

    batch = random_batch(t_h=T_H, t_f=T_F)
    emb = {(n, s): _count_calls(model(tiny(num_iterations=n, num_segments=s)), batch, "forward",
                                FourierEmbedding) for n, s in [(1, 1), (3, 2), (3, 3)]}
    assert len(set(emb.values())) == 1  # independent of iterations and segments
    proj_own = {n: _count_calls(model(tiny(num_iterations=n, num_segments=3)), batch,
                                "kv_relation", RelationAttention) for n in (1, 3)}
    per_block = proj_own[3] - proj_own[1]
    assert per_block == 2 * 3 * tiny().num_layers_per_block  # 3 relations / layer, not x S


def test_autocast_outputs_stay_float32():
    m = model(tiny()).train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        p = m(random_batch(t_h=T_H, t_f=T_F))
    assert p.loc.dtype == p.scale.dtype == p.world_logits.dtype == torch.float32
    dummy_loss(p).backward()
    assert all(torch.isfinite(q.grad).all() for q in m.parameters() if q.grad is not None)


def test_degenerate_batches_single_agent_no_queries_no_tokens():
    m = model(tiny())
    with torch.no_grad():
        assert m(random_batch(b=1, a=1, t_h=T_H, t_f=T_F)).loc.shape == (3, 1, 1, 3, T_F, 2)
    batch = random_batch(b=2, a=3, t_h=T_H, t_f=T_F)
    none_now = batch.agent_valid.clone()
    none_now[:, :, -1] = False  # nobody present at T_h - 1: no query rows at all
    off = torch.zeros_like(batch.predict_mask)
    for valid in (none_now, torch.zeros_like(none_now)):
        b = dataclasses.replace(batch, agent_valid=valid, predict_mask=off, score_mask=off)
        p = m.train()(b)
        assert p.loc.shape == (3, 2, 3, 3, T_F, 2) and torch.isfinite(p.world_logits).all()
        dummy_loss(p).backward()
        assert all(torch.isfinite(q.grad).all() for q in m.parameters() if q.grad is not None)
        m.zero_grad()


def test_receptive_steps_by_hand():
    from imr.model.encoder import receptive_steps

    assert receptive_steps(20, 1, 10) == (10, [20])  # demo: 1 layer, span 10, T_h 50, span 30
    assert receptive_steps(20, 2, 10) == (0, [10, 20])  # paper config
    assert receptive_steps(5, 3, 2) == (0, [1, 3, 5])
    assert receptive_steps(0, 2, 10) == (0, [0, 0])


@torch.no_grad()
@pytest.mark.parametrize("layers", [1, 2, 3])
def test_agent_encoder_computes_only_the_steps_the_decoder_reads(layers):
    """Trimming the agent encoder to the receptive field of the steps asked for changes none
    of them (and the skipped steps are zeros)."""
    from imr.model.encoder import receptive_steps

    cfg = tiny(num_agent_layers=layers, time_span=2)
    m = model(cfg, torch.float64)
    batch = pad_batch(random_batch(t_h=T_H, t_f=T_F, dtype=torch.float64), extra_agents=2)
    from imr.model.imr import sanitize_batch

    b = sanitize_batch(batch)
    x_pl = m.map_encoder(b)
    full = m.agent_encoder(b, x_pl, 0)
    for first in (1, 4, T_H - 1):
        part = m.agent_encoder(b, x_pl, first)
        torch.testing.assert_close(part[:, :, first:], full[:, :, first:], atol=1e-12, rtol=0)
        lo_in, lo = receptive_steps(first, layers, 2)
        if lo[-1] > 0:
            assert (part[:, :, :lo[-1]] == 0).all()
    assert full.abs().sum() > 0

