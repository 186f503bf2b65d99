"""`mamba-policy-edge`: an exported policy on a robot computer, without torch.

``mamba-policy-edge serve DIR`` answers the same protocol as ``mamba-policy serve`` (the same
:class:`~mamba_policy.deploy.server.PolicyService` and websocket server, with :class:`EdgePolicy` as its model);
``mamba-policy-edge info DIR`` prints what the manifest recorded at export.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from ..user_files import check_int, run_command


def make_service(directory: str, threads: int = 1, **kw):
    """A PolicyService whose model is the exported policy in ``directory`` (its crop and camera from the
    manifest, so the hello announces what ``mamba-policy serve`` announces for the checkpoint)."""
    from ..deploy.server import PolicyService
    from .policy import EdgePolicy

    edge = EdgePolicy(directory, threads=threads)
    crop = edge.manifest["preprocessing"].get("crop")
    kw.setdefault("control_hz", edge.manifest.get("control_hz"))
    return PolicyService(edge, checkpoint=directory, crop=crop, **kw)


def _serve(args: argparse.Namespace) -> int:
    import asyncio
    import logging

    from ..deploy.listen import bind, tls_context
    from ..deploy.server import PolicyServer

    check_int("--port", args.port, 0, 65535)
    check_int("--threads", args.threads, 1, 1024)
    ssl_context = tls_context(args.tls_cert, args.tls_key)
    sock = bind(args.host, args.port)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    token = args.token or os.environ.get("MAMBA_POLICY_TOKEN") or None
    service = make_service(args.directory, args.threads, token=token, rate_limit=args.rate_limit,
                           burst=args.burst, range_margin=args.range_margin)
    server = PolicyServer(service, args.host, args.port, max_connections=args.max_connections,
                          ssl_context=ssl_context, allow_origins=args.allow_origin, sock=sock)

    def ready(port: int) -> None:
        print(f"serving {args.directory} on {server.url} after a {service.info['warmup_ms']:.0f} ms warm-up",
              flush=True)

    try:
        asyncio.run(server.serve(ready))
    except KeyboardInterrupt:
        pass
    finally:
        service.close()
    return 0


def _info(args: argparse.Namespace) -> int:
    from .policy import read_manifest

    m = read_manifest(args.directory)
    print(json.dumps({k: m.get(k) for k in ("policy", "family", "task", "backend", "precision", "steps",
                                            "measured")}, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mamba-policy-edge",
                                     description="Run a policy exported by `mamba-policy export`, without torch.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    p = sub.add_parser("serve", help="serve the exported policy to robots over websockets (as mamba-policy serve)")
    p.add_argument("directory", help="the folder `mamba-policy export` wrote")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8765, help="TCP port (default 8765; 0 picks a free one)")
    p.add_argument("--threads", type=int, default=1, help="inference threads (default 1)")
    p.add_argument("--token", help="shared secret every client must send in its hello")
    p.add_argument("--max-connections", type=int, default=64, metavar="N")
    p.add_argument("--rate-limit", type=float, default=500.0, metavar="PER_S")
    p.add_argument("--burst", type=int, default=500)
    p.add_argument("--range-margin", type=float, default=1.0, metavar="RANGES")
    p.add_argument("--tls-cert", metavar="PEM")
    p.add_argument("--tls-key", metavar="PEM")
    p.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN")
    p.set_defaults(func=_serve)
    q = sub.add_parser("info", help="what the manifest recorded at export (action error, latency)")
    q.add_argument("directory")
    q.set_defaults(func=_info)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_command(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
