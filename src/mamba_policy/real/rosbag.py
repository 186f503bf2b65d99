"""ROS 2 bags -> dataset, with the pure-Python ``rosbags`` package (extra ``real``).

A depth ``sensor_msgs/msg/Image`` topic (16UC1 or 32FC1), an optional ``sensor_msgs/msg/CameraInfo`` topic
(its intrinsics replace the camera file's), a state topic and an action topic (``JointState`` position,
``Float32/64MultiArray`` data, or a pose's position + orientation), matched to the control ticks
(the depth frames, or ``rate`` Hz) within ``tolerance`` seconds. One bag per episode, or one bag cut by
a marker topic (every marker message ends an episode).
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .align import control_ticks, nearest
from .camera import CameraConfig, Intrinsics
from .errors import MissingTopicError, RealDataError, TruncatedRecordingError, WrongEncodingError
from .recorder import write_dataset


def _vector(msg: Any, topic: str) -> np.ndarray:
    if hasattr(msg, "position") and not hasattr(msg, "orientation") and not hasattr(msg, "pose"):
        return np.asarray(msg.position, dtype=np.float64)
    if hasattr(msg, "data"):
        return np.asarray(msg.data, dtype=np.float64).reshape(-1)
    pose = getattr(msg, "pose", msg)
    pose = getattr(pose, "pose", pose)
    if hasattr(pose, "position") and hasattr(pose, "orientation"):
        p, q = pose.position, pose.orientation
        return np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w])
    raise WrongEncodingError(f"{topic}: cannot read a vector from a {type(msg).__name__} message")


def _depth(msg: Any, topic: str, scale: float) -> np.ndarray:
    enc = str(msg.encoding).upper()
    raw = np.asarray(msg.data, dtype=np.uint8)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if enc in ("16UC1", "MONO16"):
        dtype, size = np.dtype(">u2" if msg.is_bigendian else "<u2"), 2
    elif enc == "32FC1":
        dtype, size = np.dtype(">f4" if msg.is_bigendian else "<f4"), 4
    else:
        raise WrongEncodingError(f"{topic}: depth encoding {msg.encoding!r}; expected 16UC1 or 32FC1")
    if raw.size < h * step or step < w * size:
        raise TruncatedRecordingError(f"{topic}: image data holds {raw.size} bytes, {h}x{step} expected")
    img = raw[: h * step].reshape(h, step)[:, : w * size].copy().view(dtype).reshape(h, w)
    if size == 2:
        return img.astype(np.uint16)
    metres = np.nan_to_num(img.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.rint(metres / scale), 0, 65535).astype(np.uint16)


def read_bag(path: str | os.PathLike, topics: Sequence[str]) -> dict[str, list[tuple[float, Any]]]:
    """(time in s, message) of each topic; the bag's storage errors become TruncatedRecordingError."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no bag at {p}")
    out: dict[str, list[tuple[float, Any]]] = {t: [] for t in topics}
    try:
        with AnyReader([p], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            have = {c.topic for c in reader.connections}
            missing = [t for t in topics if t not in have]
            if missing:
                raise MissingTopicError(f"{p}: no topic {missing[0]} (the bag has: {', '.join(sorted(have))})")
            conns = [c for c in reader.connections if c.topic in out]
            for conn, stamp, raw in reader.messages(connections=conns):
                out[conn.topic].append((stamp * 1e-9, reader.deserialize(raw, conn.msgtype)))
    except RealDataError:
        raise
    except Exception as err:  # noqa: BLE001 - sqlite/mcap/cdr errors all mean a broken bag
        raise TruncatedRecordingError(f"{p}: cannot read the bag ({type(err).__name__}: {err})") from err
    return out


def _camera_info(msgs: list[tuple[float, Any]], camera: CameraConfig, topic: str) -> CameraConfig:
    if not msgs:
        raise MissingTopicError(f"{topic}: no CameraInfo message")
    m = msgs[0][1]
    k = np.asarray(m.k, dtype=np.float64)
    intr = Intrinsics(int(m.width), int(m.height), k[0], k[4], k[2], k[5], camera.intrinsics.depth_scale)
    return replace(camera, intrinsics=intr)


def import_rosbag(bags: Sequence[str | os.PathLike], out: str | os.PathLike, camera: CameraConfig, *,
                  depth_topic: str, state_topic: str, action_topic: str, camera_info_topic: str | None = None,
                  marker_topic: str | None = None, rate: float | None = None, tolerance: float = 0.02,
                  attrs: dict | None = None, overwrite: bool = False) -> Path:
    """Import bags (one per episode, or one cut by `marker_topic`) into a dataset at `out`."""
    topics = [depth_topic, state_topic, action_topic, *[t for t in (camera_info_topic, marker_topic) if t]]
    episodes = []
    for bag in bags:
        msgs = read_bag(bag, topics)
        if camera_info_topic:
            camera = _camera_info(msgs[camera_info_topic], camera, camera_info_topic)
        cuts = [t for t, _ in msgs[marker_topic]] if marker_topic else []
        frames = msgs[depth_topic]
        if not frames:
            raise MissingTopicError(f"{bag}: topic {depth_topic} has no messages")
        bounds = [-np.inf, *cuts, np.inf]
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            part = [(t, m) for t, m in frames if lo <= t < hi]
            if part:
                episodes.append(_episode(part, msgs, camera, depth_topic, state_topic, action_topic, rate,
                                         tolerance, lo, hi))
    meta = {"source": "ros2 bag", "source_paths": [str(b) for b in bags],
            "topics": {"depth": depth_topic, "state": state_topic, "action": action_topic,
                       "camera_info": camera_info_topic, "marker": marker_topic}, **(attrs or {})}
    return write_dataset(out, episodes, camera, meta, overwrite=overwrite)


def _episode(frames, msgs, camera, depth_topic, state_topic, action_topic, rate, tol, lo, hi) -> dict:
    times = np.array([t for t, _ in frames])
    ticks = control_ticks(times, rate)
    pick = nearest(times, ticks, tol, depth_topic)
    depth = np.stack([_depth(frames[i][1], depth_topic, camera.intrinsics.depth_scale) for i in pick])
    camera.intrinsics.check_frame(depth.shape[1:], f"{depth_topic} frames")
    ep: dict[str, np.ndarray] = {"depth": depth, "timestamp": ticks}
    for key, topic in (("state", state_topic), ("action", action_topic)):
        series = [(t, m) for t, m in msgs[topic] if lo <= t < hi]
        idx = nearest(np.array([t for t, _ in series]), ticks, tol, topic)
        ep[key] = np.stack([_vector(series[i][1], topic) for i in idx]).astype(np.float32)
    return ep


__all__ = ["import_rosbag", "read_bag"]
