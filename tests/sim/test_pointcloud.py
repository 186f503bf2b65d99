"""Camera geometry, crop and farthest point sampling, on a small hand-written MuJoCo scene."""

from __future__ import annotations

import warnings

import mujoco
import numpy as np
import pytest

from mamba_policy.sim.pointcloud import (
    CameraSpec,
    CropBox,
    PointCloudCamera,
    PointCloudPaddingWarning,
    depth_to_world,
    farthest_point_sample,
    pixel_rays,
)

# A floor plane, a red box and a green sphere; one camera straight down, one tilted, with fovy != 45.
SCENE = """
<mujoco>
  <visual><global offwidth="256" offheight="256"/></visual>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1" rgba="0 0 1 1"/>
    <geom name="box" type="box" pos="0.2 -0.1 0.1" size="0.1 0.15 0.1" rgba="1 0 0 1"/>
    <geom name="ball" type="sphere" pos="-0.3 0.25 0.15" size="0.15" rgba="0 1 0 1"/>
    <camera name="down" pos="0 0 1.5" fovy="50"/>
    <camera name="tilted" pos="1.2 -1.0 1.1" xyaxes="0.64 0.77 0 -0.4 0.33 0.85" fovy="40"/>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def scene():
    model = mujoco.MjModel.from_xml_string(SCENE)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def _unproject(model, data, name, height, width):
    cam = PointCloudCamera(model, CameraSpec(name, height, width, crop=None, num_points=64))
    try:
        depth = cam.render_depth(data)
    finally:
        cam.close()
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    pts = depth_to_world(depth, model.cam_fovy[cid], data.cam_xpos[cid], data.cam_xmat[cid])
    return depth, pts, cid


def test_pixel_rays_span_the_vertical_field_of_view():
    rays = pixel_rays(48, 64, 50.0).reshape(48, 64, 3)
    assert np.allclose(rays[..., 2], -1.0)
    # Top row centre points up by (fovy/2 minus half a pixel); rows are symmetric about the axis.
    half = np.degrees(np.arctan(rays[0, :, 1].max()))
    f = 0.5 * 48 / np.tan(np.radians(25.0))
    assert half == pytest.approx(np.degrees(np.arctan(23.5 / f)), abs=1e-6)
    assert np.allclose(rays[..., 1], -rays[::-1, :, 1])
    assert np.allclose(rays[..., 0], -rays[:, ::-1, 0])
    assert rays[0, 0, 0] < 0 < rays[0, 0, 1]  # top-left pixel: left (-x) and up (+y)


def test_plane_seen_from_above_lands_on_z0_with_the_right_extent(scene):
    model, data = scene
    depth, pts, _ = _unproject(model, data, "down", 48, 64)  # non-square: fovy is vertical
    floor = pts[pts[:, 2] < 0.01]
    assert len(floor) > 0.7 * depth.size
    assert np.abs(floor[:, 2]).max() < 1e-4
    # Straight down from 1.5 m with fovy 50: the image spans +-1.5*tan(25 deg) in world y (rows) and
    # 64/48 of that in x (columns), up to half a pixel.
    half_y = 1.5 * np.tan(np.radians(25.0))
    px = 2 * half_y / 48
    assert floor[:, 1].max() == pytest.approx(half_y - px / 2, abs=px)
    assert floor[:, 0].max() == pytest.approx(half_y * 64 / 48 - px / 2, abs=px)
    # The box top is at z = 0.2 exactly over its footprint (the ball, at y >= 0.1, also crosses z = 0.2).
    top = pts[(np.abs(pts[:, 2] - 0.2) < 1e-3) & (pts[:, 1] < 0.08)]
    assert len(top) > 20
    assert np.all(np.abs(top[:, 0] - 0.2) <= 0.1 + px) and np.all(np.abs(top[:, 1] + 0.1) <= 0.15 + px)


@pytest.mark.parametrize("camera", ["down", "tilted"])
def test_unprojected_pixels_agree_with_mj_ray(scene, camera):
    model, data = scene
    h, w = 60, 80
    depth, pts, cid = _unproject(model, data, camera, h, w)
    rays = pixel_rays(h, w, model.cam_fovy[cid])
    rot = data.cam_xmat[cid].reshape(3, 3)
    rng = np.random.default_rng(0)
    errors = []
    for i in rng.choice(h * w, size=200, replace=False):
        direction = rot @ rays[i]
        direction /= np.linalg.norm(direction)
        geom = np.zeros(1, dtype=np.int32)
        dist = mujoco.mj_ray(model, data, data.cam_xpos[cid], direction, None, 1, -1, geom)
        if dist < 0:
            continue
        hit = data.cam_xpos[cid] + dist * direction
        errors.append(np.linalg.norm(hit - pts[i]))
    assert len(errors) > 150
    assert np.median(errors) < 2e-3
    assert np.percentile(errors, 90) < 5e-3


def test_capture_crops_samples_and_colours(scene):
    model, data = scene
    box = CropBox((-1.0, -1.0, 0.01), (1.0, 1.0, 1.0))  # everything above the floor
    spec = CameraSpec("tilted", 64, 64, crop=box, num_points=128, rgb=True, fps="exact")
    with PointCloudCamera(model, spec) as cam:
        frame = cam.capture(data)
    assert frame.points.shape == (128, 6) and frame.points.dtype == np.float32
    assert frame.num_cropped > 128
    assert box.contains(frame.points).all()
    # Colours come from the same pixels: box points (x > 0.05) are red, ball points (x < -0.1) green.
    xyz, rgb = frame.points[:, :3], frame.points[:, 3:]
    red = rgb[xyz[:, 0] > 0.05]
    green = rgb[xyz[:, 0] < -0.1]
    assert len(red) > 10 and len(green) > 10
    assert np.all(red[:, 0] > red[:, 1]) and np.all(green[:, 1] > green[:, 0])
    assert rgb.min() >= 0 and rgb.max() <= 255


def test_unknown_camera_names_the_ones_that_exist(scene):
    model, _ = scene
    with pytest.raises(ValueError, match="'nope' is not in the model.*down"):
        PointCloudCamera(model, CameraSpec("nope"))


def test_crop_box_is_strict_and_validated():
    box = CropBox((0, 0, 0), (1, 1, 1))
    pts = np.array([[0.5, 0.5, 0.5], [0.0, 0.5, 0.5], [1.0, 0.5, 0.5], [0.5, 0.5, 1.2]])
    assert box.contains(pts).tolist() == [True, False, False, False]
    assert CropBox.from_list(box.to_list()) == box
    assert box.corners().shape == (8, 3)
    with pytest.raises(ValueError, match="below the upper"):
        CropBox((0, 0, 1), (1, 1, 1))


def _naive_fps(points: np.ndarray, n: int) -> np.ndarray:
    chosen = [0]
    dist = np.linalg.norm(points - points[0], axis=1)
    for _ in range(n - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=1))
    return np.array(chosen)


def test_exact_fps_matches_a_naive_implementation_and_both_methods_are_deterministic():
    pts = np.random.default_rng(1).normal(size=(400, 3)).astype(np.float32)
    exact = farthest_point_sample(pts, 32, "exact")
    assert np.array_equal(exact, pts[_naive_fps(pts, 32)])
    a = farthest_point_sample(pts, 32, "bucket")
    b = farthest_point_sample(pts, 32, "bucket")
    assert np.array_equal(a, b)
    assert np.array_equal(exact[0], pts[0])  # exact FPS starts at row 0
    # Bucket FPS covers the cloud about as well as exact FPS.
    def coverage(s):
        return np.linalg.norm(pts[:, None] - s[None], axis=-1).min(axis=1).max()
    assert coverage(a) < 1.3 * coverage(exact)
    # Extra channels follow their points.
    six = np.concatenate([pts, pts * 10], axis=1)
    out = farthest_point_sample(six, 16, "exact")
    assert np.allclose(out[:, 3:], out[:, :3] * 10)


def test_too_few_points_are_zero_padded_with_a_warning_giving_the_count():
    pts = np.random.default_rng(2).uniform(1, 2, size=(10, 3))
    with pytest.warns(PointCloudPaddingWarning, match="only 10 points.*16 requested.*padding 6"):
        out = farthest_point_sample(pts, 16)
    assert out.shape == (16, 3)
    assert np.allclose(out[:10], pts) and np.all(out[10:] == 0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        farthest_point_sample(pts, 10)  # exactly enough: no warning
    with pytest.raises(ValueError, match="unknown FPS method"):
        farthest_point_sample(np.zeros((50, 3)), 8, "random")  # type: ignore[arg-type]
