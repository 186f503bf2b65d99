"""What depth noise does to a MetaWorld cloud, with and without the speckle filter.

For seeded drawer-open frames it compares the noisy camera's 512-point cloud with the clean camera's
cloud of the same frame. It prints how many cropped pixels the noise adds and removes, and, per speckle
filter setting (``min_neighbours``), how many sampled points lie more than 3 cm from any clean point and
the farthest one.

    MUJOCO_GL=egl python benchmarks/speckle.py [--seeds 6] [--steps 3] [--k 0 3 4]
    MUJOCO_GL=egl python benchmarks/speckle.py --smoke    # one episode, one frame, k 0 and 3
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial import cKDTree

from mamba_policy.real.cloud import depth_to_cloud, image_support
from mamba_policy.real.sources import DepthNoise, SimulatedCamera
from mamba_policy.sim.metaworld import MetaWorldEnv

TASK = "metaworld/drawer-open"
NOISE = DepthNoise(sigma_1m=0.002, edge_jump=0.02, edge_hole_prob=0.5, dropout=0.005, unit=0.001)  # noisy_camera.py's


def added_removed(env: MetaWorldEnv, seed: int, added: list, removed: list, thinned: dict) -> None:
    """Cropped pixels of the current frame that the noise adds and removes (no speckle filter), and the
    clean frame's cropped pixels each filter setting would drop."""
    noisy_cam = SimulatedCamera(env, NOISE, seed=seed)
    noisy = depth_to_cloud(noisy_cam.read().depth, noisy_cam.config, warn=False)
    cam = env.camera
    plain = depth_to_cloud(cam.render_depth(env.data), cam.camera_config(env.data), warn=False)
    added.append(len(np.setdiff1d(noisy.pixels, plain.pixels)))
    removed.append(len(np.setdiff1d(plain.pixels, noisy.pixels)))
    support = image_support(plain.pixels, cam.config.intrinsics.width)
    for k in thinned:
        thinned[k].append((int((support < k).sum()), len(plain.pixels)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=6, help="episodes (reset seeds 0..N-1)")
    p.add_argument("--steps", type=int, default=3, help="frames per episode (zero actions between them)")
    p.add_argument("--k", type=int, nargs="+", default=[0, 3, 4], help="min_neighbours settings to compare")
    p.add_argument("--smoke", action="store_true", help="one episode, one frame, min_neighbours 0 and 3")
    args = p.parse_args()
    if args.smoke:
        args.seeds, args.steps, args.k = 1, 1, [0, 3]
    clean = MetaWorldEnv(TASK, 512)
    noisy = {k: MetaWorldEnv(TASK, 512, camera_noise=NOISE, min_neighbours=k) for k in args.k}
    try:
        far = {k: [] for k in args.k}
        farthest = {k: 0.0 for k in args.k}
        added, removed, thinned = [], [], {k: [] for k in args.k if k}
        for seed in range(args.seeds):
            obs = {k: env.reset(seed=seed)[0] for k, env in noisy.items()}
            ref = clean.reset(seed=seed)[0]
            added_removed(clean, seed, added, removed, thinned)
            for _ in range(args.steps):
                tree = cKDTree(ref["point_cloud"])
                for k in args.k:
                    d, _ = tree.query(obs[k]["point_cloud"])
                    far[k].append(int((d > 0.03).sum()))
                    farthest[k] = max(farthest[k], float(d.max()))
                zero = np.zeros(clean.action_space.shape, np.float32)
                obs = {k: env.step(zero)[0] for k, env in noisy.items()}
                ref = clean.step(zero)[0]
        print(f"cropped pixels per frame: the noise adds {np.mean(added):.0f} and removes {np.mean(removed):.0f} "
              f"(first frame of each of {args.seeds} episodes)")
        for k, counts in thinned.items():
            lost, total = np.sum(counts, axis=0)
            print(f"min_neighbours {k} on the clean camera: drops {lost} of {total} cropped pixels on those frames")
        for k in args.k:
            print(f"min_neighbours {k}: points > 3 cm from the clean cloud per frame: mean {np.mean(far[k]):.1f}, "
                  f"max {max(far[k])}; farthest {farthest[k] * 100:.0f} cm ({len(far[k])} frames)")
    finally:
        clean.close()
        for env in noisy.values():
            env.close()


if __name__ == "__main__":
    main()
