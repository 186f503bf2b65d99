"""Builders for the hostile-input suite (shared by its conftest and tests)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
from mamba_policy.data.replay_buffer import write_zarr

TASK = "metaworld/reach"
POINTS = 32
POLICY = ["policy.down_dims=[16,32,64]", "policy.diffusion_step_embed_dim=32", "policy.encoder_output_dim=16",
          "policy.state_mlp=[16,16]", f"policy.num_points={POINTS}", "policy.num_inference_steps=2"]
TRAIN = ["train.epochs=3", "train.batch_size=16", "train.warmup_steps=1", "train.eval_every=0",
         "train.checkpoint_every=1", "train.progress=false", "train.threads=1"]


def demo_arrays(lengths=(120, 90), points=POINTS, seed=0) -> tuple[dict, np.ndarray]:
    """Two episodes over three 100-step chunks, learnable enough to train on."""
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    state = rng.normal(size=(n, 9)).astype(np.float32)
    return {"point_cloud": (rng.normal(size=(n, points, 3)) * 0.1 + state[:, None, :3]).astype(np.float32),
            "state": state, "action": np.tanh(state[:, :4]).astype(np.float32)}, np.cumsum(lengths)


def write_demos(path: Path, task: str = TASK, **kwargs) -> Path:
    data, ends = demo_arrays(**kwargs)
    return write_zarr(path, data, ends, {"format": "mamba-policy demonstrations v1", "task_id": task})


def tree(root: Path) -> dict[str, tuple[int, int, bytes]]:
    """Every file under root with size, mtime and content hash: equal trees mean nothing was written."""
    import hashlib

    out = {}
    for p in sorted(Path(root).rglob("*")):
        if p.is_file():
            out[str(p.relative_to(root))] = (p.stat().st_size, p.stat().st_mtime_ns,
                                             hashlib.sha1(p.read_bytes()).digest())
        elif p.is_dir():
            out[str(p.relative_to(root)) + "/"] = (0, 0, b"")
    return out


def dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


