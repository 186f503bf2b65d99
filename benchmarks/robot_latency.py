"""What the policy server adds to a request: loopback round trip minus the sampler's own time.

    python benchmarks/robot_latency.py CKPT                      # 200 requests, one session
    python benchmarks/robot_latency.py --tiny                    # a random tiny policy (no checkpoint)
    python benchmarks/robot_latency.py --smoke                   # --tiny, 5 requests: checks the script runs
    python benchmarks/robot_latency.py CKPT --sessions 4 --seconds 60   # sustained load, memory

Each request carries a 2-step observation of 512 points (the quickstart's To and point count). The
round trip is timed on the client from sending to the reply's arrival; the sampler's time (``infer_ms``)
is measured by the server around the sampler call alone. Prints p50/p95 of both and of their difference,
and with several sessions the errors and this process's resident memory after warm-up and at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time

import numpy as np


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _policy(args):
    from mamba_policy.policies import load_policy

    if not args.tiny:
        return load_policy(args.checkpoint)
    from smoke import tiny_policy

    return tiny_policy("metaworld/assembly", 512, extra=["horizon=16", "n_action_steps=8"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", nargs="?")
    p.add_argument("--tiny", action="store_true")
    p.add_argument("--requests", type=int, default=200)
    p.add_argument("--sessions", type=int, default=1)
    p.add_argument("--seconds", type=float, default=0.0, help="with --sessions: run this long instead")
    p.add_argument("--inference", default="torch")
    p.add_argument("--smoke", action="store_true", help="--tiny with 5 requests")
    args = p.parse_args()
    if args.smoke:
        args.tiny, args.requests = True, min(args.requests, 5)
    if not (args.tiny or args.checkpoint):
        p.error("give a checkpoint or --tiny")
    import torch

    from mamba_policy.deploy.client import PolicyClient
    from mamba_policy.deploy.server import PolicyServer, PolicyService

    torch.set_num_threads(1)
    policy = _policy(args)
    service = PolicyService(policy, backend=args.inference, checkpoint=None if args.tiny else args.checkpoint)
    server = PolicyServer(service)
    url = server.start_in_thread()
    c = policy.config
    rng = np.random.default_rng(0)

    def inside(key: str, shape: tuple[int, ...]) -> np.ndarray:
        """Values inside the training range (the server answers out_of_range otherwise)."""
        stats = policy.normalizer.stats(key)
        low, high = stats["min"].numpy(), stats["max"].numpy()
        return (low + rng.uniform(size=shape) * (high - low)).astype(np.float32)

    obs = {"point_cloud": inside("point_cloud", (c.n_obs_steps, c.num_points, 3)),
           "agent_pos": inside("agent_pos", (c.n_obs_steps, c.state_dim))}
    rows: list[tuple[float, float]] = []
    errors: list[str] = []
    rss: list[float] = []

    def session(i: int) -> None:
        client = PolicyClient(url)
        client.connect()
        for _ in range(5):  # warm-up, not measured
            client.infer_blocking(obs, 0, timeout=60)
        if i == 0:
            rss.append(_rss_mb())
        end = time.monotonic() + args.seconds
        n = 0
        try:
            while (args.seconds and time.monotonic() < end) or (not args.seconds and n < args.requests):
                r = client.infer_blocking(obs, n, timeout=60)
                rows.append((r["rtt_s"] * 1e3, r["timings"]["infer_ms"], r["timings"]["server_ms"]))
                n += 1
        except Exception as err:  # reported below
            errors.append(repr(err))
        finally:
            client.close()

    threads = [threading.Thread(target=session, args=(i,)) for i in range(args.sessions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    rss.append(_rss_mb())
    server.stop()
    service.close()
    if not rows:
        raise SystemExit(f"no request succeeded: {errors[:3]}")
    rtt, infer, server_ms = np.array(rows).T
    pct = lambda a: {"p50": round(float(np.percentile(a, 50)), 3), "p95": round(float(np.percentile(a, 95)), 3)}  # noqa: E731
    print(json.dumps({"cpu_threads": torch.get_num_threads(), "sessions": args.sessions, "requests": len(rows), "errors": errors,
                      "obs": {k: list(v.shape) for k, v in obs.items()}, "round_trip_ms": pct(rtt),
                      "sampler_ms": pct(infer), "overhead_ms": pct(rtt - infer),
                      "of_which_in_server_ms": pct(server_ms - infer), "of_which_transport_ms": pct(rtt - server_ms),
                      "rss_mb_after_warmup": round(rss[0], 1), "rss_mb_end": round(rss[-1], 1)}, indent=1))


if __name__ == "__main__":
    main()
