"""A policy trained on recorded data keeps the dataset's camera config and hash in its checkpoint."""

import json

import numpy as np

from mamba_policy.real import CameraConfig, CropBox, Intrinsics, pose_matrix
from mamba_policy.real.recorder import Recorder

TINY = ["policy.down_dims=[16,32,64]", "policy.diffusion_step_embed_dim=32", "policy.encoder_output_dim=16",
        "policy.state_mlp=[16,16]", "policy.num_points=32"]


def test_checkpoint_records_the_camera(tmp_path):
    from mamba_policy.policy import DiffusionPolicy
    from mamba_policy.train import load_run_config, train

    cam = CameraConfig(Intrinsics(32, 24, 25.0, 25.0, 15.5, 11.5), pose_matrix(np.diag([1.0, -1, -1]), [0, 0, 1]),
                       crop=CropBox((-1, -1, -0.1), (1, 1, 0.8)), num_points=32)
    rng = np.random.default_rng(0)
    rec = Recorder(tmp_path / "demos.zarr", cam)
    for _ in range(2):
        for t in range(12):
            state = rng.normal(size=9)
            rec.add(rng.integers(400, 1000, (24, 32)).astype(np.uint16), state, state[:4], 0.1 * t)
        rec.end_episode()
    run = load_run_config("metaworld/reach", "mamba_policy_small", "cpu",
                          [*TINY, "train.epochs=1", "train.batch_size=8", "train.eval_every=0",
                           "train.checkpoint_every=1", "train.progress=false"], data=str(tmp_path / "demos.zarr"))
    summary = train(run, tmp_path / "run")
    meta = json.loads((tmp_path / "run" / "checkpoints" / "last" / "config.json").read_text())
    assert meta["camera_config_hash"] == cam.hash()
    assert CameraConfig.from_attrs(meta) == cam
    DiffusionPolicy.from_pretrained(summary["checkpoint"])  # still a valid checkpoint
