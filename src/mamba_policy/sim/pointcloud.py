"""Depth image -> world-frame point cloud -> crop box -> fixed-size cloud by farthest point sampling.

Works for any MuJoCo model: the geometry comes from the camera's own vertical field of view and its world
pose (``data.cam_xpos``, ``data.cam_xmat``), so the cloud is in the true world frame, not in the ad-hoc
camera-0 frame of the reference code (docs/reference.md §6.1).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..geometry.camera import CameraConfig, Intrinsics, mujoco_camera_pose
from ..geometry.cloud import depth_to_cloud
from ..geometry.noise import DepthNoise
from ..geometry.points import (  # noqa: F401 - re-exported: the sim's names for the shared geometry
    CropBox, FpsMethod, PointCloudPaddingWarning, farthest_point_sample,
)

if TYPE_CHECKING:  # mujoco is imported lazily so `mamba-policy --help` stays fast
    import mujoco

def camera_kwargs_from_attrs(attrs: dict, suite: str, label: str) -> dict:
    """Env keyword arguments that reproduce the observations of a demo file of ``suite`` (from its attributes):
    the same point count, colour channels, FPS method and crop box as its demos."""
    if attrs.get("suite") != suite or "crop_box" not in attrs:
        raise ValueError(f"these attributes are not from {label} demo file written by `mamba-policy collect`")
    return {
        "num_points": int(attrs["num_points"]),
        "use_rgb": attrs.get("point_cloud_channels") == "xyzrgb",
        "fps": attrs.get("fps", "bucket"),
        "crop": CropBox.from_list(attrs["crop_box"]),
        **({"camera_noise": attrs["camera_noise"]} if attrs.get("camera_noise") else {}),
        **({"min_neighbours": int(attrs["min_neighbours"])} if "min_neighbours" in attrs else {}),
    }


def focal_length_px(fovy_deg: float, height: int) -> float:
    """Focal length in pixels of a MuJoCo camera: fovy is the vertical field of view, pixels are square."""
    if not 0.0 < fovy_deg < 180.0:
        raise ValueError(f"camera fovy must be in (0, 180) degrees, got {fovy_deg}")
    return 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)


def pixel_rays(height: int, width: int, fovy_deg: float) -> np.ndarray:
    """Camera-frame direction of every pixel centre (H*W, 3) with unit depth along the optical axis.

    MuJoCo cameras look down their -z axis with +y up; row 0 of `mujoco.Renderer` output is the top.
    A pixel (row v, column u) at depth z is at ``z * ray``.
    """
    f = focal_length_px(fovy_deg, height)
    u = (np.arange(width) + 0.5 - width / 2.0) / f
    v = (np.arange(height) + 0.5 - height / 2.0) / f
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, -vv, -np.ones_like(uu)], axis=-1).reshape(-1, 3)


def depth_to_world(
    depth: np.ndarray,
    fovy_deg: float,
    cam_xpos: np.ndarray,
    cam_xmat: np.ndarray,
    rays: np.ndarray | None = None,
) -> np.ndarray:
    """Unproject a linear depth image (H, W) in metres to world-frame points (H*W, 3), row-major.

    `rays` may be passed in (from :func:`pixel_rays`) to skip recomputing them every frame.
    """
    if depth.ndim != 2:
        raise ValueError(f"depth image must be (H, W), got shape {depth.shape}")
    h, w = depth.shape
    if rays is None:
        rays = pixel_rays(h, w, fovy_deg)
    rot = np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3)
    cam = rays * depth.reshape(-1, 1)
    return cam @ rot.T + np.asarray(cam_xpos, dtype=np.float64).reshape(1, 3)


@dataclass(frozen=True)
class CameraSpec:
    """Which camera to render and how the cloud is made from it."""

    camera: str
    height: int = 128
    width: int = 128
    crop: CropBox | None = None
    num_points: int = 512
    rgb: bool = False
    fps: FpsMethod = "bucket"
    noise: DepthNoise | None = None  # render like a real depth sensor (uint16, noisy, holes)
    min_neighbours: int = 0  # the speckle filter of CameraConfig (0: off)


@dataclass
class CloudFrame:
    """One camera frame: the fixed-size cloud and what it was made from."""

    points: np.ndarray  # (P, 3) xyz, or (P, 6) xyz + rgb in 0..255
    num_cropped: int  # points inside the crop box before sampling
    depth: np.ndarray  # (H, W) metres, row 0 at the top (after the noise model, when there is one)
    rgb: np.ndarray | None = None  # (H, W, 3) uint8 when colour was requested
    raw_depth: np.ndarray | None = None  # (H, W) uint16 sensor units, with a noise model


def ensure_gl_backend() -> None:
    """Pick headless EGL rendering unless the user chose a backend; must run before importing mujoco."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


class PointCloudCamera:
    """Owns a `mujoco.Renderer` for one camera and turns the current `MjData` into a point cloud.

    The cloud comes from :func:`mamba_policy.geometry.cloud.depth_to_cloud`, the function real cameras use,
    with the camera's pose read from `MjData` at every frame. With a noise model (``spec.noise``) the depth
    is first turned into what a real sensor would give (:class:`mamba_policy.geometry.noise.DepthNoise`).
    Call :meth:`close` (or use it as a context manager) to free the GL context; EGL complains at exit
    about renderers that were never closed.
    """

    def __init__(self, model: "mujoco.MjModel", spec: CameraSpec) -> None:
        ensure_gl_backend()
        import mujoco

        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, spec.camera)
        if cam_id < 0:
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
            raise ValueError(f"camera {spec.camera!r} is not in the model; it has {names}")
        if np.any(model.cam_sensorsize[cam_id] > 0):
            raise ValueError(
                f"camera {spec.camera!r} uses sensorsize/focal intrinsics; only fovy cameras are supported"
            )
        self.model = model
        self.spec = spec
        self.cam_id = int(cam_id)
        fit_offscreen_buffer(model, spec.height, spec.width)
        self._renderer = mujoco.Renderer(model, spec.height, spec.width)
        disable_costly_lighting(self._renderer)
        self._fovy = float(model.cam_fovy[cam_id])
        self._rays = pixel_rays(spec.height, spec.width, self._fovy)
        self._rng = np.random.default_rng()
        self.config = self.camera_config()

    def camera_config(self, data: "mujoco.MjData | None" = None) -> CameraConfig:
        """This camera as a real one: intrinsics from fovy, pose from `data` (identity without it).

        Background pixels read the far clipping plane and are dropped like a real sensor's out-of-range
        pixels: ``far`` is just below it. With a noise model, depth is uint16 in its unit.
        """
        noise = self.spec.noise
        scale = 1.0 if noise is None else float(noise.unit)
        pose = {} if data is None else {"T_base_cam": self.pose(data)}
        return CameraConfig(
            Intrinsics.from_fovy(self._fovy, self.spec.width, self.spec.height, scale),
            near=0.0, far=0.999 * self.far, crop=self.spec.crop, voxel=None, num_points=self.spec.num_points,
            fps=self.spec.fps, too_few="pad", name=self.spec.camera, min_neighbours=self.spec.min_neighbours, **pose,
        )

    def pose(self, data: "mujoco.MjData") -> np.ndarray:
        """``T_base_cam`` now (OpenCV axes), from the camera's world pose."""
        return mujoco_camera_pose(data.cam_xmat[self.cam_id], data.cam_xpos[self.cam_id])

    def seed_noise(self, seed: int | None) -> None:
        """Restart the noise model's random stream (an env reset with a seed calls this)."""
        self._rng = np.random.default_rng(seed)

    @property
    def far(self) -> float:
        """Distance of the far clipping plane: background pixels read this depth."""
        return float(self.model.vis.map.zfar * self.model.stat.extent)

    def render_depth(self, data: "mujoco.MjData") -> np.ndarray:
        """Linear depth in metres (H, W), row 0 at the top (noise-free)."""
        r = self._renderer
        r.enable_depth_rendering()
        r.update_scene(data, camera=self.cam_id)
        depth = r.render()
        r.disable_depth_rendering()
        return depth

    def render_rgb(self, data: "mujoco.MjData") -> np.ndarray:
        """Colour image (H, W, 3) uint8 from the same camera, pixel-aligned with the depth image."""
        r = self._renderer
        r.update_scene(data, camera=self.cam_id)
        return r.render()

    def sensor_depth(self, data: "mujoco.MjData") -> np.ndarray:
        """What the sensor gives: float metres without a noise model, uint16 units with one."""
        depth = self.render_depth(data)
        if self.spec.noise is None:
            return depth
        return self.spec.noise.apply(depth, self._rng, far=0.999 * self.far)

    def world_points(self, data: "mujoco.MjData", depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All non-background pixels as world points (M, 3) and their flat pixel indices (M,)."""
        pts = depth_to_world(
            depth, self._fovy, data.cam_xpos[self.cam_id], data.cam_xmat[self.cam_id], rays=self._rays
        )
        valid = np.flatnonzero(depth.reshape(-1) < 0.999 * self.far)
        return pts[valid], valid

    def capture(self, data: "mujoco.MjData") -> CloudFrame:
        """Render, unproject, crop and sample the current state into a (P, 3|6) cloud."""
        spec = self.spec
        depth = self.sensor_depth(data)
        rgb = self.render_rgb(data) if spec.rgb else None
        cloud = depth_to_cloud(depth, self.config, T_base_cam=self.pose(data), rgb=rgb)
        raw = depth if spec.noise is not None else None
        metres = depth * self.config.intrinsics.depth_scale if raw is not None else depth
        return CloudFrame(points=cloud.points, num_cropped=cloud.num_cropped, depth=metres, rgb=rgb, raw_depth=raw)

    def close(self) -> None:
        """Free the GL context now rather than at interpreter exit."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None  # type: ignore[assignment]

    def __enter__(self) -> "PointCloudCamera":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def disable_costly_lighting(renderer: "mujoco.Renderer") -> None:
    """Turn off shadows and reflections: on the CPU (llvmpipe) they make an RGB frame 4-10x slower."""
    import mujoco

    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False


def fit_offscreen_buffer(model: "mujoco.MjModel", height: int, width: int) -> None:
    """Grow the model's offscreen buffer so a renderer of this size can be created."""
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), int(width))
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), int(height))
