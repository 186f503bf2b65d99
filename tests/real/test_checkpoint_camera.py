"""A policy trained on recorded data keeps the dataset's camera config and hash in its checkpoint."""

import json

import numpy as np

from mamba_policy.real import CameraConfig, CropBox, Intrinsics, pose_matrix
from mamba_policy.real.recorder import Recorder

TINY = ["policy.down_dims=[16,32,64]", "policy.diffusion_step_embed_dim=32", "policy.encoder_output_dim=16",
        "policy.state_mlp=[16,16]", "policy.num_points=32"]


CAMERA = CameraConfig(Intrinsics(32, 24, 25.0, 25.0, 15.5, 11.5), pose_matrix(np.diag([1.0, -1, -1]), [0, 0, 1]),
                      crop=CropBox((-1, -1, -0.1), (1, 1, 0.8)), num_points=32)


def _train_on_recorded(tmp_path, cam):
    """A tiny policy trained one epoch on two recorded episodes; its checkpoint."""
    from mamba_policy.train import load_run_config, train

    rng = np.random.default_rng(0)
    rec = Recorder(tmp_path / "demos.zarr", cam)
    for _ in range(2):
        for t in range(12):
            state = rng.normal(size=9)
            rec.add(rng.integers(400, 1000, (24, 32)).astype(np.uint16), state, state[:4], 0.1 * t)
        rec.end_episode()
    rec.close()  # the episodes are written in the background: wait for them
    run = load_run_config("metaworld/reach", "mamba_policy_small", "cpu",
                          [*TINY, "train.epochs=1", "train.batch_size=8", "train.eval_every=0",
                           "train.checkpoint_every=1", "train.progress=false"], data=str(tmp_path / "demos.zarr"))
    return train(run, tmp_path / "run")["checkpoint"]


def test_checkpoint_records_the_camera(tmp_path):
    from mamba_policy.policy import DiffusionPolicy

    ckpt = _train_on_recorded(tmp_path, CAMERA)
    meta = json.loads((tmp_path / "run" / "checkpoints" / "last" / "config.json").read_text())
    assert meta["camera_config_hash"] == CAMERA.hash()
    assert CameraConfig.from_attrs(meta) == CAMERA
    DiffusionPolicy.from_pretrained(ckpt)  # still a valid checkpoint


def test_the_runner_refuses_a_robot_whose_camera_is_not_the_checkpoints(tmp_path):
    import pytest

    from mamba_policy.deploy.runner import CameraMismatchError, Runner
    from mamba_policy.deploy.safety import SafetyConfig
    from mamba_policy.deploy.server import InProcessClient, PolicyService
    from mamba_policy.policy import DiffusionPolicy

    cam = CAMERA
    ckpt = _train_on_recorded(tmp_path, cam)
    service = PolicyService(DiffusionPolicy.from_pretrained(ckpt), checkpoint=ckpt)

    class Arm:
        control_period = 0.1

        def __init__(self, camera):
            self.camera_config, self.sent = camera, []

        def send_action(self, a):
            self.sent.append(a)

        def current_action(self):
            return np.zeros(dim)

    try:
        client = InProcessClient(service)
        hello = client.connect()
        assert hello["preprocessing"]["camera_config_hash"] == cam.hash()
        dim = hello["action_dim"]
        limits = SafetyConfig([-10.0] * dim, [10.0] * dim, 1.0, "absolute")
        assert Runner(client, Arm(cam), limits).camera_hash == cam.hash()
        moved = Arm(cam.replace(T_base_cam=pose_matrix(np.diag([1.0, -1, -1]), [0, 0, 1.05])))
        with pytest.raises(CameraMismatchError, match=cam.hash()):
            Runner(client, moved, limits)
        assert moved.sent == []
        with pytest.raises(CameraMismatchError):
            Runner(client, Arm(cam.replace(min_neighbours=3).hash()), limits)  # a hash string works too
    finally:
        service.close()
