"""`mamba-policy serve`: put a checkpoint behind a websocket for robots (docs/robot.md)."""

from __future__ import annotations

import argparse
import os


def _run(args: argparse.Namespace) -> int:
    import asyncio
    import json
    import logging
    from pathlib import Path

    import torch

    from ..policy import DiffusionPolicy
    from .server import PolicyServer, PolicyService

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    policy = DiffusionPolicy.from_pretrained(args.checkpoint).set_sampling(args.steps, args.spacing)
    meta = json.loads((Path(args.checkpoint) / "config.json").read_text())
    control_hz = args.control_hz if args.control_hz is not None else meta.get("control_hz")
    token = args.token or os.environ.get("MAMBA_POLICY_TOKEN") or None
    service = PolicyService(policy, backend=args.inference, precision=args.precision, threads=args.threads,
                            checkpoint=args.checkpoint, token=token, control_hz=control_hz)
    server = PolicyServer(service, args.host, args.port)

    def ready(port: int) -> None:
        print(f"serving {args.checkpoint} on ws://{args.host}:{port} (health: http://{args.host}:{port}/healthz)",
              flush=True)

    try:
        asyncio.run(server.serve(ready))
    except KeyboardInterrupt:
        pass
    finally:
        service.close()
    return 0


def add_cli(sub) -> None:
    p = sub.add_parser(
        "serve", help="serve a policy to robots over websockets",
        description="Load a checkpoint and answer inference requests from robot runners (msgpack over "
        "websockets; one model, many sessions). Binds to loopback unless --host says otherwise; give a "
        "--token (or MAMBA_POLICY_TOKEN) when anything beyond this machine can reach the port.",
    )
    p.add_argument("checkpoint", help="checkpoint directory, e.g. runs/<run>/checkpoints/last")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8765, help="TCP port (default 8765; 0 picks a free one)")
    p.add_argument("--inference", choices=("torch", "onnx", "openvino"), default="torch",
                   help="sampler (as in `eval --inference`)")
    p.add_argument("--precision", choices=("fp32", "int8"), default="fp32", help="int8 needs --inference openvino")
    p.add_argument("--threads", type=int, help="CPU threads for inference (default: the library's)")
    p.add_argument("--steps", type=int, metavar="K", help="denoising steps per chunk (default: the checkpoint's)")
    p.add_argument("--spacing", choices=("leading", "trailing"),
                   help="DDIM timestep spacing (default: the checkpoint's; trailing runs 1 step at t = 99)")
    p.add_argument("--token", help="shared secret every client must send in its hello")
    p.add_argument("--control-hz", type=float,
                   help="control rate announced to robots (default: the checkpoint's control_hz, if any)")
    p.set_defaults(func=_run)
