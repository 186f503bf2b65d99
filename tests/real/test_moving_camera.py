"""A wrist camera: its pose per frame from the bag's tf tree or a pose topic, sampled at the frame's capture
stamp; clouds in the base frame put the floor at z = 0 wherever the camera is. And ``frame: camera``
(egocentric clouds), and the per-pose crop pre-test against unprojecting every pixel."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mamba_policy.data.replay_buffer import ReplayBuffer
from mamba_policy.real import (
    CameraConfig, CropBox, Intrinsics, MissingTopicError, UnalignedTimestampsError, depth_to_cloud, pose_matrix,
)
from mamba_policy.real.cloud import unproject
from mamba_policy.real.poses import quaternion_matrix
from mamba_policy.real.rosbag import import_rosbag, mount_matrix

from real_writers import _quaternion, tabletop_depth, write_capture_bag

INTR = Intrinsics(64, 48, 40.0, 40.0, 31.5, 23.5, 0.001)
CROP = CropBox((-0.6, -0.6, -0.05), (0.6, 0.6, 0.5))
CAM = CameraConfig(INTR, near=0.1, far=3.0, crop=CROP, num_points=128)
TOPICS = {"depth_topic": "/camera/depth/image_rect_raw/compressedDepth", "state_topic": "/joint_states",
          "action_topic": "/command"}
T0 = 100.0


def wrist(t):
    """The camera 0.8 m up, looking down, sliding along x at 0.3 m/s and turning about the vertical at
    1 rad/s: linear in translation, constant-axis in rotation, so interpolating the tf is exact."""
    a = 1.0 * (t - T0)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return pose_matrix(rz @ np.diag([1.0, -1.0, -1.0]), [-0.1 + 0.3 * (t - T0), 0.05, 0.8])


def recording(seconds=0.4):
    frames = T0 + 0.013 + np.arange(int(seconds * 30)) / 30.0  # between the tf samples
    depth = np.stack([tabletop_depth(INTR, wrist(t)) for t in frames])
    tf_t = T0 + np.arange(int(seconds * 100) + 3) / 100.0
    st_ = (frames, np.column_stack([frames - T0, np.zeros((len(frames), 6))]))
    return (frames, depth), (tf_t, np.stack([wrist(t) for t in tf_t])), st_


def test_tf_chain_gives_each_frame_its_pose_and_the_floor_stays_at_z0(tmp_path):
    frames, tf, state = recording()
    bag = write_capture_bag(tmp_path / "tf", CAM, frames, tf=tf, state=state, command=state, frame_id="camera_optical")
    out = import_rosbag([bag], tmp_path / "w.zarr", CAM, tf_base="base", **TOPICS)
    buf = ReplayBuffer.load(out)
    want = np.stack([wrist(t) for t in frames[0]])
    assert np.allclose(buf.data["extrinsics"], want, atol=1e-9)
    for k in range(len(frames[0])):
        assert np.array_equal(buf.data["point_cloud"][k], depth_to_cloud(
            frames[1][k], CAM, T_base_cam=buf.data["extrinsics"][k], warn=False).points)
        pts = buf.data["point_cloud"][k]
        floor = (np.abs(pts[:, 0]) > 0.105) | (np.abs(pts[:, 1]) > 0.105)  # outside the box's footprint
        assert floor.sum() > 40 and np.abs(pts[floor, 2]).max() < 0.002  # 1 mm depth units
    assert buf.attrs["camera_pose"] == "tf base -> the depth frame_id"
    # a fixed T_base_cam (the camera file's) puts the same frames' floor far from z = 0
    still = depth_to_cloud(frames[1][-1], CAM, T_base_cam=want[0], warn=False).points
    assert np.abs(still[:, 2]).max() > 0.05 or np.abs(still[:, 0] - buf.data["point_cloud"][-1][:, 0]).max() > 0.05


def test_a_pose_topic_times_the_camera_mount(tmp_path):
    frames, (tf_t, tf_T), state = recording()
    mount = pose_matrix(quaternion_matrix(np.array([0.0, 0.0, np.sin(0.2), np.cos(0.2)])), [0.02, -0.01, 0.05])
    flange = (tf_t, tf_T @ np.linalg.inv(mount))  # what the arm publishes: its flange, the camera 5 cm below
    bag = write_capture_bag(tmp_path / "pose", CAM, frames, pose=flange, state=state, command=state)
    m = np.concatenate([mount[:3, 3], _quaternion(mount[:3, :3])])
    out = import_rosbag([bag], tmp_path / "p.zarr", CAM, pose_topic="/camera_pose", camera_mount=mount_matrix(m),
                        **TOPICS)
    # the flange turns about the camera, so between two 100 Hz poses its origin moves on an arc: linear
    # interpolation is off by at most the chord's sagitta, r (w dt)^2 / 8 = 0.054 * 0.01^2 / 8 = 7e-7 m
    got = ReplayBuffer.load(out).data["extrinsics"]
    want = np.stack([wrist(t) for t in frames[0]])
    assert np.abs(got[:, :3, 3] - want[:, :3, 3]).max() < 1e-6 and np.allclose(got[:, :3, :3], want[:, :3, :3], atol=1e-9)
    assert np.abs(got[:, :3, 3] - want[:, :3, 3]).max() > 1e-9  # (so the mount was applied after interpolating)


def test_no_chain_or_no_pose_at_a_frame_is_named(tmp_path):
    frames, (tf_t, tf_T), state = recording()
    bag = write_capture_bag(tmp_path / "tf", CAM, frames, tf=(tf_t, tf_T), state=state, command=state)
    with pytest.raises(MissingTopicError, match=r"tf, episode 0: tf: no chain from 'world' to 'camera' \(frames in the bag: "
                                                r"base, camera, wrist\)"):
        import_rosbag([bag], tmp_path / "x.zarr", CAM, tf_base="world", **TOPICS)
    short = write_capture_bag(tmp_path / "short", CAM, frames, tf=(tf_t[:20], tf_T[:20]), state=state, command=state)
    with pytest.raises(UnalignedTimestampsError, match=r"short, episode 0: tf base -> wrist: no pose within 20 ms of t = 100.213 s \(frame 6\)"):
        import_rosbag([short], tmp_path / "x.zarr", CAM, tf_base="base", **TOPICS)
    with pytest.raises(ValueError, match="--camera-mount takes 7 finite numbers"):
        mount_matrix([0, 0, 0, 0, 0, 1])
    assert not (tmp_path / "x.zarr").exists()


def test_camera_frame_clouds_are_egocentric(tmp_path):
    frames, tf, state = recording()
    ego = CAM.replace(frame="camera", crop=CropBox((-1, -1, 0.3), (1, 1, 1.0)))
    assert "frame" not in CAM.to_dict() and ego.to_dict()["frame"] == "camera" and ego.hash() != CAM.replace(
        crop=ego.crop).hash()
    assert CameraConfig.from_dict(ego.to_dict()) == ego
    bag = write_capture_bag(tmp_path / "tf", CAM, frames, tf=tf, state=state, command=state)
    buf = ReplayBuffer.load(import_rosbag([bag], tmp_path / "e.zarr", ego, tf_base="base", **TOPICS))
    assert buf.attrs["frame"] == "camera"
    k = 5
    cloud = depth_to_cloud(frames[1][k], ego.replace(num_points=10**5), T_base_cam=wrist(frames[0][k]), warn=False)
    pts = cloud.points[: cloud.num_cropped]
    # camera axes: z is the pixel's depth, x and y its ray times the depth, whatever the pose
    d = frames[1][k].reshape(-1)[cloud.pixels] * INTR.depth_scale
    assert np.allclose(pts[:, 2], d, atol=1e-6)
    assert np.allclose(pts[:, 0], (cloud.pixels % 64 - INTR.cx) / INTR.fx * d, atol=1e-6)
    assert np.array_equal(buf.data["point_cloud"][k], depth_to_cloud(frames[1][k], ego, warn=False).points)
    assert np.allclose(buf.data["extrinsics"][k], wrist(frames[0][k]), atol=1e-9)  # still recorded


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
       st.lists(st.floats(-0.8, 0.8), min_size=3, max_size=3), st.integers(0, 2**32 - 1))
def test_the_crop_pretest_keeps_every_pixel_the_box_keeps(q, t, seed):
    rng = np.random.default_rng(seed)
    depth = rng.integers(0, 2500, (48, 64)).astype(np.uint16)
    T = pose_matrix(quaternion_matrix(np.asarray(q)), t)
    cam = CameraConfig(INTR, T_base_cam=T, near=0.2, far=2.0, crop=CropBox((-0.4, -0.3, -0.2), (0.5, 0.4, 0.6)),
                       num_points=10**5)
    flat = depth.reshape(-1) * INTR.depth_scale
    pix = np.flatnonzero((flat > 0.2) & (flat < 2.0))
    pts = unproject(depth * INTR.depth_scale, INTR, T, pix)
    keep = cam.crop.contains(pts)
    cloud = depth_to_cloud(depth, cam, warn=False)
    assert cloud.num_valid == len(pix)
    assert np.array_equal(cloud.pixels, pix[keep])
    assert np.array_equal(cloud.points[: cloud.num_cropped], pts[keep].astype(np.float32))
