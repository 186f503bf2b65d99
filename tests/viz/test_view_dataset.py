"""`mamba-policy view` on a simulator demo file and on Recorder output, read back with rerun's reader:
the entities, one cloud per step with the dataset's points (padding left out), the series equal to the
arrays, the camera's pose, pinhole and depth frames, and the dataset's own seconds."""

import numpy as np
import pytest

from mamba_policy.cli import main
from mamba_policy.data.replay_buffer import write_zarr
from mamba_policy.viz.read import read_recording

CROP = [[-0.5, 0.2, 0.0], [0.5, 1.0, 0.8]]


def sim_demos(path, lengths=(5, 7), points=32, rgb=False):
    """A MetaWorld-shaped demo file; the second episode's clouds have padding rows (zeros)."""
    rng = np.random.default_rng(0)
    n = sum(lengths)
    cloud = rng.uniform([-0.4, 0.3, 0.05], [0.4, 0.9, 0.7], size=(n, points, 3)).astype(np.float32)
    if rgb:
        cloud = np.concatenate([cloud, rng.integers(0, 256, size=(n, points, 3)).astype(np.float32)], axis=2)
    cloud[lengths[0]:, -4:] = 0.0  # padding
    data = {"point_cloud": cloud, "state": rng.normal(size=(n, 9)).astype(np.float32),
            "action": rng.uniform(-1, 1, size=(n, 4)).astype(np.float32)}
    attrs = {"suite": "metaworld", "task_id": "metaworld/drawer-open", "crop_box": CROP, "frame": "world",
             "point_cloud_channels": "xyzrgb" if rgb else "xyz"}
    write_zarr(path, data, np.cumsum(lengths), attrs)
    return data


def test_sim_demo_episode_reads_back_as_the_dataset(tmp_path):
    data = sim_demos(tmp_path / "d.zarr")
    rrd = tmp_path / "ep1.rrd"
    assert main(["view", str(tmp_path / "d.zarr"), "--episode", "1", "--save", str(rrd)]) == 0
    r = read_recording(rrd)
    assert {"/world/cloud", "/world/crop_box", "/plots/agent_pos", "/plots/action", "/info"} <= set(r)
    assert not any(p.startswith("/world/camera") for p in r)  # a simulator demo has no camera to draw
    cloud = r["/world/cloud"]
    assert [row["tick"] for row in cloud.rows] == list(range(7))
    for t, row in enumerate(cloud.rows):
        want = data["point_cloud"][5 + t][:-4]  # episode 1 starts at step 5; its 4 padding rows are left out
        assert np.allclose(np.asarray(row["Points3D:positions"]), want)
        assert row["time"] == pytest.approx(t * 0.0125)  # MetaWorld: 5 substeps of 2.5 ms
    assert np.allclose(r["/plots/agent_pos"].column("Scalars:scalars"), data["state"][5:])
    assert np.allclose(r["/plots/action"].column("Scalars:scalars"), data["action"][5:])
    box = r["/world/crop_box"].static[0]
    assert np.allclose(box["Boxes3D:centers"][0], np.mean(CROP, axis=0))
    assert np.allclose(box["Boxes3D:half_sizes"][0], np.diff(CROP, axis=0)[0] / 2)


def test_height_colours_and_rgb_clouds(tmp_path):
    sim_demos(tmp_path / "h.zarr", lengths=(3,))
    main(["view", str(tmp_path / "h.zarr"), "--save", str(tmp_path / "h.rrd")])
    row = read_recording(tmp_path / "h.rrd")["/world/cloud"].rows[0]
    z = np.asarray(row["Points3D:positions"])[:, 2]
    packed = np.asarray(row["Points3D:colors"], np.uint64)  # 0xRRGGBBAA
    green = (packed >> 16) & 0xFF  # viridis' green channel grows with height
    assert np.corrcoef(z, green)[0, 1] > 0.95
    data = sim_demos(tmp_path / "c.zarr", lengths=(3,), rgb=True)
    main(["view", str(tmp_path / "c.zarr"), "--save", str(tmp_path / "c.rrd")])
    packed = np.asarray(read_recording(tmp_path / "c.rrd")["/world/cloud"].rows[0]["Points3D:colors"], np.uint64)
    rgb = np.stack([(packed >> 24) & 0xFF, (packed >> 16) & 0xFF, (packed >> 8) & 0xFF], axis=1)
    assert np.array_equal(rgb, data["point_cloud"][0, :, 3:6].astype(np.uint64))


def recorded(path, steps=4):
    """Recorder output: a tilted camera over a plane, moving 1 cm a step, stamped at 25 Hz."""
    from mamba_policy.real.camera import CameraConfig, Intrinsics
    from mamba_policy.real.cloud import CropBox
    from mamba_policy.real.recorder import Recorder

    camera = CameraConfig(Intrinsics(16, 12, 14.0, 14.0, 7.5, 5.5, 0.001), near=0.1, far=3.0,
                          crop=CropBox((-1, -1, 0.2), (1, 1, 2.0)), num_points=20)
    rng = np.random.default_rng(1)
    poses, depths = [], []
    with Recorder(path, camera) as rec:
        for t in range(steps):
            T = np.eye(4)
            T[:3, 3] = [0.01 * t, 0.0, 0.0]
            depth = (1000 + rng.integers(0, 200, size=(12, 16))).astype(np.uint16)
            rec.add(depth, np.full(3, t, np.float32), np.full(2, -t, np.float32), 10.0 + 0.04 * t, T_base_cam=T)
            poses.append(T)
            depths.append(depth)
        rec.end_episode()
    return camera, np.stack(poses), np.stack(depths)


def test_recorder_output_shows_depth_and_camera_in_the_base_frame(tmp_path):
    camera, poses, depths = recorded(tmp_path / "rec.zarr")
    rrd = tmp_path / "rec.rrd"
    assert main(["view", str(tmp_path / "rec.zarr"), "--save", str(rrd)]) == 0
    r = read_recording(rrd)
    depth = r["/world/camera/image/depth"]
    assert len(depth.rows) == 4
    assert [row["time"] for row in depth.rows] == pytest.approx([0.0, 0.04, 0.08, 0.12])  # data/timestamp
    buffer = np.frombuffer(bytes(depth.rows[2]["DepthImage:buffer"][0]), np.float32).reshape(12, 16)
    assert np.allclose(buffer, depths[2] * camera.intrinsics.depth_scale)  # metres
    assert depth.rows[0]["DepthImage:meter"] == pytest.approx([1.0])
    pin = r["/world/camera/image"].static[0]
    K = np.asarray(pin["Pinhole:image_from_camera"][0]).reshape(3, 3).T  # rerun stores K column-major
    assert np.allclose(K, camera.intrinsics.matrix())
    moves = r["/world/camera"].column("Transform3D:translation")
    assert np.allclose(np.asarray(moves).reshape(4, 3), poses[:, :3, 3])
    assert len(r["/world/cloud"].rows) == 4
    assert np.allclose(r["/plots/action"].column("Scalars:scalars"), [[-t, -t] for t in range(4)])


def test_refusals_name_the_problem(tmp_path, capsys):
    sim_demos(tmp_path / "d.zarr")
    assert main(["view", str(tmp_path / "d.zarr"), "--episode", "5", "--save", str(tmp_path / "x.rrd")]) == 2
    assert "episode 5 does not exist" in capsys.readouterr().err
    assert main(["view", str(tmp_path / "d.zarr"), "--save", str(tmp_path / "x.png")]) == 2
    assert ".rrd" in capsys.readouterr().err
    assert main(["view", str(tmp_path / "d.zarr"), "--port", "9000", "--save", str(tmp_path / "x.rrd")]) == 2
    assert "--port applies only with --serve" in capsys.readouterr().err
    assert main(["view", str(tmp_path / "missing.zarr"), "--save", str(tmp_path / "x.rrd")]) == 2
    assert "no dataset or recording" in capsys.readouterr().err
