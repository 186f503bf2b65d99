"""A wrist camera: the 848x480 tabletop frame of ``real_cloud.py`` -> 1024 points with a new ``T_base_cam``
every frame (the camera sways a few centimetres and degrees along a smooth path), against the same frames
with a fixed pose. Both run the shared ``depth_to_cloud``.

    python benchmarks/moving_camera.py [--repeats 200] [--voxel 0.005] [--points 1024]
    python benchmarks/moving_camera.py --smoke    # 3 poses, 3 frames: checks the script runs
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from mamba_policy.real import CameraConfig, CropBox, Intrinsics, depth_to_cloud, pose_matrix
from mamba_policy.real.sources import DepthNoise

from real_cloud import scene


def rotation_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--voxel", type=float, default=0.005)
    p.add_argument("--points", type=int, default=1024)
    p.add_argument("--poses", type=int, default=20, help="poses along the sway, taken in turn")
    p.add_argument("--smoke", action="store_true", help="3 poses, 3 timed frames")
    args = p.parse_args()
    if args.smoke:
        args.repeats, args.poses = 3, 3
    intr = Intrinsics(848, 480, 426.0, 426.0, 423.5, 239.5, 0.001)
    tilt = np.deg2rad(50.0)
    R = np.array([[1, 0, 0], [0, -np.sin(tilt), np.cos(tilt)], [0, -np.cos(tilt), -np.sin(tilt)]])
    T0 = pose_matrix(R, [0.0, 0.5 - 0.9 * np.cos(tilt), 0.9 * np.sin(tilt)])
    cam = CameraConfig(intr, T_base_cam=T0, near=0.2, far=3.0, crop=CropBox((-0.6, 0.1, 0.005), (0.6, 0.9, 0.5)),
                       voxel=args.voxel or None, num_points=args.points, too_few="error")
    n = args.repeats + 5
    # a wrist camera: 20 poses along a smooth sway (up to 3 cm and 2 degrees), each with the frame it sees,
    # taken in turn, so every frame brings another pose than the one before
    poses = [pose_matrix(rotation_x(np.deg2rad(2.0) * np.sin(0.3 * i)) @ R,
                         T0[:3, 3] + 0.03 * np.array([np.sin(0.2 * i), np.cos(0.15 * i) - 1.0, 0.0])) for i in range(args.poses)]
    rng = np.random.default_rng(0)
    frames = [DepthNoise().apply(scene(intr, T), rng) for T in poses]
    fixed = DepthNoise().apply(scene(intr, T0), rng)
    for label, pose in (("fixed pose", lambda i: (T0, fixed)),
                        ("new pose every frame", lambda i: (poses[i % len(poses)], frames[i % len(poses)]))):
        times, cpu = [], []
        for i in range(n):
            T, depth = pose(i)
            t0, c0 = time.perf_counter(), time.process_time()
            cloud = depth_to_cloud(depth, cam, T_base_cam=T)
            if i >= 5:
                times.append((time.perf_counter() - t0) * 1e3)
                cpu.append((time.process_time() - c0) * 1e3)
        print(f"{label}: p50 {np.percentile(times, 50):.2f} ms, p95 {np.percentile(times, 95):.2f} ms wall "
              f"(CPU time p50 {np.percentile(cpu, 50):.2f} ms) over {args.repeats} frames; "
              f"{cloud.num_cropped} pixels in the crop of the last frame")
    print(f"848x480 -> {args.points} points, {args.voxel * 1e3:.0f} mm voxel grid; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
