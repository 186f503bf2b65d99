"""The listening socket and TLS context of a policy server, torch-free (``mamba-policy-edge serve`` uses them)."""

from __future__ import annotations

import socket
import ssl


def bind(host: str, port: int) -> socket.socket:
    """The listening address, bound before the model loads so a busy port fails at once and clearly."""
    family, kind, proto, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
    except OSError:
        sock.close()
        raise
    return sock


def tls_context(cert: str | None, key: str | None) -> ssl.SSLContext | None:
    """A TLS 1.2+ server context for wss:// from a certificate (chain) and its key; None without either."""
    if not cert and not key:
        return None
    if not (cert and key):
        raise ValueError("--tls-cert and --tls-key go together")
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    ctx.load_cert_chain(cert, key)
    return ctx
