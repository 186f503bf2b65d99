"""The wire format between a policy server and a robot: msgpack maps in a versioned envelope.

Nothing here can build an object from the network: msgpack is read with ``raw=False``,
``strict_map_key=True`` and an ext hook that refuses every extension type, and arrays are plain
``{dtype, shape, data}`` maps whose dtype comes from an allow-list (no ``object``, so no pickle).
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
    expected = math.prod(shape) * np_dtype.itemsize
    if expected > max_bytes:
        raise ProtocolError("too_large", f"{name}: {expected} bytes is over the cap of {max_bytes}")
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


def unpack(data: Any, max_bytes: int = MAX_MESSAGE_BYTES) -> dict:
    """Bytes from the network → a message map with a valid envelope, or ProtocolError."""
    if isinstance(data, str):
        raise ProtocolError("malformed", "text frames are not accepted; send msgpack as a binary frame")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("malformed", "expected bytes")
    if len(data) > max_bytes:
        raise ProtocolError("too_large", f"message of {len(data)} bytes is over the cap of {max_bytes}")
    try:
        msg = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, ext_hook=_refuse_ext,
                              use_list=True)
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
    if rid is not None and (not isinstance(rid, int) or isinstance(rid, bool)):
        raise ProtocolError("bad_envelope", "request_id must be an integer or nil")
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
