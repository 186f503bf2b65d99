"""`mamba-policy serve`: put a checkpoint behind a websocket for robots (docs/robot.md)."""

from __future__ import annotations

import argparse
import os
import sys

from ..user_files import check_int
from .listen import bind, tls_context


MAX_THREADS = 1024  # --threads range: 1..MAX_THREADS


def _run(args: argparse.Namespace) -> int:

    check_int("--port", args.port, 0, 65535)
    if args.threads is not None:
        check_int("--threads", args.threads, 1, MAX_THREADS)
    try:
        ssl_context = tls_context(args.tls_cert, args.tls_key)
    except (ValueError, OSError) as err:  # ssl.SSLError is an OSError
        print(f"mamba-policy serve: cannot use the TLS certificate: {err}", file=sys.stderr)
        return 2
    try:
        sock = bind(args.host, args.port)
    except OSError as err:
        print(f"mamba-policy serve: cannot listen on {args.host}:{args.port}: {err.strerror or err}",
              file=sys.stderr)
        return 2

    import asyncio
    import json
    import logging
    from pathlib import Path

    import torch

    from ..policies import load_policy
    from .server import PolicyServer, PolicyService

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    policy = load_policy(args.checkpoint).set_sampling(args.steps, args.spacing)
    meta = json.loads((Path(args.checkpoint) / "config.json").read_text())
    control_hz = args.control_hz if args.control_hz is not None else meta.get("control_hz")
    token = args.token or os.environ.get("MAMBA_POLICY_TOKEN") or None
    # the sampler is built and one chunk run here (the warm-up), before the socket accepts anyone
    service = PolicyService(policy, backend=args.inference, precision=args.precision, threads=args.threads,
                            checkpoint=args.checkpoint, token=token, control_hz=control_hz,
                            rate_limit=args.rate_limit, burst=args.burst, range_margin=args.range_margin)
    if args.precision != "fp32":  # what the reduced precision costs in actions, said before serving any
        from .backend import action_error

        err = action_error(policy, service.sampler)
        print(f"{args.precision} actions against fp32's: max error {err['max']:.4f}, mean {err['mean']:.4f} "
              f"(normalised units; 8 random observations)", flush=True)
    server = PolicyServer(service, args.host, args.port, max_connections=args.max_connections,
                          ssl_context=ssl_context, allow_origins=args.allow_origin, sock=sock)

    def ready(port: int) -> None:
        scheme = "https" if ssl_context else "http"
        print(f"serving {args.checkpoint} on {server.url} after a {service.info['warmup_ms']:.0f} ms warm-up "
              f"(health: {scheme}://{args.host}:{port}/healthz)", flush=True)

    try:
        asyncio.run(server.serve(ready))
    except KeyboardInterrupt:
        pass
    except OSError as err:  # the port was taken between the bind and listening
        print(f"mamba-policy serve: cannot listen on {args.host}:{args.port}: {err.strerror or err}",
              file=sys.stderr)
        return 2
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
    p.add_argument("--port", type=int, default=8765, help="TCP port, 0..65535 (default 8765; 0 picks a free one)")
    p.add_argument("--inference", choices=("torch", "onnx", "openvino"), default="torch",
                   help="sampler (as in `eval --inference`)")
    p.add_argument("--precision", choices=("fp32", "bf16", "int8"), default="fp32",
                   help="bf16 needs --inference torch or openvino, int8 --inference openvino; either prints its "
                        "largest action difference from fp32 before serving")
    p.add_argument("--threads", type=int, help=f"CPU threads for inference, 1..{MAX_THREADS} (default: the library's)")
    p.add_argument("--steps", type=int, metavar="K", help="denoising steps per chunk (default: the checkpoint's)")
    p.add_argument("--spacing", choices=("leading", "trailing"),
                   help="DDIM timestep spacing (default: the checkpoint's; trailing runs 1 step at t = 99)")
    p.add_argument("--token", help="shared secret every client must send in its hello")
    p.add_argument("--control-hz", type=float,
                   help="control rate announced to robots (default: the checkpoint's control_hz, if any)")
    p.add_argument("--max-connections", type=int, default=64, metavar="N",
                   help="open connections at most; one more is refused with too_many_connections (default 64)")
    p.add_argument("--rate-limit", type=float, default=500.0, metavar="PER_S",
                   help="messages a second per connection; more are answered rate_limited (default 500)")
    p.add_argument("--burst", type=int, default=500, help="messages a connection may save up (default 500)")
    p.add_argument("--range-margin", type=float, default=1.0, metavar="RANGES",
                   help="refuse observations more than this many training ranges outside the training range "
                        "(out_of_range; default 1)")
    p.add_argument("--tls-cert", metavar="PEM", help="serve wss:// with this certificate (chain) ...")
    p.add_argument("--tls-key", metavar="PEM", help="... and its private key")
    p.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help="a browser Origin to accept (repeatable); by default any request with an Origin header "
                        "is refused, clients without one (robots) are accepted")
    p.set_defaults(func=_run)
