"""Depth image -> world-frame point cloud -> crop box -> fixed-size cloud by farthest point sampling.

Works for any MuJoCo model: the geometry comes from the camera's own vertical field of view and its world
pose (``data.cam_xpos``, ``data.cam_xmat``), so the cloud is in the true world frame, not in the ad-hoc
camera-0 frame of the reference code (docs/reference.md §6.1).
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, Sequence

import numpy as np

if TYPE_CHECKING:  # mujoco is imported lazily so `mamba-policy --help` stays fast
    import mujoco

FpsMethod = Literal["bucket", "exact"]

# Height of the KD-tree used by fpsample's bucket FPS (bucket size 2**h). h=5 gave the same coverage
# radius as exact FPS on 6k-point MetaWorld clouds at 1/8 of the time (docs/metaworld.md).
_BUCKET_HEIGHT = 5


class PointCloudPaddingWarning(UserWarning):
    """Fewer points than requested survived the crop; the cloud was zero-padded."""


@dataclass(frozen=True)
class CropBox:
    """Axis-aligned box in world coordinates (metres); a point is kept when strictly inside."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]

    def __post_init__(self) -> None:
        low = tuple(float(v) for v in self.low)
        high = tuple(float(v) for v in self.high)
        if len(low) != 3 or len(high) != 3:
            raise ValueError(f"crop box needs 3 lower and 3 upper bounds, got {self.low} and {self.high}")
        if not all(lo < hi for lo, hi in zip(low, high)):
            raise ValueError(f"crop box lower bounds {low} must be below the upper bounds {high}")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean mask of the points (..., >=3) whose xyz lies strictly inside the box."""
        xyz = points[..., :3]
        return np.all((xyz > np.asarray(self.low)) & (xyz < np.asarray(self.high)), axis=-1)

    def to_list(self) -> list[list[float]]:
        """JSON-friendly ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]``."""
        return [list(self.low), list(self.high)]

    @classmethod
    def from_list(cls, bounds: Sequence[Sequence[float]]) -> "CropBox":
        """Inverse of :meth:`to_list`."""
        if len(bounds) != 2:
            raise ValueError(f"crop box must be [[xmin, ymin, zmin], [xmax, ymax, zmax]], got {bounds!r}")
        return cls(tuple(bounds[0]), tuple(bounds[1]))  # type: ignore[arg-type]

    def corners(self) -> np.ndarray:
        """The 8 corners (8, 3), for drawing."""
        lo, hi = np.asarray(self.low), np.asarray(self.high)
        idx = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        return np.where(idx == 0, lo, hi)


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


def farthest_point_sample(
    points: np.ndarray, num_points: int, method: FpsMethod = "bucket", *, warn: bool = True
) -> np.ndarray:
    """Pick `num_points` rows of `points` (N, D) by farthest point sampling on xyz.

    ``exact`` is vanilla FPS starting at row 0 (the reference's rule). ``bucket`` is fpsample's
    KD-tree bucket FPS (QuickFPS): a different but equally even selection (same coverage radius on
    MetaWorld clouds) at about 1/8 of the time. Both are deterministic: the start index is fixed (for
    ``bucket`` it indexes fpsample's internal tree order). When N < num_points all points are kept and
    zeros are appended (as the reference does), with a :class:`PointCloudPaddingWarning`.
    """
    import fpsample

    if num_points <= 0:
        raise ValueError(f"number of points must be positive, got {num_points}")
    points = np.asarray(points, dtype=np.float32)
    n = points.shape[0]
    if n < num_points:
        if warn:
            warnings.warn(
                f"only {n} points survived the crop, fewer than the {num_points} requested; "
                f"zero-padding {num_points - n} points",
                PointCloudPaddingWarning,
                stacklevel=2,
            )
        out = np.zeros((num_points, points.shape[1]), dtype=np.float32)
        out[:n] = points
        return out
    if n == num_points:
        return points.copy()
    xyz = np.ascontiguousarray(points[:, :3])
    if method == "exact":
        idx = fpsample.fps_sampling(xyz, num_points, start_idx=0)
    elif method == "bucket":
        idx = fpsample.bucket_fps_kdline_sampling(xyz, num_points, h=_BUCKET_HEIGHT, start_idx=0)
    else:
        raise ValueError(f"unknown FPS method {method!r}; use 'bucket' or 'exact'")
    return points[np.asarray(idx, dtype=np.int64)]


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


@dataclass
class CloudFrame:
    """One camera frame: the fixed-size cloud and what it was made from."""

    points: np.ndarray  # (P, 3) xyz, or (P, 6) xyz + rgb in 0..255
    num_cropped: int  # points inside the crop box before sampling
    depth: np.ndarray  # (H, W) metres, row 0 at the top
    rgb: np.ndarray | None = None  # (H, W, 3) uint8 when colour was requested


def ensure_gl_backend() -> None:
    """Pick headless EGL rendering unless the user chose a backend; must run before importing mujoco."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


class PointCloudCamera:
    """Owns a `mujoco.Renderer` for one camera and turns the current `MjData` into a point cloud.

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
        self._rays = pixel_rays(spec.height, spec.width, float(model.cam_fovy[cam_id]))
        self._fovy = float(model.cam_fovy[cam_id])

    @property
    def far(self) -> float:
        """Distance of the far clipping plane: background pixels read this depth."""
        return float(self.model.vis.map.zfar * self.model.stat.extent)

    def render_depth(self, data: "mujoco.MjData") -> np.ndarray:
        """Linear depth in metres (H, W), row 0 at the top."""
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
        depth = self.render_depth(data)
        pts, pix = self.world_points(data, depth)
        if spec.crop is not None:
            keep = spec.crop.contains(pts)
            pts, pix = pts[keep], pix[keep]
        rgb = None
        if spec.rgb:
            rgb = self.render_rgb(data)
            colours = rgb.reshape(-1, 3)[pix].astype(np.float32)
            pts = np.concatenate([pts.astype(np.float32), colours], axis=1)
        cloud = farthest_point_sample(pts, spec.num_points, spec.fps)
        return CloudFrame(points=cloud, num_cropped=int(pts.shape[0]), depth=depth, rgb=rgb)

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
