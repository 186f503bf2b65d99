"""One expert rollout, as every suite's demo runner returns it and `mamba_policy.collect` stores it.

It lives with the data, below the suites and collect, so that a suite module never imports the collection
job that drives it, and collecting or reading demos never imports a simulator."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Episode:
    """One expert rollout: observations before each action, and the action taken."""

    seed: int
    point_cloud: np.ndarray  # (L, P, 3|6)
    state: np.ndarray  # (L, 9) MetaWorld, (L, 24) Adroit
    full_state: np.ndarray  # (L, 39) MetaWorld, the suite's observation vector for Adroit
    action: np.ndarray  # (L, action_dim)
    success_steps: int  # steps on which info["success"] was true
    success: bool = False  # the suite's keep rule (see `mamba_policy.collect`)
    seconds: float = 0.0  # wall time of the episode, expert included

    @property
    def length(self) -> int:
        return int(self.action.shape[0])


__all__ = ["Episode"]
