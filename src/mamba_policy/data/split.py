"""Train/val split by episode with a fixed seed, as DP3 (docs/reference.md §5.2)."""

from __future__ import annotations

import numpy as np

SPLIT_SEED = 42  # fixed, as DP3; the training seed varies independently


def split_episodes(
    n_episodes: int,
    val_ratio: float = 0.02,
    seed: int = SPLIT_SEED,
    max_train_episodes: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Episode indices (train, val), both sorted.

    val = max(1, round(E * val_ratio)) episodes, at most E - 1 (none when val_ratio <= 0 or E == 1), drawn
    by ``numpy.random.default_rng(seed)``; the rest train, down-sampled to `max_train_episodes` with a
    fresh generator of the same seed (DP3's get_val_mask / downsample_mask).
    """
    if n_episodes <= 0:
        raise ValueError(f"need at least one episode to split, got {n_episodes}")
    if not 0.0 <= val_ratio < 1.0:
        raise ValueError(f"val_ratio must be in [0, 1), got {val_ratio}")
    is_val = np.zeros(n_episodes, dtype=bool)
    if val_ratio > 0:
        n_val = min(max(1, round(n_episodes * val_ratio)), n_episodes - 1)
        if n_val > 0:
            is_val[np.random.default_rng(seed).choice(n_episodes, size=n_val, replace=False)] = True
    train = np.flatnonzero(~is_val)
    if max_train_episodes is not None:
        if max_train_episodes <= 0:
            raise ValueError(f"max_train_episodes must be positive, got {max_train_episodes}")
        if len(train) > max_train_episodes:
            pick = np.random.default_rng(seed).choice(len(train), size=max_train_episodes, replace=False)
            train = np.sort(train[pick])
    return train, np.flatnonzero(is_val)
