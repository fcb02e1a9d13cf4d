"""Time-reversal augmentation: `reverse_scene`, and the sampler and dataset that draw it (data.reverse)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from imr.data import eth_ucy
from imr.data.dataset import MIRROR, REVERSE, SceneDataset, collate
from imr.data.mirror import mirror_scene
from imr.data.reverse import reverse_scene
from imr.data.scene import SceneError
from imr.training.datamodule import EpochSampler, SceneDataModule
from imr.training.run_config import ConfigError, DataConfig


@pytest.fixture(scope="module")
def windows(shared_data: Path):
    return eth_ucy.read_split(shared_data / "eth_ucy", "zara1", "val")[:40]


def test_reversed_window_is_what_the_reader_makes_of_the_path_walked_backwards(windows):
    for s in windows:
        r = reverse_scene(s)
        pos = s.agents.position[:, ::-1]  # [A, T, 2]
        np.testing.assert_array_equal(r.agents.position, pos)
        # the reader's causal velocity and heading of those rows, with the frame ids reversed too
        frames = -np.arange(s.agents.num_steps)[::-1] * 1.0  # even steps: every zara1 track is contiguous
        vel, heading = eth_ucy.motion(pos, np.broadcast_to(frames * eth_ucy.ETH_UCY_FRAME_STEP, pos.shape[:2]))
        np.testing.assert_allclose(r.agents.velocity, vel, atol=1e-9)
        np.testing.assert_allclose(r.agents.heading, heading, atol=1e-12)
        assert r.scenario_id == s.scenario_id and np.array_equal(r.agents.track_id, s.agents.track_id)


def test_reversing_twice_gives_the_window_back(windows):
    for s in windows:
        back = reverse_scene(reverse_scene(s))
        for name in ("position", "velocity", "heading", "valid"):
            np.testing.assert_allclose(getattr(back.agents, name), getattr(s.agents, name), atol=1e-12, err_msg=name)


def test_the_future_is_the_observed_past_walked_backwards(windows):
    H = windows[0].num_history
    for s in windows[:6]:
        r = reverse_scene(s)
        # observed: the original's last H steps, last first; future: its first T - H, last first
        np.testing.assert_array_equal(r.agents.position[:, :H], s.agents.position[:, :-H - 1:-1])
        np.testing.assert_array_equal(r.agents.position[:, H:], s.agents.position[:, -H - 1::-1])
    b, br = collate(windows[:6]), collate([reverse_scene(s) for s in windows[:6]])
    assert torch.equal(br.predict_mask, b.predict_mask) and torch.equal(br.target_valid, b.target_valid)
    assert not torch.allclose(br.target, b.target)


def test_maps_and_partial_tracks_are_refused(windows, av2_dirs):
    import dataclasses

    s = windows[0]
    valid = s.agents.valid.copy()
    valid[0, 0] = False
    with pytest.raises(SceneError, match="every track valid"):
        reverse_scene(dataclasses.replace(s, agents=dataclasses.replace(s.agents, valid=valid)))
    if av2_dirs:
        from imr.data.av2 import read_scenario

        with pytest.raises(SceneError, match="map-free"):
            reverse_scene(read_scenario(av2_dirs[0]))
    with pytest.raises(ConfigError, match="data.reverse"):
        DataConfig(source="av2", reverse=True)


def test_sampler_reverses_half_and_keeps_the_mirror_draws():
    mirrored = EpochSampler(200, shuffle=True, seed=3, mirror=True)
    both = EpochSampler(200, shuffle=True, seed=3, mirror=True, reverse=True)
    back = EpochSampler(200, shuffle=True, seed=3, reverse=True)
    for epoch in (0, 1):
        for s in (mirrored, both, back):
            s.set_epoch(epoch)
        order = both.indices()
        codes = [i // 200 for i in order]
        assert [i % 200 + 200 * (c & MIRROR) for i, c in zip(order, codes)] == mirrored.indices()
        assert 70 < sum(c & REVERSE > 0 for c in codes) < 130 and set(codes) == {0, 1, 2, 3}
        assert {i // 200 for i in back.indices()} == {0, 2}


def test_dataset_views(windows):
    ds = SceneDataset(windows)
    n = len(windows)
    np.testing.assert_array_equal(ds[2 * n + 1].agents.position, reverse_scene(windows[1]).agents.position)
    np.testing.assert_array_equal(ds[3 * n + 1].agents.position,
                                  mirror_scene(reverse_scene(windows[1])).agents.position)
    other_order = reverse_scene(mirror_scene(windows[1])).agents.heading  # the two commute (angles mod 2 pi)
    for f in (np.cos, np.sin):
        np.testing.assert_allclose(f(ds[3 * n + 1].agents.heading), f(other_order), atol=1e-12)
    with pytest.raises(IndexError):
        ds[4 * n]


def test_loader_reverses_training_windows_only(windows):
    scenes = windows[:12]
    dm = SceneDataModule(DataConfig(source="eth_ucy", batch_size=4, val_batch_size=4, num_workers=0, reverse=True),
                         seed=0)
    dm.train_scenes = dm.val_scenes = scenes
    order = dm.train_dataloader().sampler.indices()
    assert {i // len(scenes) for i in order} == {0, 2}
    for batch, want in zip(dm.val_dataloader(), (collate(scenes[i:i + 4]) for i in range(0, 12, 4))):
        torch.testing.assert_close(batch.agent_position, want.agent_position)
