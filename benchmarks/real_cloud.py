"""A full 848x480 depth frame -> 1024 points with the shared function (the robot's per-frame cost).

The frame is a synthetic tabletop seen by a D455-like camera 0.9 m from the table at 50 degrees: a table
plane, a box and a cylinder (ray-cast exactly), with the sensor noise model and 1 mm quantisation. The
crop keeps the table top and what stands on it; a 5 mm voxel grid (as iDP3) runs before bucket FPS.

    python benchmarks/real_cloud.py [--repeats 200] [--voxel 0.005] [--points 1024] [--min-neighbours 3]
    python benchmarks/real_cloud.py --smoke    # 3 timed frames: checks the script runs
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from mamba_policy.real import CameraConfig, CropBox, Intrinsics, depth_to_cloud, pose_matrix
from mamba_policy.real.cloud import pixel_rays_cv
from mamba_policy.real.sources import DepthNoise


def scene(intr: Intrinsics, T: np.ndarray) -> np.ndarray:
    """Depth (metres along the optical axis) of a table at z=0 with a box and a cylinder on it."""
    rays_cam = pixel_rays_cv(intr)
    R, o = T[:3, :3], T[:3, 3]
    dirs = rays_cam @ R.T  # base-frame direction per unit camera depth
    best = np.full(len(dirs), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / dirs[:, 2]  # the table plane
        hit = o + t[:, None] * dirs
        on_table = (t > 0) & (np.abs(hit[:, 0]) < 0.6) & (np.abs(hit[:, 1] - 0.5) < 0.4)
        best = np.where(on_table, t, best)
        lo, hi = np.array([-0.15, 0.35, 0.0]), np.array([0.05, 0.55, 0.12])  # the box (slab test)
        t1, t2 = (lo - o) / dirs, (hi - o) / dirs
        tn, tf = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
        best = np.where((tn < tf) & (tn > 0) & (tn < best), tn, best)
        c, r = np.array([0.25, 0.6]), 0.05  # the cylinder, 0.2 m tall
        a = (dirs[:, :2] ** 2).sum(1)
        b = 2 * (dirs[:, :2] * (o[:2] - c)).sum(1)
        disc = b * b - 4 * a * (((o[:2] - c) ** 2).sum() - r * r)
        tc = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        zc = o[2] + tc * dirs[:, 2]
        best = np.where((disc > 0) & (tc > 0) & (zc > 0) & (zc < 0.2) & (tc < best), tc, best)
    return np.where(np.isfinite(best), best, 0.0).reshape(intr.height, intr.width)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--voxel", type=float, default=0.005)
    p.add_argument("--points", type=int, default=1024)
    p.add_argument("--min-neighbours", type=int, default=0, help="the speckle filter (0: off)")
    p.add_argument("--smoke", action="store_true", help="3 timed frames")
    args = p.parse_args()
    if args.smoke:
        args.repeats = 3
    intr = Intrinsics(848, 480, 426.0, 426.0, 423.5, 239.5, 0.001)  # D455 depth at 848x480
    tilt = np.deg2rad(50.0)  # optical axis 50 degrees below horizontal, looking along +y
    R = np.array([[1, 0, 0], [0, -np.sin(tilt), np.cos(tilt)], [0, -np.cos(tilt), -np.sin(tilt)]])
    T = pose_matrix(R, [0.0, 0.5 - 0.9 * np.cos(tilt), 0.9 * np.sin(tilt)])
    cam = CameraConfig(intr, T_base_cam=T, near=0.2, far=3.0, crop=CropBox((-0.6, 0.1, 0.005), (0.6, 0.9, 0.5)),
                       voxel=args.voxel or None, num_points=args.points, too_few="error",
                       min_neighbours=args.min_neighbours)
    depth = DepthNoise().apply(scene(intr, T), np.random.default_rng(0))
    times, cpu = [], []
    for i in range(args.repeats + 5):
        t0, c0 = time.perf_counter(), time.process_time()
        cloud = depth_to_cloud(depth, cam)
        if i >= 5:
            times.append((time.perf_counter() - t0) * 1e3)
            cpu.append((time.process_time() - c0) * 1e3)
    print(f"848x480 frame: {cloud.num_valid} valid pixels, {cloud.num_cropped} in the crop, "
          f"{cloud.num_sampled_from} after the {args.voxel * 1e3:.0f} mm voxel grid -> {args.points} points")
    print(f"depth_to_cloud: p50 {np.percentile(times, 50):.2f} ms, p95 {np.percentile(times, 95):.2f} ms wall "
          f"(CPU time p50 {np.percentile(cpu, 50):.2f} ms) over {args.repeats} frames; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
