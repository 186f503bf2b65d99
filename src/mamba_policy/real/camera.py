"""What a camera is: its intrinsics, where it sits (``T_base_cam``) and how its frames become clouds.

The definitions live in :mod:`mamba_policy.geometry.camera`, below both the simulators and the real-data
code; these are the names the real-data modules import.
"""

from __future__ import annotations

from ..geometry.camera import MUJOCO_TO_CV, CameraConfig, Intrinsics, mujoco_camera_pose, pose_matrix

__all__ = ["MUJOCO_TO_CV", "CameraConfig", "Intrinsics", "mujoco_camera_pose", "pose_matrix"]
