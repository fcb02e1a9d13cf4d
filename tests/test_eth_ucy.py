"""ETH/UCY reader: the standard window counts, Scene conventions, causal motion fields."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from imr.constants import ETH_UCY_NUM_HISTORY, ObjectType, TrackCategory
from imr.data import eth_ucy
from imr.data.scene import SceneError

# README of shared/data/eth_ucy and issue 11: pedestrian trajectories scored on each test split,
# per protocol (Social-GAN's: windows with >= 2 pedestrians; the peers': every pedestrian).
TEST_TRAJECTORIES = {
    "sgan": {"eth": 181, "hotel": 1053, "univ": 24334, "zara1": 2253, "zara2": 5833},
    "peers": {"eth": 364, "hotel": 1197, "univ": 24334, "zara1": 2356, "zara2": 5910},
}


@pytest.fixture(scope="module")
def root(shared_data: Path) -> Path:
    d = shared_data / "eth_ucy"
    if not d.is_dir():
        pytest.skip(f"no ETH/UCY data at {d}")
    return d


@pytest.mark.parametrize("scene", eth_ucy.ETH_UCY_SCENES)
def test_test_split_counts_match_both_protocols(root: Path, scene: str):
    by = {p: eth_ucy.read_split(root, scene, "test", protocol=p) for p in eth_ucy.PROTOCOLS}
    for protocol, scenes in by.items():
        n_traj = sum(s.agents.num_agents for s in scenes)
        assert n_traj == TEST_TRAJECTORIES[protocol][scene], protocol
        assert eth_ucy.count_windows(root, scene, "test", protocol) == (len(scenes), n_traj)
        assert len({s.scenario_id for s in scenes}) == len(scenes)
    assert all(s.agents.num_agents > 1 for s in by["sgan"])
    # sgan's windows are exactly the peers' windows with >= 2 pedestrians (one cache serves both)
    sub = [s for s in by["peers"] if eth_ucy.keep_window(s.agents.num_agents, "sgan")]
    assert [s.scenario_id for s in sub] == [s.scenario_id for s in by["sgan"]]
    assert all(np.array_equal(a.agents.position, b.agents.position) for a, b in zip(sub, by["sgan"]))


def test_default_protocol_is_the_peers_and_unknown_is_named(root: Path):
    assert eth_ucy.DEFAULT_PROTOCOL == "peers"
    assert eth_ucy.count_windows(root, "eth", "test") == eth_ucy.count_windows(root, "eth", "test", "peers")
    with pytest.raises(ValueError, match="unknown ETH/UCY protocol 'trajnet'"):
        eth_ucy.count_windows(root, "eth", "test", "trajnet")
    assert eth_ucy.keep_window(1, "peers") and not eth_ucy.keep_window(1, "sgan")


def test_every_track_is_contiguous_so_frame_and_annotation_windows_agree(root: Path):
    """The peers index time by frame id, this reader by annotated frame: equal iff no track has a gap."""
    for f in sorted(root.glob("*/*/*.txt")):  # all 15 splits
        rows = np.loadtxt(f)
        order = np.lexsort((rows[:, 0], rows[:, 1]))
        ped, frame = rows[order, 1], rows[order, 0]
        same = ped[1:] == ped[:-1]
        assert np.all(np.diff(frame)[same] == eth_ucy.ETH_UCY_FRAME_STEP), f


def _brute_force_windows(path: Path, min_peds: int) -> dict[int, set[int]]:
    """Both rules written the slow, obvious way: start frame -> pedestrians."""
    rows = np.loadtxt(path)
    frames = sorted({int(round(f)) for f in rows[:, 0]})
    by_frame: dict[int, set[int]] = {}
    for f, p in rows[:, :2]:
        by_frame.setdefault(int(round(f)), set()).add(int(round(p)))
    out = {}
    for i in range(len(frames) - 19):
        peds = set.intersection(*(by_frame[f] for f in frames[i : i + 20]))
        if len(peds) >= min_peds:
            out[frames[i]] = peds
    return out


@pytest.mark.parametrize("protocol", eth_ucy.PROTOCOLS)
def test_windows_equal_brute_force(root: Path, protocol: str):
    path = root / "eth" / "test" / "biwi_eth.txt"
    expected = _brute_force_windows(path, {"sgan": 2, "peers": 1}[protocol])
    scenes = eth_ucy.read_file(path, protocol=protocol)
    got = {int(s.scenario_id.rsplit("_", 1)[1]): {int(t) for t in s.agents.track_id} for s in scenes}
    assert got == expected


def test_scene_conventions_and_positions(root: Path):
    path = root / "zara1" / "test" / "crowds_zara01.txt"
    rows = np.loadtxt(path)
    lookup = {(int(round(f)), int(round(p))): (x, y) for f, p, x, y in rows}
    frames = np.unique(np.rint(rows[:, 0]).astype(int))
    scenes = eth_ucy.read_file(path)
    s = scenes[len(scenes) // 2]
    assert s.city == "zara1" and s.focal_index == -1 and s.av_index == -1
    assert s.num_history == ETH_UCY_NUM_HISTORY and s.agents.num_steps == 20 and s.num_future == 12
    assert s.freq_hz == 2.5 and s.map.num_polygons == 0
    assert (s.agents.type == ObjectType.PEDESTRIAN).all()
    assert (s.agents.category == TrackCategory.SCORED_TRACK).all() and s.agents.valid.all()
    start = int(s.scenario_id.rsplit("_", 1)[1])
    win = frames[np.searchsorted(frames, start) + np.arange(20)]
    for a, tid in enumerate(s.agents.track_id):
        xy = np.array([lookup[(int(f), int(tid))] for f in win])
        np.testing.assert_array_equal(s.agents.position[a], xy)


def test_motion_is_causal_and_metric():
    # a walker at 1.25 m/s along +y, standing still for the first 3 steps
    t = np.arange(20)
    y = np.where(t < 3, 0.0, (t - 2) * 0.5)
    pos = np.stack([np.zeros(20), y], -1)[None]  # [1, 20, 2]
    frames = (t * 10)[None]
    vel, heading = eth_ucy.motion(pos, frames)
    np.testing.assert_allclose(vel[0, 3:, 1], 1.25)
    np.testing.assert_allclose(vel[0, :3], 0.0)
    np.testing.assert_allclose(heading[0], math.pi / 2)  # rest start takes the first moving heading
    # changing the future never changes observed rows
    pos2 = pos.copy()
    pos2[0, ETH_UCY_NUM_HISTORY:, 0] += np.arange(12) * 3.0
    vel2, heading2 = eth_ucy.motion(pos2, frames)
    np.testing.assert_array_equal(vel2[:, :ETH_UCY_NUM_HISTORY], vel[:, :ETH_UCY_NUM_HISTORY])
    np.testing.assert_array_equal(heading2[:, :ETH_UCY_NUM_HISTORY], heading[:, :ETH_UCY_NUM_HISTORY])
    # a missing frame doubles dt: speed comes from the real frame ids
    frames_gap = frames.copy()
    frames_gap[0, 10:] += 10
    vel3, _ = eth_ucy.motion(pos, frames_gap)
    np.testing.assert_allclose(vel3[0, 10, 1], 0.625)


def test_heading_held_at_rest():
    # moves east, stops, then stays: heading stays east
    x = np.minimum(np.arange(20), 5) * 0.4
    pos = np.stack([x, np.zeros(20)], -1)[None]
    _, heading = eth_ucy.motion(pos, (np.arange(20) * 10)[None])
    np.testing.assert_allclose(heading[0], 0.0)


def test_bad_file_is_named(tmp_path: Path):
    bad = tmp_path / "s" / "test" / "bad.txt"
    bad.parent.mkdir(parents=True)
    bad.write_text("10\t1\t0.5\n20\t1\t0.6\n")
    with pytest.raises(SceneError, match="bad.txt"):
        eth_ucy.read_file(bad)
    dup = tmp_path / "s" / "test" / "dup.txt"
    dup.write_text("10\t1\t0.5\t1\n10\t1\t0.6\t1\n")
    with pytest.raises(SceneError, match="appears twice"):
        eth_ucy.read_file(dup)
    with pytest.raises(ValueError, match="unknown ETH/UCY scene"):
        eth_ucy.read_split(tmp_path, "nowhere", "test")
