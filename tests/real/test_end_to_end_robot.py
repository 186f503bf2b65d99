"""From a robot's bag to a policy driving the robot, with no simulator anywhere.

A Franka-like recording (a 9-D joint state at 500 Hz, an 8-D joint command at 100 Hz, compressedDepth at
30 Hz logged 40 ms after each frame's capture, two episodes) is imported, trained tiny with no --task,
served on loopback, and a replay robot that plays the recorded frames and states back is driven by the
Runner. What reaches the robot has the policy's 8 dimensions and lies inside the recorded range; every state
the policy saw was captured within 5 ms of its frame.
"""

import json
import threading
import time

import numpy as np
import pytest

from mamba_policy.data.replay_buffer import ReplayBuffer
from mamba_policy.deploy.client import PolicyClient
from mamba_policy.deploy.runner import Observation, Runner, RunnerConfig
from mamba_policy.deploy.safety import SafetyConfig
from mamba_policy.deploy.server import PolicyServer, PolicyService
from mamba_policy.policy import DiffusionPolicy
from mamba_policy.real.camera import CameraConfig, Intrinsics
from mamba_policy.real.cloud import CropBox, depth_to_cloud
from mamba_policy.real.rosbag import import_rosbag
from mamba_policy.train import train
from mamba_policy.train.config import load_recorded_run_config

from real_writers import write_capture_bag

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]

FRAME_HZ, STATE_HZ, COMMAND_HZ, LOG_DELAY = 30.0, 500.0, 100.0, 0.040
SECONDS = 1.2  # per episode
DEPTH_TOPIC = "/camera/depth/image_rect_raw/compressedDepth"
# Franka Panda joint limits (rad) and the gripper's width (m): the robot's own limits, not the data's
Q_LOW = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973, 0.0]
Q_HIGH = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973, 0.08]
MAX_DELTA = [0.07] * 7 + [0.005]  # about 2.1 rad/s and 0.15 m/s at 30 Hz
HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
TINY = ["policy.down_dims=[16,32,64]", "policy.diffusion_step_embed_dim=32", "policy.encoder_output_dim=16",
        "policy.state_mlp=[16,16]", "policy.horizon=16", "policy.n_action_steps=8", "policy.num_inference_steps=3",
        "train.max_steps=12", "train.batch_size=8", "train.warmup_steps=2", "train.eval_every=0",
        "train.progress=false", "train.threads=1"]


def wrist_camera() -> CameraConfig:
    """64x48 depth, 1 m above the table, looking down; the crop keeps what stands on the table."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[2, 3] = 1.0
    return CameraConfig(Intrinsics(64, 48, 40.0, 40.0, 31.5, 23.5, 0.001), T_base_cam=T, near=0.1, far=3.0,
                        crop=CropBox((-1.0, -1.0, 0.02), (1.0, 1.0, 0.5)), num_points=32, name="d405")


def command_at(t: np.ndarray, e: int) -> np.ndarray:
    """7 joint targets around home and a gripper width: smooth, different at every instant."""
    w = 2 * np.pi * np.array([0.31, 0.23, 0.37, 0.29, 0.41, 0.19, 0.43])
    q = HOME + 0.25 * np.sin(w * t[:, None] + 0.9 * e + np.arange(7))
    grip = 0.04 + 0.03 * np.sin(2 * np.pi * 0.5 * t + e)[:, None]
    return np.concatenate([q, grip], 1)


def state_at(t: np.ndarray, e: int) -> np.ndarray:
    """7 joint positions following the command 20 ms behind, and the two finger positions."""
    c = command_at(t - 0.02, e)
    return np.concatenate([c[:, :7], c[:, 7:] / 2, c[:, 7:] / 2 + 1e-4 * np.sin(7 * t)[:, None]], 1)


def franka_bag(path, e: int, camera: CameraConfig) -> dict:
    t0 = 100.0 + 20.0 * e
    n = int(SECONDS * FRAME_HZ)
    jitter = 0.002 * np.sin(np.arange(n) * 1.7)  # a camera's clock is not a perfect grid
    frame_t = t0 + np.arange(n) / FRAME_HZ + jitter
    depth = np.full((n, 48, 64), 1000, np.uint16)
    for k in range(n):
        u, v = 6 + (2 * k + 5 * e) % 46, 10 + (k % 26)
        depth[k, v:v + 10, u:u + 10] = 870 - 20 * e
    state_t = t0 - 0.1 + np.arange(int((SECONDS + 0.2) * STATE_HZ)) / STATE_HZ
    command_t = t0 - 0.1 + np.arange(int((SECONDS + 0.2) * COMMAND_HZ)) / COMMAND_HZ
    write_capture_bag(path, camera, (frame_t, depth), depth_format="16UC1; compressedDepth png",
                      log_delay=LOG_DELAY, state=(state_t, state_at(state_t, e)),
                      command=(command_t, command_at(command_t, e)), depth_topic=DEPTH_TOPIC)
    return {"frame_t": frame_t, "depth": depth, "state_t": state_t, "state": state_at(state_t, e)}


class ReplayRobot:
    """Plays one recorded episode back as a live robot would present it: a camera delivering the recorded
    frames at the control rate (the cloud made here from the raw depth with the dataset's camera config),
    the joint state recorded with each frame, and the commands it is sent."""

    def __init__(self, episode: dict, camera: CameraConfig, control_hz: float) -> None:
        self.control_period = 1.0 / control_hz
        self.camera_config = camera
        self.ep, self.n = episode, len(episode["depth"])
        self.t_first = None
        self.sent, self.served_frames, self.holds, self.stops = [], [], 0, 0
        self.current_at_arm = []  # what current_action() said each time it was asked
        self._lock = threading.Lock()

    def _frame(self) -> tuple[int, float]:
        now = time.monotonic()
        if self.t_first is None:
            self.t_first = now
        k = min(int((now - self.t_first) / self.control_period), self.n - 1)
        return k, self.t_first + k * self.control_period

    def get_observation(self) -> Observation:
        k, captured = self._frame()
        cloud = depth_to_cloud(self.ep["depth"][k], self.camera_config).points
        with self._lock:
            self.served_frames.append(k)
        return Observation({"point_cloud": cloud.astype(np.float32), "agent_pos": self.ep["state"][k]}, captured, k)

    def send_action(self, action) -> None:
        with self._lock:
            self.sent.append(np.array(action, np.float64))

    def hold(self) -> None:
        self.holds += 1

    def stop(self) -> None:
        self.stops += 1

    def current_action(self) -> np.ndarray:
        with self._lock:
            a = self.sent[-1] if self.sent else np.asarray(self.ep["action"][self._frame()[0]], np.float64)
            self.current_at_arm.append(np.array(a))
            return a


def test_a_franka_bag_to_a_served_policy_driving_a_replay_robot(tmp_path):
    t_start = time.perf_counter()
    camera = wrist_camera()
    truth = [franka_bag(tmp_path / f"episode{e}", e, camera) for e in range(2)]
    data = import_rosbag([tmp_path / "episode0", tmp_path / "episode1"], tmp_path / "franka.zarr", camera,
                         depth_topic=DEPTH_TOPIC, state_topic="/joint_states", action_topic="/command",
                         camera_info_topic="/camera/depth/camera_info")
    buf = ReplayBuffer.load(data)
    assert buf.n_episodes == 2 and buf.data["state"].shape[1] == 9 and buf.data["action"].shape[1] == 8

    # every imported step: its frame is a recorded frame, its state the one captured within 5 ms of it
    offsets = []
    for e, ep_truth in enumerate(truth):
        ep = buf.episode(e)
        for k in range(len(ep["depth"])):
            frame = [i for i, d in enumerate(ep_truth["depth"]) if np.array_equal(d, ep["depth"][k])]
            assert len(frame) == 1, f"episode {e} step {k}: not one recorded frame"
            s = int(np.argmin(np.abs(ep_truth["state"] - ep["state"][k]).max(1)))
            assert np.allclose(ep_truth["state"][s], ep["state"][k], atol=1e-6)
            offsets.append(ep_truth["state_t"][s] - ep_truth["frame_t"][frame[0]])
    assert np.max(np.abs(offsets)) <= 0.005, f"states {np.max(np.abs(offsets)) * 1e3:.1f} ms from their frames"

    run = load_recorded_run_config(str(data), "mamba_policy_small", "cpu", TINY)
    summary = train(run, tmp_path / "run")
    ckpt = tmp_path / "run" / "checkpoints" / "last"
    config = json.loads((ckpt / "config.json").read_text())
    assert config["control_hz"] == pytest.approx(FRAME_HZ, rel=0.01)
    assert np.isfinite(summary["offline_eval"]["mse"])

    service = PolicyService(DiffusionPolicy.from_pretrained(ckpt), checkpoint=ckpt)  # reads control_hz itself
    server = PolicyServer(service)  # 127.0.0.1, a free port
    url = server.start_in_thread()
    client = PolicyClient(url)
    try:
        hello = client.connect(timeout=30)
        assert hello["action_dim"] == 8 and hello["obs_spec"]["shapes"]["agent_pos"] == [9]
        assert hello["control_hz"] == pytest.approx(FRAME_HZ, rel=0.01)
        assert hello["preprocessing"]["camera_config_hash"] == camera.hash()
        held = summary["held_out_episodes"][0]
        robot = ReplayRobot(buf.episode(held), CameraConfig.from_attrs(buf.attrs), hello["control_hz"])
        safety = SafetyConfig(Q_LOW, Q_HIGH, MAX_DELTA, "absolute", hold_after=0.5, stop_after=3.0)
        runner = Runner(client, robot, safety, RunnerConfig(seed=0))
        result = runner.run(max_ticks=robot.n)
    finally:
        client.close()
        server.stop()
        service.close()

    low, high = buf.data["action"].min(0), buf.data["action"].max(0)
    sent = np.array(robot.sent)
    assert result["runner"]["chunks"] >= 1 and len(sent) >= 5, result
    assert sent.shape[1] == 8 and np.isfinite(sent).all()
    assert (sent >= low - 1e-6).all() and (sent <= high + 1e-6).all(), "an action left the recorded range"
    # the first command is rate-limited from where the robot was when it was armed
    assert np.all(np.abs(sent[0] - robot.current_at_arm[0]) <= np.array(MAX_DELTA) + 1e-6)
    assert np.all(np.abs(np.diff(sent, axis=0)) <= np.array(MAX_DELTA) + 1e-6)
    # the states the policy was given were captured within 5 ms of their frames
    ep_truth = truth[held]
    for k in set(robot.served_frames):
        frame = next(i for i, d in enumerate(ep_truth["depth"]) if np.array_equal(d, robot.ep["depth"][k]))
        s = int(np.argmin(np.abs(ep_truth["state"] - robot.ep["state"][k]).max(1)))
        assert abs(ep_truth["state_t"][s] - ep_truth["frame_t"][frame]) <= 0.005, f"frame {k}"
    # the robot made its clouds from the raw depth as the import did
    k0 = robot.served_frames[0]
    assert np.allclose(depth_to_cloud(robot.ep["depth"][k0], robot.camera_config).points,
                       robot.ep["point_cloud"][k0], atol=1e-6)
    assert time.perf_counter() - t_start < 120
