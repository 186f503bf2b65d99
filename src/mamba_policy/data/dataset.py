"""Training windows as a torch Dataset, the train/val split by episode, and the normalizer's input.

Batch keys follow the project's names: ``point_cloud`` (T, P, 3) — xyz only unless colour is asked
for —, ``agent_pos`` (T, Ds) from the file's ``state`` array, ``action`` (T, Da); all float32.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from .replay_buffer import ReplayBuffer
from .sampler import SequenceSampler, window_pads
from .split import SPLIT_SEED, split_episodes

# File array -> batch key.
FILE_KEYS = {"point_cloud": "point_cloud", "agent_pos": "state", "action": "action"}


def normalizer_data(buffer: ReplayBuffer, use_pc_color: bool = False) -> dict[str, np.ndarray]:
    """Whole-buffer arrays (val episodes included, as DP3) keyed like batches, for fitting the normalizer.

    ``{"action": (N, Da), "agent_pos": (N, Ds), "point_cloud": (N, P, 3 or 6)}``, float32, no copies
    beyond the dtype cast.
    """
    out = {key: buffer.data[name] for key, name in FILE_KEYS.items()}
    out["point_cloud"] = _pc_channels(out["point_cloud"], use_pc_color, buffer.path)
    out = {k: np.asarray(v, dtype=np.float32) for k, v in out.items()}
    for key in ("action", "agent_pos", "point_cloud"):
        check_outliers(buffer, FILE_KEYS[key], out[key])
    return out


OUTLIER_FACTOR = 1000.0  # times the central 98 % range (at least 1): a sensor glitch, not a motion


def check_outliers(buffer: ReplayBuffer, name: str, values: np.ndarray) -> None:
    """Refuse a value so far outside the rest that the limits normaliser would squash every real value of
    its dimension into a point (a single 1e30 action maps all others to -1), naming step and episode."""
    flat = values.reshape(-1, values.shape[-1])
    per_step = flat.shape[0] // max(1, values.shape[0])
    lo, mid, hi = np.percentile(flat, [1, 50, 99], axis=0)
    limit = OUTLIER_FACTOR * np.maximum(hi - lo, 1.0)
    bad = np.abs(flat - mid) > limit
    if bad.any():
        row, dim = (int(i[0]) for i in np.nonzero(bad))
        step = row // per_step
        episode = int(np.searchsorted(buffer.episode_ends, step, side="right"))
        raise ValueError(f"{buffer.path}: array data/{name} has an outlier {flat[row, dim]:.3g} at step {step} "
                         f"(episode {episode}, dimension {dim}); the other values lie within "
                         f"[{lo[dim]:.3g}, {hi[dim]:.3g}], and normalising to its range would flatten them")


def _pc_channels(pc: np.ndarray, use_pc_color: bool, path: str) -> np.ndarray:
    if pc.ndim != 3 or pc.shape[-1] not in (3, 6):
        raise ValueError(f"{path}: array data/point_cloud must be (N, P, 3) or (N, P, 6), got {pc.shape}")
    if use_pc_color:
        if pc.shape[-1] != 6:
            raise ValueError(f"{path}: colour requested but data/point_cloud has only xyz ({pc.shape})")
        return pc
    return pc[..., :3]


@dataclass(frozen=True)
class WindowSpec:
    """Horizon T, observation steps To and action steps Ta (paper default 4 / 2 / 3)."""

    horizon: int = 4
    n_obs_steps: int = 2
    n_action_steps: int = 3


class PointCloudDataset(Dataset):
    """Windows of a replay buffer's episodes as dicts of float32 tensors.

    Supports batched fetching (``__getitems__``), so a DataLoader with ``batch_size=128`` does one gather
    per array per batch instead of 128.
    """

    def __init__(
        self,
        buffer: ReplayBuffer,
        window: WindowSpec = WindowSpec(),
        episodes: Sequence[int] | None = None,
        use_pc_color: bool = False,
    ) -> None:
        missing = [name for name in FILE_KEYS.values() if name not in buffer.data]
        if missing:
            raise ValueError(f"{buffer.path} has no array data/{missing[0]} (needed for training)")
        self.buffer = buffer
        self.window = window
        self.use_pc_color = use_pc_color
        self.episodes = np.arange(buffer.n_episodes) if episodes is None else np.asarray(episodes, np.int64)
        pad_before, pad_after = window_pads(window.horizon, window.n_obs_steps, window.n_action_steps)
        self.sampler = SequenceSampler(
            buffer.episode_ends, window.horizon, pad_before, pad_after, episodes=self.episodes
        )
        # float32 views (no copy when the file already stores float32), colour stripped up front.
        self._arrays = {
            key: np.ascontiguousarray(
                _pc_channels(buffer.data[name], use_pc_color, buffer.path) if key == "point_cloud"
                else buffer.data[name],
                dtype=np.float32,
            )
            for key, name in FILE_KEYS.items()
        }

    def __len__(self) -> int:
        return len(self.sampler)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(v) for k, v in self.sampler.sample(self._arrays, int(i)).items()}

    def __getitems__(self, indices: Sequence[int]) -> list[dict[str, torch.Tensor]]:
        """One gather for the whole batch, then per-sample views (the default collate stacks them)."""
        batch = self.get_batch(np.asarray(indices, dtype=np.int64))
        return [{k: v[j] for k, v in batch.items()} for j in range(len(indices))]

    def get_batch(self, indices: np.ndarray) -> dict[str, torch.Tensor]:
        """Batched windows (B, T, ...) without a DataLoader."""
        return {k: torch.from_numpy(v) for k, v in self.sampler.sample(self._arrays, indices).items()}

    def normalizer_data(self) -> dict[str, np.ndarray]:
        """Whole-buffer arrays for the normalizer (all episodes, not only this split's)."""
        return normalizer_data(self.buffer, self.use_pc_color)

    @property
    def shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-step shape of each key, e.g. {"point_cloud": (512, 3), "agent_pos": (9,), "action": (4,)}."""
        return {k: tuple(v.shape[1:]) for k, v in self._arrays.items()}


def make_datasets(
    path: str | os.PathLike | ReplayBuffer,
    window: WindowSpec = WindowSpec(),
    val_ratio: float = 0.02,
    max_train_episodes: int | None = None,
    use_pc_color: bool = False,
    seed: int = SPLIT_SEED,
) -> tuple[PointCloudDataset, PointCloudDataset | None]:
    """Load a demo file once and split it by episode into (train, val); val is None when empty."""
    buffer = path if isinstance(path, ReplayBuffer) else ReplayBuffer.load(path, keys=list(FILE_KEYS.values()))
    train_eps, val_eps = split_episodes(buffer.n_episodes, val_ratio, seed, max_train_episodes)
    train = PointCloudDataset(buffer, window, train_eps, use_pc_color)
    val = PointCloudDataset(buffer, window, val_eps, use_pc_color) if len(val_eps) else None
    return train, val
