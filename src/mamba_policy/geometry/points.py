"""Operations on point sets that every cloud goes through, whatever made it: the crop box, the speckle
filter (:func:`image_support`), the voxel grid and farthest point sampling to a fixed count. numpy only;
fpsample is imported when a cloud is sampled."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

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


__all__ = [
    "CropBox", "FpsMethod", "PointCloudPaddingWarning", "farthest_point_sample", "image_support", "voxel_downsample",
]
