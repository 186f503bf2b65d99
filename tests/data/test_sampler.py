"""Window sampler: DP3's window count, padding by edge replication, short episodes."""

from __future__ import annotations

import numpy as np
import pytest

from mamba_policy.data import SequenceSampler, window_pads


def reference_windows(lengths, horizon, pad_before, pad_after):
    """DP3's enumeration written out plainly: every start in [-pad_before, L - T + pad_after]."""
    out, start = [], 0
    for length in lengths:
        for s in range(-pad_before, length - horizon + pad_after + 1):
            out.append([start + min(max(s + k, 0), length - 1) for k in range(horizon)])
        start += length
    return np.array(out).reshape(-1, horizon)


def test_window_count_is_L_minus_T_plus_pads_plus_one():
    lengths = [7, 12, 5]
    ends = np.cumsum(lengths)
    pb, pa = window_pads(horizon=4, n_obs_steps=2, n_action_steps=3)  # paper default: pads 1 and 2
    assert (pb, pa) == (1, 2)
    sampler = SequenceSampler(ends, 4, pb, pa)
    assert len(sampler) == sum(L - 4 + pb + pa + 1 for L in lengths)
    assert np.bincount(sampler.window_episode).tolist() == [L - 4 + pb + pa + 1 for L in lengths]


@pytest.mark.parametrize("horizon, pb, pa", [(4, 1, 3), (16, 1, 15), (8, 0, 0), (4, 3, 3)])
def test_windows_match_the_reference_enumeration(horizon, pb, pa):
    lengths = [20, 16, 31, 18]
    sampler = SequenceSampler(np.cumsum(lengths), horizon, pb, pa)
    assert np.array_equal(sampler.indices, reference_windows(lengths, horizon, pb, pa))


def test_padding_replicates_the_episode_edges_and_never_crosses_episodes():
    lengths = [6, 4]
    ends = np.cumsum(lengths)
    data = {"x": np.arange(10, dtype=np.float32)[:, None] * np.ones((1, 2), np.float32)}
    sampler = SequenceSampler(ends, horizon=4, pad_before=1, pad_after=3)
    first = sampler.sample(data, 0)["x"][:, 0]
    assert first.tolist() == [0, 0, 1, 2]  # one step before the start repeats frame 0
    last_of_first_episode = sampler.sample(data, int(np.flatnonzero(sampler.window_episode == 0)[-1]))["x"][:, 0]
    assert last_of_first_episode.tolist() == [5, 5, 5, 5]  # starts at L-T+pad_after = 5, then repeats 5
    second = sampler.sample(data, int(np.flatnonzero(sampler.window_episode == 1)[0]))["x"][:, 0]
    assert second.tolist() == [6, 6, 7, 8]
    episode_of_row = np.searchsorted(ends, sampler.indices, side="right")
    assert np.all(episode_of_row == sampler.window_episode[:, None])
    batch = sampler.sample(data, np.array([0, 1, 2]))
    assert batch["x"].shape == (3, 4, 2)


def test_episodes_shorter_than_the_horizon_still_give_windows():
    # DP3's formula gives L - T + pb + pa + 1 windows; with T = 16 and pads 1 / 7 an episode of 3 steps
    # would give none. We keep one window that starts at -pad_before and repeats the last frame.
    lengths = [3, 30, 1]
    sampler = SequenceSampler(np.cumsum(lengths), horizon=16, pad_before=1, pad_after=7)
    counts = np.bincount(sampler.window_episode, minlength=3).tolist()
    assert counts == [1, 30 - 16 + 1 + 7 + 1, 1]
    short = sampler.indices[sampler.window_episode == 0][0]
    assert short.tolist() == [0, 0, 1] + [2] * 13
    assert sampler.indices[sampler.window_episode == 2][0].tolist() == [33] * 16
    # With the paper's pads (1 and 2 on a horizon of 4) even a 1-step episode has one regular window.
    one = SequenceSampler(np.array([1]), horizon=4, pad_before=1, pad_after=2)
    assert len(one) == 1 and one.indices[0].tolist() == [0, 0, 0, 0]


def test_pads_are_clipped_to_the_horizon_and_episode_selection_works():
    assert window_pads(horizon=4, n_obs_steps=8, n_action_steps=8) == (3, 3)
    with pytest.raises(ValueError, match="positive"):
        window_pads(0, 2, 3)
    sampler = SequenceSampler(np.array([5, 9, 14]), 4, 10, 10, episodes=[2])
    assert (sampler.pad_before, sampler.pad_after) == (3, 3)
    assert set(sampler.window_episode.tolist()) == {2}
    assert sampler.indices.min() >= 9
    with pytest.raises(ValueError, match="out of range"):
        SequenceSampler(np.array([5, 9]), 4, episodes=[2])
