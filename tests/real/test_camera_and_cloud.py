"""CameraConfig (hash, files, conventions), the shared depth -> cloud function, the voxel grid, the noise
model, the Recorder and rebuild-clouds."""

import numpy as np
import pytest

from mamba_policy.real import (
    CameraConfig, CropBox, Intrinsics, RealDataError, TooFewPointsError, depth_to_cloud, pose_matrix,
    voxel_downsample,
)
from mamba_policy.real.recorder import Recorder, rebuild_clouds
from mamba_policy.real.sources import DepthNoise

INTR = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5, 0.001)
# a camera 1 m above the base origin looking straight down (OpenCV axes: z forward = base -z)
DOWN = pose_matrix(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 1.0])


def _cam(**kw):
    base = dict(T_base_cam=DOWN, near=0.1, far=3.0, crop=CropBox((-1, -1, -0.1), (1, 1, 0.5)), num_points=32)
    return CameraConfig(INTR, **{**base, **kw})


def test_hash_is_stable_and_follows_every_setting(tmp_path):
    cam = _cam()
    assert cam.hash() == _cam().hash() and len(cam.hash()) == 16
    assert cam.replace(num_points=33).hash() != cam.hash()
    assert cam.replace(crop=CropBox((-1, -1, 0.0), (1, 1, 0.5))).hash() != cam.hash()
    path = cam.save(tmp_path / "camera.yaml")
    assert CameraConfig.load(path) == cam and CameraConfig.load(path).hash() == cam.hash()
    attrs = cam.attrs()
    assert CameraConfig.from_attrs(attrs) == cam
    attrs["camera_config"]["near"] = 0.2
    with pytest.raises(RealDataError, match="does not match"):
        CameraConfig.from_attrs(attrs)
    with pytest.raises(RealDataError, match="unknown camera config keys"):
        CameraConfig.from_dict({**cam.to_dict(), "focal": 1})


def test_a_flat_floor_seen_from_above_lands_on_z0_with_the_pinhole_extent():
    depth = np.full((48, 64), 1000, np.uint16)  # 1 m in 1 mm units
    full = depth_to_cloud(depth, _cam(crop=None, num_points=48 * 64))
    pts = full.points
    assert np.allclose(pts[:, 2], 0.0, atol=1e-9)
    # pixel (u, v) -> x = (u - cx) / fx, y = -(v - cy) / fy at 1 m (camera y points down = base -y)
    assert np.isclose(pts[:, 0].max(), (63 - 31.5) / 50) and np.isclose(pts[:, 1].max(), 23.5 / 50)
    # DP3's row-vector transforms (points @ T) are the transpose
    T_rows = DOWN.T
    p_cam = np.array([0.1, 0.2, 1.0, 1.0])
    assert np.allclose(p_cam @ T_rows, DOWN @ p_cam)
    assert np.allclose(CameraConfig.from_row_vector_transform(T_rows), DOWN)


def test_near_far_holes_and_too_few_points():
    depth = np.full((48, 64), 1000, np.uint16)
    depth[:, :32] = 0  # holes
    depth[:10] = 5000  # beyond far
    cloud = depth_to_cloud(depth, _cam())
    assert cloud.num_valid == 38 * 32 and cloud.points.shape == (32, 3)
    depth[:] = 0
    depth[0, 40:45] = 1000
    with pytest.raises(TooFewPointsError, match="only 5 points"):
        depth_to_cloud(depth, _cam(too_few="error"))
    with pytest.warns(UserWarning, match="zero-padding 27"):
        padded = depth_to_cloud(depth, _cam(too_few="pad")).points
    assert np.all(padded[5:] == 0)


def test_voxel_grid_keeps_one_point_per_occupied_voxel():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.5, 0.5, (20000, 3))
    crop = CropBox((-0.6, -0.6, -0.6), (0.6, 0.6, 0.6))
    for box in (crop, None):
        keep = voxel_downsample(pts, 0.05, box)
        low = np.asarray(box.low) if box else pts.min(0)
        cells = np.floor((pts - low) / 0.05).astype(int)
        assert len(keep) == len(np.unique(cells, axis=0)) == len(np.unique(cells[keep], axis=0))
        assert np.all(np.diff(keep) > 0)


def test_depth_noise_grows_with_depth_squared_and_leaves_holes_at_edges():
    noise = DepthNoise(sigma_1m=0.004, edge_jump=0.05, edge_hole_prob=1.0, dropout=0.0, unit=0.0001)
    rng = np.random.default_rng(0)
    flat1, flat2 = np.full((200, 200), 1.0), np.full((200, 200), 2.0)
    s1 = (noise.apply(flat1, rng) * 1e-4 - 1.0).std()
    s2 = (noise.apply(flat2, rng) * 1e-4 - 2.0).std()
    assert abs(s1 - 0.004) < 4e-4 and abs(s2 / s1 - 4.0) < 0.3
    step = np.where(np.arange(200)[None, :] < 100, 1.0, 1.5) * np.ones((200, 1))
    out = noise.apply(step, rng)
    assert np.all(out[:, 99:101] == 0) and np.all(out[:, 90:98] > 0)
    clean = DepthNoise.clean(0.001).apply(np.array([[0.9996, 1.2, 9.0]]), rng, far=5.0)
    assert clean.tolist() == [[1000, 1200, 0]] and clean.dtype == np.uint16
    again = DepthNoise().apply(flat1, np.random.default_rng(3))
    assert np.array_equal(again, DepthNoise().apply(flat1, np.random.default_rng(3)))


def test_recorder_writes_each_episode_and_rebuild_clouds_uses_a_new_crop(tmp_path):
    cam = _cam()
    rng = np.random.default_rng(0)
    rec = Recorder(tmp_path / "rec.zarr", cam, {"task_id": "real/test"})
    frames = []
    for ep in range(2):
        for t in range(3):
            depth = rng.integers(900, 1100, (48, 64)).astype(np.uint16)
            frames.append(depth)
            rec.add(depth, [t, ep], [0.5 * t], timestamp=0.1 * t)
        with pytest.raises(RealDataError, match="timestamps must increase"):
            rec.add(depth, [0, 0], [0], timestamp=0.0)
        rec.end_episode()
    rec.add(frames[0], [9, 9], [9], timestamp=0.0)
    rec.discard_episode()
    assert rec.end_episode() is None
    rec.close()  # the writer commits in the background: wait for it before reading
    from mamba_policy.data.replay_buffer import ReplayBuffer

    buf = ReplayBuffer.load(tmp_path / "rec.zarr")
    assert buf.n_episodes == 2 and np.array_equal(buf.data["depth"], np.stack(frames))
    assert buf.attrs["camera_config_hash"] == cam.hash() and buf.attrs["task_id"] == "real/test"
    assert np.array_equal(buf.data["extrinsics"][0], DOWN)
    tight = CropBox((-0.2, -0.2, -0.1), (0.2, 0.2, 0.5))
    with pytest.raises(ValueError, match="pass --overwrite"):
        rebuild_clouds(tmp_path / "rec.zarr", crop=tight)
    out = rebuild_clouds(tmp_path / "rec.zarr", tmp_path / "tight.zarr", crop=tight, num_points=16)
    new = ReplayBuffer.load(out)
    want = depth_to_cloud(frames[4], cam.replace(crop=tight, num_points=16)).points
    assert np.array_equal(new.data["point_cloud"][4], want)
    assert new.attrs["camera_config_hash"] == cam.replace(crop=tight, num_points=16).hash()
    assert np.all(np.abs(new.data["point_cloud"][..., :2]) < 0.2)
    assert np.array_equal(new.data["state"], buf.data["state"])


def test_the_noisy_sim_camera_is_the_shared_function_on_noisy_depth():
    from mamba_policy.sim.metaworld import MetaWorldEnv

    noise = DepthNoise()
    env = MetaWorldEnv("metaworld/drawer-open", 64, camera_noise=noise.to_dict())
    try:
        env.reset(seed=4)
        cam = env.camera
        cam.seed_noise(11)
        frame = cam.capture(env.data)
        raw = noise.apply(cam.render_depth(env.data), np.random.default_rng(11), far=0.999 * cam.far)
        assert np.array_equal(frame.raw_depth, raw)
        want = depth_to_cloud(raw, cam.camera_config(env.data), warn=False).points
        assert np.array_equal(frame.points, want)
        o1, _ = env.reset(seed=4)
        o2, _ = env.reset(seed=4)
        assert np.array_equal(o1["point_cloud"], o2["point_cloud"])  # the noise follows the reset seed
    finally:
        env.close()


def test_the_sensor_path_crops_exactly_like_unprojecting_every_pixel():
    from mamba_policy.real.cloud import unproject_sensor

    rng = np.random.default_rng(1)
    depth = rng.integers(300, 1700, (48, 64)).astype(np.uint16)
    depth[rng.random((48, 64)) < 0.1] = 0
    T = pose_matrix(np.array([[1, 0, 0], [0, -0.6, 0.8], [0, -0.8, -0.6]]), [0.1, -0.2, 0.9])
    for crop in (CropBox((-0.2, 0.0, 0.0), (0.3, 0.6, 0.4)), CropBox((-5, -5, -5), (5, 5, 5))):
        cam = CameraConfig(INTR, T_base_cam=T, near=0.1, far=3.0, crop=crop, num_points=10**5)
        flat = depth.reshape(-1) * INTR.depth_scale
        pix = np.flatnonzero((flat > 0.1) & (flat < 3.0))
        pts = unproject_sensor(depth * INTR.depth_scale, INTR, T, pix)
        keep = crop.contains(pts)
        cloud = depth_to_cloud(depth, cam, warn=False)
        assert np.array_equal(cloud.pixels, pix[keep]) and 0 < cloud.num_cropped
        assert np.array_equal(cloud.points[: cloud.num_cropped], pts[keep].astype(np.float32))
        # and the float32 path agrees with the float64 one to float32 rounding
        ref = depth_to_cloud(depth * INTR.depth_scale, cam, warn=False)
        assert abs(ref.num_cropped - cloud.num_cropped) <= 2


def test_image_support_counts_the_8_neighbours_that_are_in_the_set():
    from mamba_policy.real.cloud import image_support

    W, H = 7, 5
    block = [r * W + c for r in range(1, 4) for c in range(1, 4)]  # a 3 x 3 block: centre 8, corners 3
    lone = [0 * W + 6]  # a corner pixel with no neighbour in the set
    counts = dict(zip(block + lone, image_support(np.array(block + lone), W).tolist()))
    assert counts[2 * W + 2] == 8 and counts[1 * W + 1] == 3 and counts[1 * W + 2] == 5 and counts[6] == 0
    assert image_support(np.array([], dtype=np.int64), W).shape == (0,)


def test_the_speckle_filter_drops_isolated_pixels_and_keeps_surfaces():
    depth = np.full((48, 64), 2000, np.uint16)  # the floor, 2 m down: outside the crop (z >= -0.1)
    depth[10:30, 10:40] = 700  # a box top at z = 0.3: inside
    speckle = [(40, 5), (44, 50), (3, 60)]
    for r, c in speckle:
        depth[r, c] = 900  # single pixels noise lifted into the crop
    plain = depth_to_cloud(depth, _cam(num_points=64, too_few="pad"), warn=False)
    filtered = depth_to_cloud(depth, _cam(num_points=64, too_few="pad", min_neighbours=3), warn=False)
    assert plain.num_cropped == 20 * 30 + 3 and filtered.num_cropped == 20 * 30
    assert np.allclose(filtered.points[:, 2], 0.3, atol=1e-3)
    assert (np.abs(plain.points[:, 2] - 0.1) < 1e-3).sum() == 3  # FPS took every speckle point
    assert "min_neighbours" not in _cam().to_dict() and _cam(min_neighbours=3).hash() != _cam().hash()
    with pytest.raises(RealDataError, match="min_neighbours"):
        _cam(min_neighbours=9)


def test_the_noisy_metaworld_camera_with_its_filter_sees_what_the_clean_one_sees():
    from scipy.spatial import cKDTree

    from mamba_policy.sim.metaworld import MetaWorldEnv

    clean = MetaWorldEnv("metaworld/drawer-open", 512)
    noisy = {k: MetaWorldEnv("metaworld/drawer-open", 512, camera_noise=DepthNoise(), min_neighbours=k)
             for k in (0, None)}  # None: the default for a noisy camera (3)
    try:
        far = {}
        for k, env in noisy.items():
            far[k] = 0
            for seed in range(3):
                ref = cKDTree(clean.reset(seed=seed)[0]["point_cloud"])
                d, _ = ref.query(env.reset(seed=seed)[0]["point_cloud"])
                far[k] += int((d > 0.03).sum())  # points 3 cm from any clean point: table speckle
        assert noisy[None].min_neighbours == 3
        assert far[0] > 100 and far[None] <= 15, far
    finally:
        clean.close()
        for env in noisy.values():
            env.close()
