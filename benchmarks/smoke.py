"""What the benchmarks' ``--smoke`` runs share: one torch thread and a tiny untrained policy or checkpoint.

``--smoke`` runs a benchmark end to end at sizes that take seconds, so tests/test_benchmarks_smoke.py can
run every script the docs quote and a renamed API fails there instead of in the next user's hands. Its
numbers mean nothing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

TASK = "metaworld/drawer-open"
POINTS = 32
EPISODE_STEPS = 12  # four chunks of three actions: every join and queue path runs, the task never ends
TINY = ["down_dims=[16,32,64]", "diffusion_step_embed_dim=32", "encoder_output_dim=16", "state_mlp=[16,16]"]


def one_thread() -> None:
    """Smoke runs share the machine with the test suite: one torch thread, whatever the default."""
    import torch

    torch.set_num_threads(1)


def tiny_policy(task: str = TASK, points: int = POINTS, preset: str = "mamba_policy_small", extra=()):
    """An untrained policy of the task's shapes, its normaliser fitted wide enough (±2 m, ±2 state units) that
    the server's range check accepts any observation of the simulated scene."""
    import torch

    from mamba_policy.config import load_policy_config
    from mamba_policy.policies import make_policy

    config = load_policy_config(preset, [f"num_points={points}", *TINY, *extra], task=task)
    torch.manual_seed(0)
    policy = make_policy(config)
    rng = np.random.default_rng(0)
    policy.normalizer.fit({
        "point_cloud": rng.uniform(-2, 2, (256, 3)).astype(np.float32),
        "agent_pos": rng.uniform(-2, 2, (256, config.state_dim)).astype(np.float32),
        "action": rng.uniform(-1, 1, (256, config.action_dim)).astype(np.float32),
    })
    return policy.eval()


def tiny_checkpoint(directory: str | Path, task: str = TASK, points: int = POINTS) -> Path:
    """:func:`tiny_policy` saved as a checkpoint folder, for the scripts that load one."""
    return Path(tiny_policy(task, points).save_pretrained(Path(directory)))
