"""The wire format between a policy server and a robot: msgpack maps in a versioned envelope.

Nothing here can build an object from the network: before msgpack sees a message, :func:`scan` walks its
headers (a bounded number of objects and nesting levels, string map keys only, no extension type at all,
so not even msgpack's own timestamp becomes an object), then msgpack reads it with ``raw=False`` and
``strict_map_key=True``; arrays are plain ``{dtype, shape, data}`` maps whose dtype comes from an
allow-list (no ``object``, so no pickle).
Every message is validated completely (envelope, sizes, byte lengths, finite values, shapes against the
server's observation spec) before any of it reaches a model. Imports numpy and msgpack only, so the
robot computer needs no torch.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

PROTO = "mamba-policy"
VERSION = "1.0"  # major.minor: a different major is refused, a newer minor is accepted
MESSAGE_TYPES = ("hello", "infer", "result", "reset", "error", "health")
# Little-endian on the wire whatever the machine; no object, string or void dtypes.
DTYPES = {"float32": "<f4", "float64": "<f8", "int32": "<i4", "int64": "<i8", "uint8": "u1", "bool": "?"}
MAX_MESSAGE_BYTES = 8 * 2**20
MAX_ARRAY_DIMS = 6
# Decode work is bounded by what scan() allows: a real request holds a few dozen objects.
MAX_OBJECTS = 4096
MAX_DEPTH = 16

# Every error a server sends names one of these.
ERROR_CODES = (
    "malformed",         # not a msgpack map (a pickle, truncated bytes, an ext type, non-string keys)
    "bad_envelope",      # proto / version / type / session_id / request_id missing or of the wrong type
    "version_mismatch",  # a different major version
    "unknown_type",      # a message type this side does not know or does not accept
    "too_large",         # the message or an array is over the size cap
    "bad_array",         # an array map that is not {dtype, shape, data} with a valid shape
    "bad_dtype",         # a dtype outside the allow-list or not the spec's
    "bad_length",        # data bytes do not match dtype × shape
    "not_finite",        # NaN or inf in a float array
    "bad_shape",         # shape does not match the observation spec
    "bad_request",       # a field missing or of the wrong type
    "hello_required",    # a request before the session's hello
    "unauthorized",      # wrong or missing token
    "bad_resume",        # a hello naming a session that is unknown here or with a wrong resume token
    "too_complex",       # more objects or deeper nesting than any request needs
    "out_of_range",      # an observation far outside the range the policy was trained on
    "rate_limited",      # more messages a second than the connection is allowed
    "too_many_connections",  # the server's connection cap is reached; the connection is closed
    "superseded",        # a newer request of the same session replaced this one before it ran
    "internal",          # the model failed; the server logs the traceback, the reply has one line
)


class ProtocolError(Exception):
    """A message that must be refused; ``code`` is one of ERROR_CODES and the text is one line."""

    def __init__(self, code: str, message: str) -> None:
        assert code in ERROR_CODES, code
        super().__init__(message)
        self.code = code
        self.message = " ".join(str(message).split())[:300]


def major(version: str) -> int:
    try:
        return int(str(version).split(".", 1)[0])
    except ValueError:
        raise ProtocolError("bad_envelope", f"version must look like '1.0', got {version!r}") from None


# --------------------------------------------------------------------------------------------- arrays


def encode_array(value: Any, dtype: str | None = None) -> dict:
    a = np.asarray(value)
    name = dtype or a.dtype.name
    if name not in DTYPES:
        raise ValueError(f"dtype {a.dtype} cannot be sent; allowed: {sorted(DTYPES)}")
    a = np.ascontiguousarray(a, dtype=np.dtype(DTYPES[name]))
    return {"dtype": name, "shape": list(a.shape), "data": a.tobytes()}


def decode_array(obj: Any, name: str, max_bytes: int = MAX_MESSAGE_BYTES) -> np.ndarray:
    """An array map back into a (read-only) ndarray after checking dtype, shape, byte length, finiteness."""
    if not isinstance(obj, Mapping) or set(obj) != {"dtype", "shape", "data"}:
        raise ProtocolError("bad_array", f"{name} must be a map with exactly dtype, shape and data")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dtype, str) or dtype not in DTYPES:
        raise ProtocolError("bad_dtype", f"{name}: dtype {str(dtype)[:40]!r} is not allowed; allowed: {sorted(DTYPES)}")
    if (not isinstance(shape, list) or len(shape) > MAX_ARRAY_DIMS
            or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s for s in shape)):
        raise ProtocolError("bad_array", f"{name}: shape must be a list of at most {MAX_ARRAY_DIMS} sizes ≥ 0")
    if not isinstance(data, bytes):
        raise ProtocolError("bad_array", f"{name}: data must be bytes (msgpack bin)")
    np_dtype = np.dtype(DTYPES[dtype])
    # zero-sized dimensions count as 1 here, so (0, 2**70) is refused before numpy sees it
    if any(s > max_bytes for s in shape) or math.prod(max(s, 1) for s in shape) * np_dtype.itemsize > max_bytes:
        raise ProtocolError("too_large", f"{name}: shape {str(shape)[:80]} of {dtype} is over the cap of "
                                         f"{max_bytes} bytes")
    expected = math.prod(shape) * np_dtype.itemsize
    if len(data) != expected:
        raise ProtocolError("bad_length", f"{name}: {len(data)} data bytes, dtype {dtype} × shape {shape} "
                                          f"needs {expected}")
    a = np.frombuffer(data, dtype=np_dtype).reshape(shape)
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ProtocolError("not_finite", f"{name} contains NaN or inf")
    return a


# --------------------------------------------------------------------------------------------- messages


def _refuse_ext(code: int, data: bytes) -> Any:
    raise ProtocolError("malformed", f"msgpack extension type {code} is not accepted")


# msgpack header byte → (kind, length of the size field or of the fixed payload); fix* formats are below
_HEADERS = {
    0xC0: ("atom", 0), 0xC2: ("atom", 0), 0xC3: ("atom", 0),
    0xC4: ("bytes", 1), 0xC5: ("bytes", 2), 0xC6: ("bytes", 4),
    0xC7: ("ext", 0), 0xC8: ("ext", 0), 0xC9: ("ext", 0),
    0xCA: ("atom", 4), 0xCB: ("atom", 8),
    0xCC: ("atom", 1), 0xCD: ("atom", 2), 0xCE: ("atom", 4), 0xCF: ("atom", 8),
    0xD0: ("atom", 1), 0xD1: ("atom", 2), 0xD2: ("atom", 4), 0xD3: ("atom", 8),
    0xD4: ("ext", 0), 0xD5: ("ext", 0), 0xD6: ("ext", 0), 0xD7: ("ext", 0), 0xD8: ("ext", 0),
    0xD9: ("str", 1), 0xDA: ("str", 2), 0xDB: ("str", 4),
    0xDC: ("array", 2), 0xDD: ("array", 4), 0xDE: ("map", 2), 0xDF: ("map", 4),
}


def scan(data: bytes, max_objects: int = MAX_OBJECTS, max_depth: int = MAX_DEPTH) -> None:
    """Walk a msgpack message's headers without building anything and refuse it unless it is one
    object of at most ``max_objects`` objects nested at most ``max_depth`` deep, with string map keys
    and no extension type; the work is bounded by ``max_objects``, whatever the message's size."""
    n, pos, objects = len(data), 0, 0
    # per open container: items left, and whether the next item is a map key (maps alternate key, value)
    stack: list[list] = []
    while True:
        if pos >= n:
            raise ProtocolError("malformed", "not a msgpack message (truncated)")
        objects += 1
        if objects > max_objects:
            raise ProtocolError("too_complex", f"more than {max_objects} msgpack objects in one message")
        b = data[pos]
        is_key = bool(stack) and stack[-1][1] and stack[-1][0] % 2 == 0
        if b <= 0x7F or b >= 0xE0:
            kind, size, pos = "atom", 0, pos + 1
        elif b <= 0x8F:
            kind, size, pos = "map", b & 0x0F, pos + 1
        elif b <= 0x9F:
            kind, size, pos = "array", b & 0x0F, pos + 1
        elif b <= 0xBF:
            kind, size, pos = "str", b & 0x1F, pos + 1
        else:
            kind, width = _HEADERS.get(b, ("bad", 0))
            if kind == "bad":
                raise ProtocolError("malformed", f"not a msgpack message (byte 0x{b:02x} at {pos})")
            if kind == "ext":
                at = pos + {0xC7: 2, 0xC8: 3, 0xC9: 5}.get(b, 1)  # the type byte follows the size field
                code = data[at] - 256 * (data[at] > 127) if at < n else "?"
                raise ProtocolError("malformed", f"msgpack extension types are not accepted (type {code})")
            if kind == "atom":
                size, pos = 0, pos + 1 + width
            else:
                if pos + 1 + width > n:
                    raise ProtocolError("malformed", "not a msgpack message (truncated)")
                size, pos = int.from_bytes(data[pos + 1:pos + 1 + width], "big"), pos + 1 + width
        if is_key and kind != "str":
            raise ProtocolError("malformed", "map keys must be strings")
        if kind in ("str", "bytes"):
            pos += size
        if pos > n:
            raise ProtocolError("malformed", "not a msgpack message (truncated)")
        if stack:
            stack[-1][0] -= 1
        if kind in ("map", "array") and size:
            if len(stack) >= max_depth:
                raise ProtocolError("too_complex", f"nested deeper than {max_depth} levels")
            if size > max_objects:
                raise ProtocolError("too_complex", f"a container of {size} items is over the cap of {max_objects}")
            stack.append([2 * size if kind == "map" else size, kind == "map"])
        while stack and stack[-1][0] == 0:
            stack.pop()
        if not stack:
            break
    if pos != n:
        raise ProtocolError("malformed", f"not a msgpack message ({n - pos} bytes after its end)")


def pack(msg: Mapping[str, Any]) -> bytes:
    return msgpack.packb(msg, use_bin_type=True)


def message(type: str, session_id: str | None, request_id: int | None, **body: Any) -> dict:
    """A message with the envelope filled in (``type`` must be one of MESSAGE_TYPES)."""
    if type not in MESSAGE_TYPES:
        raise ValueError(f"unknown message type {type!r}")
    return {"proto": PROTO, "version": VERSION, "type": type, "session_id": session_id,
            "request_id": request_id, **body}


def error(code: str, text: str, session_id: str | None = None, request_id: int | None = None) -> dict:
    err = ProtocolError(code, text)
    return message("error", session_id, request_id, code=err.code, message=err.message)


def unpack(data: Any, max_bytes: int = MAX_MESSAGE_BYTES, max_objects: int = MAX_OBJECTS,
           max_depth: int = MAX_DEPTH) -> dict:
    """Bytes from the network → a message map with a valid envelope, or ProtocolError."""
    if isinstance(data, str):
        raise ProtocolError("malformed", "text frames are not accepted; send msgpack as a binary frame")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("malformed", "expected bytes")
    if len(data) > max_bytes:
        raise ProtocolError("too_large", f"message of {len(data)} bytes is over the cap of {max_bytes}")
    data = bytes(data)
    scan(data, max_objects, max_depth)
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_refuse_ext, use_list=True,
                              max_array_len=max_objects, max_map_len=max_objects, max_ext_len=0)
    except ProtocolError:
        raise
    except Exception as err:  # msgpack raises several types (ExtraData, FormatError, ValueError, ...)
        raise ProtocolError("malformed", f"not a msgpack message ({type(err).__name__})") from None
    if not isinstance(msg, dict):
        raise ProtocolError("malformed", f"a message must be a msgpack map, got {type(msg).__name__}")
    if msg.get("proto") != PROTO:
        raise ProtocolError("bad_envelope", f"proto must be {PROTO!r}")
    version = msg.get("version")
    if not isinstance(version, str):
        raise ProtocolError("bad_envelope", "version must be a string like '1.0'")
    if major(version) != major(VERSION):
        raise ProtocolError("version_mismatch", f"protocol version {version} is not compatible with {VERSION}")
    if msg.get("type") not in MESSAGE_TYPES:
        raise ProtocolError("unknown_type", f"unknown message type {str(msg.get('type'))[:40]!r}")
    sid, rid = msg.get("session_id"), msg.get("request_id")
    if sid is not None and (not isinstance(sid, str) or len(sid) > 128):
        raise ProtocolError("bad_envelope", "session_id must be a string of at most 128 characters or nil")
    if rid is not None and (not isinstance(rid, int) or isinstance(rid, bool) or not 0 <= rid < 2**63):
        raise ProtocolError("bad_envelope", "request_id must be an integer in [0, 2**63) or nil")
    return msg


# --------------------------------------------------------------------------------------------- spec


@dataclass(frozen=True)
class ObsSpec:
    """What one observation step holds: key → (shape without the time axis, dtype); and its frame."""

    shapes: Mapping[str, tuple[int, ...]]
    dtype: str = "float32"
    frame: str = "world"
    n_obs_steps: int = 2

    def to_dict(self) -> dict:
        return {"keys": list(self.shapes), "shapes": {k: list(v) for k, v in self.shapes.items()},
                "dtypes": {k: self.dtype for k in self.shapes}, "frame": self.frame, "n_obs_steps": self.n_obs_steps}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ObsSpec":
        dtypes = set(d["dtypes"].values())
        return cls({k: tuple(d["shapes"][k]) for k in d["keys"]}, dtypes.pop() if dtypes else "float32",
                   d.get("frame", "world"), int(d.get("n_obs_steps", 1)))

    def check(self, obs: Any, max_bytes: int = MAX_MESSAGE_BYTES) -> dict[str, np.ndarray]:
        """Decode ``obs`` (key → array map of shape (k, *shape) with 1 ≤ k ≤ n_obs_steps, newest last)."""
        if not isinstance(obs, Mapping) or set(obs) != set(self.shapes):
            got = sorted(obs) if isinstance(obs, Mapping) else type(obs).__name__
            raise ProtocolError("bad_request", f"obs must hold exactly {sorted(self.shapes)}, got {got}")
        out, steps = {}, None
        for key, tail in self.shapes.items():
            a = decode_array(obs[key], key, max_bytes)
            if str(a.dtype.name) != self.dtype:
                raise ProtocolError("bad_dtype", f"{key} must be {self.dtype}, got {a.dtype.name}")
            if a.ndim != len(tail) + 1 or tuple(a.shape[1:]) != tuple(tail) or not 1 <= a.shape[0] <= self.n_obs_steps:
                raise ProtocolError("bad_shape", f"{key} must have shape (1..{self.n_obs_steps}, "
                                                 f"{', '.join(map(str, tail))}), got {tuple(a.shape)}")
            if steps is not None and a.shape[0] != steps:
                raise ProtocolError("bad_shape", f"{key} has {a.shape[0]} steps, the other keys {steps}")
            steps = a.shape[0]
            out[key] = a
        return out
