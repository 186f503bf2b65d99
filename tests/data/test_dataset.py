"""Train/val split, the torch dataset's batches, and the normalizer's input."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from mamba_policy.data import (
    PointCloudDataset,
    ReplayBuffer,
    WindowSpec,
    make_datasets,
    normalizer_data,
    split_episodes,
    write_zarr,
)


def _buffer(lengths=(30, 25, 40, 20), points=64, channels=6, seed=0):
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    data = {
        "point_cloud": rng.normal(size=(n, points, channels)).astype(np.float32),
        "state": rng.normal(size=(n, 9)).astype(np.float32),
        "action": rng.uniform(-1, 1, size=(n, 4)).astype(np.float32),
        "full_state": rng.normal(size=(n, 39)).astype(np.float32),
    }
    return ReplayBuffer(data, np.cumsum(lengths))


def test_split_follows_dp3():
    train, val = split_episodes(10)  # 10 demos, val_ratio 0.02 -> 1 val episode
    expected_val = np.random.default_rng(42).choice(10, size=1, replace=False)
    assert val.tolist() == sorted(expected_val.tolist())
    assert len(train) == 9 and set(train) | set(val) == set(range(10))
    assert split_episodes(10)[1].tolist() == val.tolist()  # fixed seed
    assert split_episodes(1)[1].size == 0  # never every episode
    assert split_episodes(10, val_ratio=0.0)[1].size == 0
    train, val = split_episodes(100, max_train_episodes=90)  # DexArt: 2 val, 98 -> 90 train
    assert len(val) == 2 and len(train) == 90 and not set(train) & set(val)
    assert np.all(np.diff(train) > 0)
    assert len(split_episodes(20, val_ratio=0.5)[1]) == 10
    with pytest.raises(ValueError, match="val_ratio"):
        split_episodes(10, val_ratio=1.0)


def test_items_are_float32_windows_with_xyz_only_unless_colour_is_asked_for():
    buf = _buffer()
    ds = PointCloudDataset(buf, WindowSpec(horizon=4, n_obs_steps=2, n_action_steps=3))
    assert len(ds) == sum(L - 4 + 1 + 2 + 1 for L in (30, 25, 40, 20))
    item = ds[0]
    assert set(item) == {"point_cloud", "agent_pos", "action"}
    assert item["point_cloud"].shape == (4, 64, 3) and item["agent_pos"].shape == (4, 9)
    assert item["action"].shape == (4, 4) and all(v.dtype == torch.float32 for v in item.values())
    # window 0 starts one step before episode 0: frame 0 twice, then frames 1 and 2
    pc = buf.data["point_cloud"]
    assert torch.equal(item["point_cloud"], torch.from_numpy(pc[[0, 0, 1, 2], :, :3]))
    assert torch.equal(item["agent_pos"], torch.from_numpy(buf.data["state"][[0, 0, 1, 2]]))
    colour = PointCloudDataset(buf, use_pc_color=True)
    assert colour[0]["point_cloud"].shape == (4, 64, 6)
    assert ds.shapes == {"point_cloud": (64, 3), "agent_pos": (9,), "action": (4,)}
    with pytest.raises(ValueError, match="colour requested"):
        PointCloudDataset(_buffer(channels=3), use_pc_color=True)


def test_dataloader_batches_equal_the_single_items():
    ds = PointCloudDataset(_buffer())
    loader = DataLoader(ds, batch_size=16, shuffle=False)
    batch = next(iter(loader))
    assert batch["point_cloud"].shape == (16, 4, 64, 3)
    for j in (0, 7, 15):
        for key in batch:
            assert torch.equal(batch[key][j], ds[j][key])
    assert sum(len(b["action"]) for b in loader) == len(ds)  # every window once, no drop_last


def test_make_datasets_splits_by_episode_and_the_normalizer_sees_the_whole_buffer(tmp_path):
    buf = _buffer(lengths=(10,) * 10)
    path = write_zarr(tmp_path / "d.zarr", buf.data, buf.episode_ends)
    train, val = make_datasets(path, WindowSpec(4, 2, 3), max_train_episodes=5)
    assert val is not None and len(val.episodes) == 1 and len(train.episodes) == 5
    assert not set(train.episodes) & set(val.episodes)
    assert set(train.sampler.window_episode.tolist()) == set(train.episodes.tolist())
    stats = train.normalizer_data()
    assert {k: v.shape for k, v in stats.items()} == {
        "action": (100, 4), "agent_pos": (100, 9), "point_cloud": (100, 64, 3)
    }
    assert all(v.dtype == np.float32 for v in stats.values())
    assert np.array_equal(stats["agent_pos"], buf.data["state"])
    assert normalizer_data(buf, use_pc_color=True)["point_cloud"].shape == (100, 64, 6)
    with pytest.raises(ValueError, match="no array data/state"):
        PointCloudDataset(ReplayBuffer({"point_cloud": buf.data["point_cloud"],
                                        "action": buf.data["action"]}, buf.episode_ends))


def test_loader_throughput_is_far_above_training_speed():
    """The benchmark (benchmarks/data_loader.py) wants >= 5000 windows/s; this loose check guards it."""
    ds = PointCloudDataset(_buffer(lengths=(200,) * 20, points=512, channels=3))
    loader = DataLoader(ds, batch_size=128, shuffle=True)
    next(iter(loader))
    t0 = time.perf_counter()
    n = sum(len(b["action"]) for b in loader)
    rate = n / (time.perf_counter() - t0)
    assert rate > 2000, f"{rate:.0f} windows/s"
