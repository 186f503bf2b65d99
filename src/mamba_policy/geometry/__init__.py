"""Camera geometry shared by the simulators and real cameras: intrinsics and poses (`camera`), depth image ->
point cloud (`cloud`), crop box, voxel grid and farthest point sampling (`points`), a depth sensor's noise
(`noise`) and their errors (`errors`).

It sits below both `mamba_policy.sim` and `mamba_policy.real` and needs only numpy (fpsample when a cloud
is sampled, yaml for camera files): a robot computer makes clouds with it without torch or MuJoCo.
"""

from .camera import MUJOCO_TO_CV, CameraConfig, Intrinsics, mujoco_camera_pose, pose_matrix
from .cloud import Cloud, depth_in_metres, depth_to_cloud, pixel_rays_cv, unproject, unproject_sensor
from .errors import EmptyCropError, IntrinsicsMismatchError, RealDataError, TooFewPointsError, WrongEncodingError
from .noise import DepthNoise
from .points import CropBox, FpsMethod, PointCloudPaddingWarning, farthest_point_sample, image_support, voxel_downsample

__all__ = [
    "MUJOCO_TO_CV", "CameraConfig", "Cloud", "CropBox", "DepthNoise", "EmptyCropError", "FpsMethod", "Intrinsics",
    "IntrinsicsMismatchError", "PointCloudPaddingWarning", "RealDataError", "TooFewPointsError",
    "WrongEncodingError", "depth_in_metres", "depth_to_cloud", "farthest_point_sample", "image_support",
    "mujoco_camera_pose", "pixel_rays_cv", "pose_matrix", "unproject", "unproject_sensor", "voxel_downsample",
]
