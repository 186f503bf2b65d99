"""Real demonstrations: camera geometry, the shared depth -> cloud function, camera sources, the recorder
and importers (ROS 2 bags, LeRobot datasets, frame folders, DP3 zarr). Importing this package loads only
numpy; rosbags, pyarrow, PyAV and pyrealsense2 are imported by the parts that need them."""

from .camera import CameraConfig, Intrinsics, mujoco_camera_pose, pose_matrix
from .cloud import Cloud, CropBox, depth_to_cloud, farthest_point_sample, voxel_downsample
from .errors import (
    EmptyCropError, IntrinsicsMismatchError, MissingTopicError, RealDataError, TooFewPointsError,
    TruncatedRecordingError, UnalignedTimestampsError, WrongEncodingError,
)

__all__ = [
    "CameraConfig", "Cloud", "CropBox", "EmptyCropError", "Intrinsics", "IntrinsicsMismatchError",
    "MissingTopicError", "RealDataError", "TooFewPointsError", "TruncatedRecordingError",
    "UnalignedTimestampsError", "WrongEncodingError", "depth_to_cloud", "farthest_point_sample",
    "mujoco_camera_pose", "pose_matrix", "voxel_downsample",
]
