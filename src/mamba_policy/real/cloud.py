"""The one depth -> point cloud function, shared by the sim cameras, recording, import, training and the
robot runner: depth image -> camera-frame points (pinhole, OpenCV axes: x right, y down, z forward) ->
base frame -> near/far and crop box -> optional speckle filter -> optional voxel grid -> farthest point
sampling to a fixed count.

Extrinsics are ``T_base_cam`` (4x4, column vectors): ``p_base = R @ p_cam + t``. DP3's scripts multiply
row vectors (``points @ T``), which is the transpose of this; :meth:`CameraConfig.from_row_vector_transform`
converts.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Literal, Sequence

import numpy as np

from .errors import EmptyCropError, IntrinsicsMismatchError, TooFewPointsError, WrongEncodingError

if TYPE_CHECKING:
    from .camera import CameraConfig, Intrinsics

FpsMethod = Literal["bucket", "exact"]

# Height of the KD-tree used by fpsample's bucket FPS (bucket size 2**h). h=5 gave the same coverage
# radius as exact FPS on 6k-point MetaWorld clouds at 1/8 of the time (docs/metaworld.md).
_BUCKET_HEIGHT = 5
# A dense voxel grid above this many cells falls back to sorting (slower, no memory spike).
_MAX_GRID_CELLS = 64_000_000


class PointCloudPaddingWarning(UserWarning):
    """Fewer points than requested survived the crop; the cloud was zero-padded."""


@dataclass(frozen=True)
class CropBox:
    """Axis-aligned box in world (base) coordinates, metres; a point is kept when strictly inside."""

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
        mask = (points[..., 0] > self.low[0]) & (points[..., 0] < self.high[0])
        for k in (1, 2):
            mask &= points[..., k] > self.low[k]
            mask &= points[..., k] < self.high[k]
        return mask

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


def farthest_point_sample(
    points: np.ndarray, num_points: int, method: FpsMethod = "bucket", *, warn: bool = True
) -> np.ndarray:
    """Pick `num_points` rows of `points` (N, D) by farthest point sampling on xyz.

    ``exact`` is vanilla FPS starting at row 0 (the reference's rule). ``bucket`` is fpsample's
    KD-tree bucket FPS (QuickFPS): a different but equally even selection at about 1/8 of the time. Both
    are deterministic. When N < num_points all points are kept and zeros are appended (as the reference
    does), with a :class:`PointCloudPaddingWarning`.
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


@lru_cache(maxsize=8)
def _rays(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    u = (np.arange(width) - cx) / fx
    v = (np.arange(height) - cy) / fy
    uu, vv = np.meshgrid(u, v)
    rays = np.stack([uu, vv, np.ones_like(uu)], axis=-1).reshape(-1, 3)
    rays.setflags(write=False)
    return rays


def pixel_rays_cv(intrinsics: "Intrinsics") -> np.ndarray:
    """Camera-frame ray of every pixel (H*W, 3), OpenCV axes, unit z: a pixel at depth z is ``z * ray``.

    Pixel (row v, column u) has its centre at (u, v), as in OpenCV and the RealSense SDK.
    """
    i = intrinsics
    return _rays(int(i.width), int(i.height), float(i.fx), float(i.fy), float(i.cx), float(i.cy))


def depth_in_metres(depth: np.ndarray, intrinsics: "Intrinsics") -> np.ndarray:
    """uint16 (times ``depth_scale``) or float metres -> metres, checked against the intrinsics' size."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise WrongEncodingError(f"a depth image must be (H, W), got shape {depth.shape}")
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise IntrinsicsMismatchError(
            f"depth frame is {depth.shape[1]}x{depth.shape[0]} but the intrinsics are for "
            f"{intrinsics.width}x{intrinsics.height}"
        )
    if depth.dtype == np.uint16:
        return depth * float(intrinsics.depth_scale)
    if np.issubdtype(depth.dtype, np.floating):
        return depth
    raise WrongEncodingError(f"depth must be uint16 (with a depth scale) or float metres, got {depth.dtype}")


def unproject(depth_m: np.ndarray, intrinsics: "Intrinsics", T_base_cam: np.ndarray,
              pixels: np.ndarray | None = None) -> np.ndarray:
    """Pixels as base-frame points (M, 3) float64: all of them row-major, or the flat indices `pixels`."""
    T = np.asarray(T_base_cam, dtype=np.float64)
    rays, d = pixel_rays_cv(intrinsics), depth_m.reshape(-1, 1)
    cam = rays * d if pixels is None else rays[pixels] * d[pixels]
    return cam @ T[:3, :3].T + T[:3, 3].reshape(1, 3)


@lru_cache(maxsize=4)
def _base_rays(intr: tuple, T: tuple) -> tuple[np.ndarray, np.ndarray]:
    rays = _rays(*intr) @ np.asarray(T)[:3, :3].T
    rays = rays.astype(np.float32)
    t = np.asarray(T)[:3, 3].astype(np.float32)
    rays.setflags(write=False)
    return rays, t


def unproject_sensor(depth_m: np.ndarray, intrinsics: "Intrinsics", T_base_cam: np.ndarray,
                     pixels: np.ndarray) -> np.ndarray:
    """The float32 path for sensor (uint16) frames: rays turned into the base frame once per camera pose,
    then one gather, one product and one sum per point (a 848x480 frame in about 2 ms)."""
    i = intrinsics
    key = (int(i.width), int(i.height), float(i.fx), float(i.fy), float(i.cx), float(i.cy))
    rays, t = _base_rays(key, tuple(map(tuple, np.asarray(T_base_cam, dtype=np.float64))))
    d = depth_m.reshape(-1)[pixels].astype(np.float32)
    return np.take(rays, pixels, axis=0) * d[:, None] + t


@lru_cache(maxsize=4)
def _crop_depths(intr: tuple, T: tuple, low: tuple, high: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, the depths between which its ray is inside the box (slab test), slightly widened: a
    superset of the pixels that pass the crop, so only those are unprojected (the crop still decides)."""
    T_ = np.asarray(T)
    rays = _rays(*intr) @ T_[:3, :3].T
    o = T_[:3, 3]
    lo_d = np.full(len(rays), -np.inf)
    hi_d = np.full(len(rays), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            a, b = (low[k] - o[k]) / rays[:, k], (high[k] - o[k]) / rays[:, k]
            flat = rays[:, k] == 0
            inside = low[k] < o[k] < high[k]
            lo_d = np.maximum(lo_d, np.where(flat, -np.inf if inside else np.inf, np.minimum(a, b)))
            hi_d = np.minimum(hi_d, np.where(flat, np.inf if inside else -np.inf, np.maximum(a, b)))
    margin = 1e-4 + 1e-4 * np.abs(lo_d)
    lo_d, hi_d = lo_d - margin, hi_d + 1e-4 + 1e-4 * np.abs(hi_d)
    lo_d.setflags(write=False)
    hi_d.setflags(write=False)
    return lo_d, hi_d


def voxel_downsample(points: np.ndarray, voxel: float, crop: CropBox | None = None) -> np.ndarray:
    """Indices (sorted) of one point per occupied voxel of side `voxel`: the last one in row order.

    A dense grid over the crop box (or the points' bounds) finds the voxels in one scatter and one gather,
    about 10x faster than sorting the keys on a full frame.
    """
    if voxel <= 0:
        raise ValueError(f"voxel size must be positive, got {voxel}")
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    xyz = points[:, :3]
    low = np.asarray(crop.low) if crop is not None else xyz.min(0)
    high = np.asarray(crop.high) if crop is not None else xyz.max(0)
    dims = np.maximum(np.ceil((high - low) / voxel).astype(np.int64), 1) + 1
    cell = np.clip(((xyz - low) / voxel).astype(np.int64), 0, dims - 1)
    keys = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    cells = int(np.prod(dims))
    if cells > _MAX_GRID_CELLS:
        order = np.unique(keys[::-1], return_index=True)[1]
        return np.sort(n - 1 - order)
    grid = _grid(cells)
    own = np.arange(n, dtype=np.int32)
    grid[keys] = own  # numpy keeps the last write to a repeated index
    return np.flatnonzero(grid[keys] == own)


_GRID: list[np.ndarray] = []


def image_support(pixels: np.ndarray, width: int) -> np.ndarray:
    """For each flat pixel index in `pixels`, how many of its 8 image neighbours are in `pixels` too.

    Sensor noise pushes scattered single pixels of a large surface (the table under a crop box's floor)
    across the crop's faces. Farthest point sampling seeks out exactly such isolated points, so a few
    hundred of them take a large share of the cloud. A real surface inside the crop has neighbours there.
    """
    pixels = np.asarray(pixels, dtype=np.int64)
    if len(pixels) == 0:
        return np.zeros(0, dtype=np.uint8)
    rows, cols = np.divmod(pixels, width)
    r0, r1 = int(rows.min()), int(rows.max()) + 1  # only the band of rows the pixels occupy
    mask = np.zeros((r1 - r0 + 2, width + 2), dtype=np.uint8)
    mask[rows - r0 + 1, cols + 1] = 1
    h = r1 - r0
    count = np.zeros((h, width), dtype=np.uint8)
    for dr in range(3):
        for dc in range(3):
            if dr != 1 or dc != 1:
                count += mask[dr:dr + h, dc:dc + width]
    return count[rows - r0, cols]


def _grid(cells: int) -> np.ndarray:
    """A reused scratch grid: only cells written in this call are ever read, so it is never cleared."""
    if not _GRID or _GRID[0].size < cells:
        _GRID[:] = [np.empty(cells, dtype=np.int32)]
    return _GRID[0][:cells]


@dataclass
class Cloud:
    """One frame's fixed-size cloud and what it was made from."""

    points: np.ndarray  # (P, 3) xyz, or (P, 6) xyz + rgb 0..255, float32
    num_valid: int  # pixels with near < depth < far
    num_cropped: int  # of those, inside the crop box (and kept by the speckle filter)
    num_sampled_from: int  # after the voxel grid (= num_cropped without one)
    pixels: np.ndarray  # flat pixel index of every cropped point (num_cropped,)


def depth_to_cloud(
    depth: np.ndarray,
    camera: "CameraConfig",
    *,
    T_base_cam: np.ndarray | None = None,
    rgb: np.ndarray | None = None,
    warn: bool = True,
) -> Cloud:
    """A depth image (uint16 with the intrinsics' depth scale, or float metres) -> a (P, 3|6) cloud.

    `T_base_cam` overrides the camera's extrinsics (a camera that moves, such as a simulator's). Zero and
    NaN depths are holes. ``camera.min_neighbours`` > 0 drops cropped pixels with fewer than that many
    of their 8 image neighbours also cropped (speckle from depth noise; see :func:`image_support`).
    With ``camera.too_few == "error"`` a frame with fewer points than ``camera.num_points`` after the
    crop raises :class:`TooFewPointsError` (:class:`EmptyCropError` when none); with ``"pad"`` it is
    zero-padded with a :class:`PointCloudPaddingWarning`.
    """
    intr = camera.intrinsics
    d = depth_in_metres(depth, intr)
    T = camera.T_base_cam if T_base_cam is None else T_base_cam
    flat = d.reshape(-1)
    valid = (flat > camera.near) & (flat < camera.far)
    num_valid = int(np.count_nonzero(valid))
    # Float depth (simulators) keeps float64 and the unprojection the sim cameras always had, so their clouds
    # stay bit for bit the same; uint16 sensor depth (1 mm or coarser) takes the float32 path, which first
    # drops the pixels whose depth cannot be inside the crop box (a per-pixel depth range, cached per pose).
    sensor = np.asarray(depth).dtype == np.uint16
    if sensor and camera.crop is not None:
        i = intr
        lo_d, hi_d = _crop_depths((i.width, i.height, i.fx, i.fy, i.cx, i.cy),
                                  tuple(map(tuple, np.asarray(T, dtype=np.float64))), camera.crop.low, camera.crop.high)
        valid &= flat > lo_d
        valid &= flat < hi_d
    pix = np.flatnonzero(valid)
    pts = unproject_sensor(d, intr, T, pix) if sensor else unproject(d, intr, T, pix)
    if camera.crop is not None:
        keep = camera.crop.contains(pts)
        pts, pix = pts[keep], pix[keep]
    if camera.min_neighbours:
        keep = image_support(pix, intr.width) >= camera.min_neighbours
        pts, pix = pts[keep], pix[keep]
    num_cropped = len(pix)
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (intr.height, intr.width, 3):
            raise IntrinsicsMismatchError(f"colour image is {rgb.shape}, depth is {(intr.height, intr.width)}")
        pts = np.concatenate([pts.astype(np.float32), rgb.reshape(-1, 3)[pix].astype(np.float32)], axis=1)
    if camera.voxel:
        pts = pts[voxel_downsample(pts, camera.voxel, camera.crop)]
    if len(pts) < camera.num_points and camera.too_few == "error":
        cls = EmptyCropError if len(pts) == 0 else TooFewPointsError
        raise cls(f"only {len(pts)} points survived near/far {camera.near}..{camera.far} m and the crop box "
                  f"{camera.crop.to_list() if camera.crop else None}; the cloud needs {camera.num_points}")
    points = farthest_point_sample(pts, camera.num_points, camera.fps, warn=warn)
    return Cloud(points, num_valid, num_cropped, len(pts), pix)


__all__ = [
    "Cloud", "CropBox", "FpsMethod", "PointCloudPaddingWarning", "depth_in_metres", "depth_to_cloud",
    "farthest_point_sample", "image_support", "pixel_rays_cv", "unproject", "voxel_downsample",
]
