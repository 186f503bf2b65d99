"""The one depth -> point cloud function, shared by the sim cameras, recording, import, training and the
robot runner.

The definitions live in :mod:`mamba_policy.geometry` (``cloud`` and ``points``), below both the simulators
and the real-data code, so they load with numpy alone; these are the names the real-data modules import.
"""

from __future__ import annotations

from ..geometry.cloud import Cloud, depth_in_metres, depth_to_cloud, pixel_rays_cv, unproject, unproject_sensor
from ..geometry.points import (
    CropBox, FpsMethod, PointCloudPaddingWarning, farthest_point_sample, image_support, voxel_downsample,
)

__all__ = [
    "Cloud", "CropBox", "FpsMethod", "PointCloudPaddingWarning", "depth_in_metres", "depth_to_cloud",
    "farthest_point_sample", "image_support", "pixel_rays_cv", "unproject", "unproject_sensor", "voxel_downsample",
]
