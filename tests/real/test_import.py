"""Drawer-open episodes through the simulated camera, written as a ROS 2 bag, a LeRobot v3 dataset with a
gray12le depth video and a folder of PNGs, import to the same dataset: clouds as the simulator's within
the depth quantisation, equal states and actions, the source camera's hash."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mamba_policy.data.replay_buffer import ReplayBuffer
from mamba_policy.real.camera import CameraConfig
from mamba_policy.real.cloud import depth_to_cloud, unproject
from mamba_policy.real.frames import import_frames
from mamba_policy.real.lerobot import import_lerobot
from mamba_policy.real.rosbag import import_rosbag

from conftest import UNIT
from real_writers import write_bag, write_frames, write_lerobot_v3


def check_against_simulator(path, sim):
    buf = ReplayBuffer.load(path)
    cam = sim.camera
    assert buf.attrs["camera_config_hash"] == cam.hash()
    assert CameraConfig.from_attrs(buf.attrs) == cam
    assert buf.n_episodes == len(sim.episodes)
    sim_cam = cam.replace(intrinsics=cam.intrinsics.__class__(**{**cam.intrinsics.__dict__, "depth_scale": 1.0}))
    for i, ep in enumerate(sim.episodes):
        got = buf.episode(i)
        assert np.array_equal(got["state"], ep["state"]) and np.array_equal(got["action"], ep["action"])
        assert np.array_equal(got["depth"], ep["depth"])
        for t in range(len(ep["depth"])):
            # the import's clouds are exactly what the shared function makes of the recorded depth
            assert np.array_equal(got["point_cloud"][t], depth_to_cloud(ep["depth"][t], cam, warn=False).points)
            # ... and the simulator's own clouds (float depth, same crop, same FPS) differ by the quantisation:
            # every point of either lies within half a depth unit (along its ray) of the other's surface
            bound = 0.5 * UNIT * np.linalg.norm(unproject(np.ones((cam.intrinsics.height, cam.intrinsics.width)),
                                                          cam.intrinsics, np.eye(4)), axis=1).max() + 1e-6
            sim_full = depth_to_cloud(ep["sim_depth"][t], sim_cam.replace(num_points=10**6), warn=False)
            real_full = depth_to_cloud(ep["depth"][t], cam.replace(num_points=10**6), warn=False)
            assert abs(sim_full.num_cropped - real_full.num_cropped) <= 0.01 * sim_full.num_cropped
            assert np.array_equal(ep["sim_cloud"][t], depth_to_cloud(ep["sim_depth"][t], sim_cam, warn=False).points)
            # (against the uncropped surfaces: a point by the crop's faces may cross them when quantised)
            sim_pts = depth_to_cloud(ep["sim_depth"][t], sim_cam.replace(crop=None, num_points=10**6), warn=False)
            real_pts = depth_to_cloud(ep["depth"][t], cam.replace(crop=None, num_points=10**6), warn=False)
            d_real, _ = cKDTree(sim_pts.points[: sim_pts.num_cropped]).query(got["point_cloud"][t][:, :3])
            d_sim, _ = cKDTree(real_pts.points[: real_pts.num_cropped]).query(ep["sim_cloud"][t][:, :3])
            assert d_real.max() <= bound and d_sim.max() <= bound
    return buf


def test_ros2_bag_imports_to_the_simulators_clouds(sim_episodes, tmp_path):
    bags = [write_bag(tmp_path / f"ep{i}", ep, sim_episodes.camera) for i, ep in enumerate(sim_episodes.episodes)]
    # the camera file's intrinsics are off: asked to, the bag's CameraInfo replaces them
    wrong = sim_episodes.camera.replace(intrinsics=sim_episodes.camera.intrinsics.__class__(
        **{**sim_episodes.camera.intrinsics.__dict__, "fx": 100.0, "fy": 100.0}))
    out = import_rosbag(bags, tmp_path / "bag.zarr", wrong, depth_topic="/depth", state_topic="/joint_states",
                        action_topic="/command", camera_info_topic="/camera_info", intrinsics_from="camera_info",
                        log_time_topics=["/command"])
    buf = check_against_simulator(out, sim_episodes)
    assert buf.attrs["source"] == "ros2 bag"


def test_ros2_bag_with_float_depth(sim_episodes, tmp_path):
    bags = [write_bag(tmp_path / f"ep{i}", ep, sim_episodes.camera, encoding="32FC1")
            for i, ep in enumerate(sim_episodes.episodes)]
    out = import_rosbag(bags, tmp_path / "f.zarr", sim_episodes.camera, depth_topic="/depth",
                        state_topic="/joint_states", action_topic="/command", log_time_topics=["/command"])
    check_against_simulator(out, sim_episodes)


def test_lerobot_v3_with_a_gray12le_depth_video_imports_exactly(sim_episodes, tmp_path):
    # a 12-bit video holds 0..4095: the 0.1 mm recording is brought to 1 mm units
    eps = sim_episodes.episodes
    cam = sim_episodes.camera
    coarse = cam.replace(intrinsics=cam.intrinsics.__class__(**{**cam.intrinsics.__dict__, "depth_scale": 0.001}))
    mm = [np.rint(ep["depth"] * UNIT / 0.001) for ep in eps]
    # beyond 4.095 m (the floor, outside the crop) a 12-bit recorder has no code: a hole, as on a sensor
    eps12 = [dict(ep, depth=np.where(d > 4095, 0, d).astype(np.uint16)) for ep, d in zip(eps, mm)]
    root = write_lerobot_v3(tmp_path / "lerobot", eps12)
    out = import_lerobot(root, tmp_path / "lr.zarr", coarse, depth_key="observation.images.depth")
    buf = ReplayBuffer.load(out)
    assert buf.attrs["camera_config_hash"] == coarse.hash()
    for i, ep in enumerate(eps12):
        got = buf.episode(i)
        assert np.array_equal(got["depth"], ep["depth"])  # the video round trip is exact
        assert np.array_equal(got["state"], ep["state"]) and np.array_equal(got["action"], ep["action"])
        for t in range(len(ep["depth"])):
            sim = depth_to_cloud(sim_episodes.episodes[i]["sim_depth"][t], coarse.replace(
                intrinsics=coarse.intrinsics.__class__(**{**coarse.intrinsics.__dict__, "depth_scale": 1.0}),
                crop=None, num_points=10**6), warn=False)
            d, _ = cKDTree(sim.points[: sim.num_cropped]).query(got["point_cloud"][t])
            assert d.max() <= 0.0005 * 1.5 + 1e-6  # half a millimetre along rays at most 1.5x the axis


@pytest.mark.parametrize("fmt", ["csv", "json"])
def test_frame_folder_imports_to_the_simulators_clouds(sim_episodes, tmp_path, fmt):
    root = write_frames(tmp_path / "frames", sim_episodes.episodes, fmt)
    out = import_frames(root, tmp_path / "fr.zarr", sim_episodes.camera)
    check_against_simulator(out, sim_episodes)


def test_import_and_rebuild_clouds_commands(sim_episodes, tmp_path, capsys):
    from mamba_policy.cli import main

    yaml = sim_episodes.camera.save(tmp_path / "camera.yaml")
    bag = write_bag(tmp_path / "ep0", sim_episodes.episodes[0], sim_episodes.camera)
    args = ["import", "rosbag", str(bag), "--out", str(tmp_path / "b.zarr"), "--camera", str(yaml),
            "--depth-topic", "/depth", "--state-topic", "/joint_states", "--log-time-topic", "/command"]
    assert main([*args, "--action-topic", "/nope"]) == 2
    assert "no topic /nope" in capsys.readouterr().err and not (tmp_path / "b.zarr").exists()
    assert main([*args, "--action-topic", "/command"]) == 0
    crop = ["-0.3", "0.3", "0.01", "0.3", "0.9", "0.5"]
    assert main(["rebuild-clouds", str(tmp_path / "b.zarr"), "--out", str(tmp_path / "c.zarr"), "--crop", *crop,
                 "--points", "32", "--voxel", "0.01"]) == 0
    buf = ReplayBuffer.load(tmp_path / "c.zarr")
    cam = CameraConfig.from_attrs(buf.attrs)
    assert cam.num_points == 32 and cam.voxel == 0.01 and cam.crop.to_list()[0] == [-0.3, 0.3, 0.01]
    assert buf.data["point_cloud"].shape == (5, 32, 3)
    assert np.array_equal(buf.data["point_cloud"][1], depth_to_cloud(sim_episodes.episodes[0]["depth"][1], cam).points)


def test_dp3_real_robot_zarr_is_read_as_it_is_with_colour(tmp_path):
    import zarr

    from mamba_policy.real.frames import import_dp3

    rng = np.random.default_rng(0)
    root = zarr.open_group(str(tmp_path / "dp3.zarr"), mode="w", zarr_format=2)
    arrays = {"point_cloud": rng.normal(size=(7, 32, 6)).astype(np.float32),
              "state": rng.normal(size=(7, 7)).astype(np.float32),
              "action": rng.normal(size=(7, 7)).astype(np.float32),
              "img": rng.integers(0, 255, (7, 8, 8, 3)).astype(np.uint8),
              "depth": rng.uniform(0.3, 1.0, (7, 8, 8)).astype(np.float32)}
    for k, v in arrays.items():
        root.create_array(f"data/{k}", data=v, chunks=v.shape)
    root.create_array("meta/episode_ends", data=np.array([3, 7]), chunks=(2,))
    out = import_dp3(tmp_path / "dp3.zarr", tmp_path / "ours.zarr")
    buf = ReplayBuffer.load(out)
    assert buf.attrs["point_cloud_channels"] == "xyzrgb" and buf.n_episodes == 2
    for k, v in arrays.items():
        assert np.array_equal(buf.data[k], v), k


def test_one_bag_cut_into_episodes_by_a_marker_topic(sim_episodes, tmp_path):
    a, b = sim_episodes.episodes
    both = {k: np.concatenate([a[k], b[k] + (10.0 if k == "timestamp" else 0)]) for k in ("depth", "state", "action",
                                                                                          "timestamp")}
    bag = write_bag(tmp_path / "all", both, sim_episodes.camera, markers=(a["timestamp"][-1] + 0.05, 20.0))
    out = import_rosbag([bag], tmp_path / "m.zarr", sim_episodes.camera, depth_topic="/depth",
                        state_topic="/joint_states", action_topic="/command", marker_topic="/episode_end",
                        time="log")
    buf = ReplayBuffer.load(out)
    assert buf.episode_lengths.tolist() == [len(a["depth"]), len(b["depth"])]
    assert np.array_equal(buf.episode(1)["action"], b["action"])
    assert np.allclose(buf.episode(1)["timestamp"], b["timestamp"] + 10.0)
