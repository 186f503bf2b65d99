"""Windows per second from the training data loader (the issue asks for >= 5,000 at batch 128).

Uses a synthetic in-memory buffer the size of a 50-demo MetaWorld task (200-step episodes, 512-point
clouds) unless a demo file is given.

    python benchmarks/data_loader.py [--path data/assembly.zarr] [--batch 128] [--workers 0]
    python benchmarks/data_loader.py --smoke     # 2 synthetic episodes of 32 points: checks the script runs
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    from torch.utils.data import DataLoader

    from mamba_policy.data import PointCloudDataset, ReplayBuffer, WindowSpec

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--path", help="demo file; default: synthetic 50 x 200 steps x 512 points")
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--workers", type=int, default=0, help="DataLoader num_workers")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--smoke", action="store_true", help="a tiny synthetic buffer, batch 16, one epoch")
    args = parser.parse_args()
    episodes, points = (2, 32) if args.smoke else (50, 512)
    if args.smoke:
        args.batch, args.epochs = 16, 1

    if args.path:
        buf = ReplayBuffer.load(args.path, keys=["point_cloud", "state", "action"])
    else:
        rng = np.random.default_rng(0)
        n = episodes * 200
        buf = ReplayBuffer({
            "point_cloud": rng.normal(size=(n, points, 3)).astype(np.float32),
            "state": rng.normal(size=(n, 9)).astype(np.float32),
            "action": rng.normal(size=(n, 4)).astype(np.float32),
        }, np.arange(200, n + 1, 200))
    for window in (WindowSpec(4, 2, 3), WindowSpec(16, 2, 8)):
        ds = PointCloudDataset(buf, window)
        loader = DataLoader(ds, batch_size=args.batch, shuffle=True, num_workers=args.workers)
        next(iter(loader))
        t0 = time.perf_counter()
        windows = sum(len(b["action"]) for _ in range(args.epochs) for b in loader)
        dt = time.perf_counter() - t0
        print(f"T={window.horizon:2d} To={window.n_obs_steps} Ta={window.n_action_steps}: {len(ds)} windows, "
              f"batch {args.batch}, workers {args.workers}: {windows / dt:,.0f} windows/s")


if __name__ == "__main__":
    main()
