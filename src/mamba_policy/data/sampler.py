"""Fixed-length windows over episodes, with DP3's padding semantics (docs/reference.md §5.2).

A window of `horizon` steps starts at s in [-pad_before, L - horizon + pad_after] within an episode of
length L, so an episode gives L - horizon + pad_before + pad_after + 1 windows. Positions outside the
episode repeat its first or last frame (edge replication), for every array, actions included. All windows
are precomputed as a (W, horizon) table of buffer rows, so a batch is one fancy-indexing operation.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np


def window_pads(horizon: int, n_obs_steps: int, n_action_steps: int) -> tuple[int, int]:
    """DP3's pads: To - 1 before and Ta - 1 after, each clipped to [0, horizon - 1]."""
    if horizon <= 0 or n_obs_steps <= 0 or n_action_steps <= 0:
        raise ValueError(
            f"horizon, n_obs_steps and n_action_steps must be positive, got {horizon}, {n_obs_steps}, "
            f"{n_action_steps}"
        )
    clip = lambda p: int(min(max(p, 0), horizon - 1))  # noqa: E731
    return clip(n_obs_steps - 1), clip(n_action_steps - 1)


class SequenceSampler:
    """All windows of the selected episodes, as rows into the replay buffer's arrays."""

    def __init__(
        self,
        episode_ends: np.ndarray,
        horizon: int,
        pad_before: int = 0,
        pad_after: int = 0,
        episodes: Sequence[int] | None = None,
    ) -> None:
        ends = np.asarray(episode_ends, dtype=np.int64)
        if horizon <= 0:
            raise ValueError(f"horizon must be positive, got {horizon}")
        self.horizon = int(horizon)
        self.pad_before = int(min(max(pad_before, 0), horizon - 1))
        self.pad_after = int(min(max(pad_after, 0), horizon - 1))
        starts = np.concatenate([[0], ends[:-1]])
        chosen = np.arange(len(ends)) if episodes is None else np.asarray(episodes, dtype=np.int64)
        if chosen.size and (chosen.min() < 0 or chosen.max() >= len(ends)):
            raise ValueError(f"episode indices {chosen.tolist()} out of range for {len(ends)} episodes")
        offsets = np.arange(self.horizon)
        tables, owners = [], []
        for e in chosen:
            length = int(ends[e] - starts[e])
            first = -self.pad_before
            last = length - self.horizon + self.pad_after
            # An episode too short for even one window with these pads still gives one window: it starts
            # at -pad_before and replicates the last frame for longer than pad_after.
            last = max(last, first)
            s = np.arange(first, last + 1)[:, None] + offsets[None, :]
            tables.append(np.clip(s, 0, length - 1) + starts[e])
            owners.append(np.full(len(s), e))
        self.indices = (
            np.concatenate(tables).astype(np.int64) if tables else np.zeros((0, self.horizon), np.int64)
        )
        self.window_episode = np.concatenate(owners).astype(np.int64) if owners else np.zeros(0, np.int64)

    def __len__(self) -> int:
        return int(self.indices.shape[0])

    def rows(self, window: int | np.ndarray) -> np.ndarray:
        """Buffer rows of one window (horizon,) or of several windows (B, horizon)."""
        return self.indices[window]

    def sample(self, data: Mapping[str, np.ndarray], window: int | np.ndarray) -> dict[str, np.ndarray]:
        """Arrays of one window (horizon, ...) or a batch of windows (B, horizon, ...)."""
        rows = self.indices[window]
        return {k: v[rows] for k, v in data.items()}
