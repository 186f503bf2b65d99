"""Bags as a Franka with a RealSense logs them: compressedDepth at 30 Hz logged 40 ms after capture, a 9-D
JointState at 500 Hz, an 8-D command at 100 Hz. Aligned on header.stamp, every state is within a
millisecond of its frame's capture; aligned on log time, 40 ms off; the summary measures the 40 ms."""

import numpy as np
import pytest

from mamba_policy.data.replay_buffer import ReplayBuffer
from mamba_policy.real import CameraConfig, CropBox, Intrinsics, UnalignedTimestampsError, depth_to_cloud, pose_matrix
from mamba_policy.real.importing import ImportSummary
from mamba_policy.real.rosbag import import_rosbag

from real_writers import tabletop_depth, write_capture_bag

INTR = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5, 0.001)
DOWN = pose_matrix(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 1.0])
CAM = CameraConfig(INTR, T_base_cam=DOWN, near=0.1, far=3.0, crop=CropBox((-0.5, -0.4, -0.05), (0.5, 0.4, 0.5)),
                   num_points=64)
T0 = 1_700_000_000.0  # stamps as a robot's clock gives them
TOPICS = {"depth_topic": "/camera/depth/image_rect_raw/compressedDepth", "state_topic": "/joint_states",
          "action_topic": "/command"}


def franka_streams(seconds=0.5, t0=T0):
    """Frame times at 30 Hz and states (500 Hz) / commands (100 Hz) whose first value is their own time."""
    frames = t0 + 0.005 + np.arange(int(seconds * 30)) / 30.0
    st = t0 + np.arange(int(seconds * 500) + 10) / 500.0
    ct = t0 + np.arange(int(seconds * 100) + 2) / 100.0
    state = np.column_stack([st - t0, np.sin(np.outer(st - t0, np.arange(1, 9)))])  # (N, 9)
    command = np.column_stack([ct - t0, np.cos(np.outer(ct - t0, np.arange(1, 8)))])  # (N, 8)
    depth = np.stack([tabletop_depth(INTR, DOWN)] * len(frames))
    return (frames, depth), (st, state), (ct, command)


@pytest.fixture(scope="module")
def franka_bag(tmp_path_factory):
    frames, state, command = franka_streams()
    path = tmp_path_factory.mktemp("bags") / "franka"
    return write_capture_bag(path, CAM, frames, log_delay=0.04, state=state, command=command), frames


def test_states_within_a_millisecond_of_their_frames_capture(franka_bag, tmp_path):
    bag, (frames, depth) = franka_bag
    summary = ImportSummary()
    out = import_rosbag([bag], tmp_path / "h.zarr", CAM, camera_info_topic="/camera/depth/camera_info",
                        summary=summary, **TOPICS)
    buf = ReplayBuffer.load(out)
    assert buf.data["state"].shape == (len(frames), 9) and buf.data["action"].shape == (len(frames), 8)
    assert np.allclose(buf.data["timestamp"], frames)
    off = buf.data["state"][:, 0] - (frames - T0)  # the state's own time minus its frame's capture
    assert np.abs(off).max() <= 0.001 + 1e-6
    assert np.abs(buf.data["action"][:, 0] - (frames - T0)).max() <= 0.005 + 1e-6
    assert np.array_equal(buf.data["depth"], depth)
    assert np.array_equal(buf.data["point_cloud"][3], depth_to_cloud(depth[3], CAM, warn=False).points)
    skew = summary.skew
    assert abs(skew[TOPICS["depth_topic"]]["median"] - 0.04) < 1e-6 and abs(skew[TOPICS["depth_topic"]]["max"] - 0.04) < 1e-6
    assert abs(skew["/joint_states"]["max"]) < 1e-6 and skew["/joint_states"]["messages"] == 260
    assert buf.attrs["import_summary"]["log_minus_capture_s"][TOPICS["depth_topic"]]["messages"] == len(frames)
    assert any("logged 40.0 ms after capture" in line for line in summary.lines())
    assert summary.intrinsics.startswith("the camera file (CameraInfo")
    assert buf.attrs["camera_config_hash"] == CAM.hash()


def test_log_time_puts_every_state_40_ms_off_its_frame(franka_bag, tmp_path):
    bag, (frames, _) = franka_bag
    out = import_rosbag([bag], tmp_path / "l.zarr", CAM, time="log", **TOPICS)
    buf = ReplayBuffer.load(out)
    off = buf.data["state"][:, 0] - (frames - T0)
    assert np.all(np.abs(off - 0.04) <= 0.001 + 1e-6)  # the misalignment aligning on header.stamp removes


def test_a_topic_without_a_header_is_refused_unless_its_log_time_is_asked_for(tmp_path):
    frames, state, command = franka_streams(0.2)
    bag = write_capture_bag(tmp_path / "arr", CAM, frames, state=state, command=command, command_type="array")
    with pytest.raises(UnalignedTimestampsError, match=r"/command \(std_msgs/msg/Float64MultiArray\) has no "
                                                       r"header.stamp.*--log-time-topic /command"):
        import_rosbag([bag], tmp_path / "x.zarr", CAM, **TOPICS)
    assert not (tmp_path / "x.zarr").exists()
    summary = ImportSummary()
    out = import_rosbag([bag], tmp_path / "y.zarr", CAM, log_time_topics=["/command"], summary=summary, **TOPICS)
    buf = ReplayBuffer.load(out)
    assert np.abs(buf.data["state"][:, 0] - (frames[0] - T0)).max() <= 0.001 + 1e-6
    assert "/command" not in summary.skew and "log time for /command" in summary.time


def test_a_zero_stamp_is_refused(tmp_path):
    frames, (st, state), command = franka_streams(0.2, t0=0.0)  # the first JointState is stamped 0
    bag = write_capture_bag(tmp_path / "zero", CAM, frames, state=(st, state), command=command)
    with pytest.raises(UnalignedTimestampsError, match="/joint_states message 0 has a zero header.stamp"):
        import_rosbag([bag], tmp_path / "x.zarr", CAM, **TOPICS)


def test_the_import_command_prints_the_skew(franka_bag, tmp_path, capsys):
    from mamba_policy.cli import main

    bag, _ = franka_bag
    yaml = CAM.save(tmp_path / "camera.yaml")
    args = ["import", "rosbag", str(bag), "--out", str(tmp_path / "c.zarr"), "--camera", str(yaml),
            "--depth-topic", TOPICS["depth_topic"], "--state-topic", "/joint_states", "--action-topic", "/command"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert f"{TOPICS['depth_topic']}: logged 40.0 ms after capture (median), 40.0 ms at most, over 15 messages" in out
    assert "aligned on capture stamps (header.stamp)" in out
    assert main([*args[:4], str(tmp_path / "d.zarr"), *args[5:], "--tolerance", "nan"]) == 2
    assert "tolerance (--tolerance) must be a finite number of seconds >= 0, got nan" in capsys.readouterr().err
    assert main([*args[:4], str(tmp_path / "d.zarr"), *args[5:], "--tolerance", "-0.01"]) == 2
    assert "got -0.01" in capsys.readouterr().err and not (tmp_path / "d.zarr").exists()
