"""A torch policy as the model behind a :class:`~.server.PolicyService`: numpy in and out.

The service itself needs no torch (an exported policy, ``mamba_policy.edge``, serves through it on a robot
computer); what it asks of its model is this: the config, the normaliser's statistics, a noise generator per
session and a trajectory from observations, noise and the committed actions to inpaint.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


class TorchEngine:
    """``policy`` sampled by the deployment backend ``backend`` (``deploy.fast.make_sampler``)."""

    checkpoint_sha256 = None  # the service hashes the checkpoint folder it is given

    def __init__(self, policy, backend: str = "torch", precision: str = "fp32", threads: int | None = None) -> None:
        from .fast import make_sampler

        self.policy = policy.eval()
        self.sampler = make_sampler(policy, backend, precision, threads)
        self.config = policy.config
        self.backend, self.precision = backend, precision

    def stats(self, key: str) -> dict[str, np.ndarray]:
        """The normaliser's statistics of ``key`` as float64 arrays (KeyError when it has none)."""
        return {k: v.detach().cpu().double().numpy() for k, v in self.policy.normalizer.stats(key).items()}

    def generator(self, seed: int | None = None) -> torch.Generator:
        g = torch.Generator()
        if seed is None:
            g.seed()
        else:
            g.manual_seed(int(seed))
        return g

    def noise(self, generator: torch.Generator, shape: tuple[int, ...]) -> np.ndarray:
        return torch.randn(shape, generator=generator).numpy()

    @torch.inference_mode()
    def trajectory(self, obs: dict[str, np.ndarray], noise: np.ndarray, known: np.ndarray | None = None,
                   mask: np.ndarray | None = None) -> np.ndarray:
        """(1, To, ...) observations and (1, T, Da) noise → the (1, T, Da) trajectory, unnormalised."""
        def t(a: Any):
            return None if a is None else torch.from_numpy(np.ascontiguousarray(a))
        batch = {k: t(v.astype(np.float32)) for k, v in obs.items()}
        return self.sampler.predict_trajectory(batch, noise=t(noise), known=t(known), mask=t(mask)).cpu().numpy()
