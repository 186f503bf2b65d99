"""Demonstration data: the zarr replay buffer, the window sampler and the torch dataset.

`ReplayBuffer`, `SequenceSampler` and `split_episodes` need only numpy and zarr; the torch pieces
(`PointCloudDataset`, `make_datasets`, `normalizer_data`) load torch on first use.
"""

from __future__ import annotations

from typing import Any

from .replay_buffer import ReplayBuffer, write_zarr
from .sampler import SequenceSampler, window_pads
from .split import SPLIT_SEED, split_episodes

_TORCH_NAMES = {"PointCloudDataset", "WindowSpec", "make_datasets", "normalizer_data"}

__all__ = [
    "ReplayBuffer", "SequenceSampler", "SPLIT_SEED", "split_episodes", "window_pads", "write_zarr",
    *sorted(_TORCH_NAMES),
]


def __getattr__(name: str) -> Any:
    if name in _TORCH_NAMES:
        from . import dataset

        return getattr(dataset, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
