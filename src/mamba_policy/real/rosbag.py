"""ROS 2 bags -> dataset, with the pure-Python ``rosbags`` package (extra ``real``).

Streams are aligned on each message's own capture stamp (``header.stamp``) by default: a camera frame is
logged tens of milliseconds after it was captured, and aligning on log time puts every state that far off
its image. ``time="log"`` (or `log_time_topics` for single topics without a header) aligns on log time
instead; the summary reports the measured log-minus-capture skew of every stamped topic.

Depth: ``sensor_msgs/Image`` (16UC1 or 32FC1) or ``sensor_msgs/CompressedImage`` (compressedDepth PNG or
RVL, a 16-bit PNG; see :mod:`.codecs`). Colour (optional, for coloured clouds): an Image or a JPEG/PNG
CompressedImage registered to the depth. State and action: ``JointState`` position,
``Float32/64MultiArray`` data, or a pose's position + orientation. A moving camera's extrinsics come from
the tf tree (`tf_base` -> the depth frame's ``frame_id``) or a pose topic, sampled at each frame's stamp.
A CameraInfo topic is checked against the camera file; its intrinsics are used only with
``intrinsics_from="camera_info"``. One bag per episode, or one bag cut by a marker topic (every marker
message ends an episode; markers are cut on log time).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .align import control_ticks, nearest
from .camera import CameraConfig, Intrinsics
from .codecs import decode_colour_message, decode_depth_message
from .errors import (
    IntrinsicsMismatchError, MissingTopicError, RealDataError, TruncatedRecordingError,
    UnalignedTimestampsError, WrongEncodingError,
)
from .importing import (
    ImportSummary, check_finite, check_rate, check_tolerance, dataset_attrs, episode_frames, locked_import,
)
from .poses import PoseTrack, TfTree, pose_of, transforms

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
VECTOR_TYPES = ("sensor_msgs/msg/JointState", "std_msgs/msg/Float64MultiArray", "std_msgs/msg/Float32MultiArray",
                "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/Pose", "geometry_msgs/msg/TransformStamped",
                "nav_msgs/msg/Odometry")
TIME_MODES = ("header", "log")
INTRINSICS_FROM = ("camera", "camera_info")
INTRINSICS_TOLERANCE_PX = 0.01  # a camera file that copies CameraInfo to a few decimals still agrees


def _vector(msg: Any, msgtype: str, where: str) -> np.ndarray:
    if msgtype == "sensor_msgs/msg/JointState":
        return np.asarray(msg.position, dtype=np.float64)
    if msgtype.endswith("MultiArray"):
        return np.asarray(msg.data, dtype=np.float64).reshape(-1)
    t, q = pose_of(msg, msgtype, where)
    return np.concatenate([t, q])


def read_bag(path: str | os.PathLike, topics: Sequence[str]) -> dict[str, list[tuple[float, Any]]]:
    """(log time in s, message) of each topic; the bag's storage errors become TruncatedRecordingError."""
    return _read(path, topics)[0]


def _read(path: str | os.PathLike, topics: Sequence[str], optional: Sequence[str] = ()
          ) -> tuple[dict[str, list[tuple[float, Any]]], dict[str, str]]:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no bag at {p}")
    wanted = [*topics, *[t for t in optional if t not in topics]]
    out: dict[str, list[tuple[float, Any]]] = {t: [] for t in wanted}
    types: dict[str, str] = {}
    try:
        with AnyReader([p], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            have = {c.topic: c.msgtype for c in reader.connections}
            missing = [t for t in topics if t not in have]
            if missing:
                raise MissingTopicError(f"{p}: no topic {missing[0]} (the bag has: {', '.join(sorted(have))})")
            types = {t: have[t] for t in wanted if t in have}
            conns = [c for c in reader.connections if c.topic in out]
            for conn, stamp, raw in reader.messages(connections=conns):
                out[conn.topic].append((stamp * 1e-9, reader.deserialize(raw, conn.msgtype)))
    except RealDataError:
        raise
    except Exception as err:  # noqa: BLE001 - sqlite/mcap/cdr errors all mean a broken bag
        raise TruncatedRecordingError(f"{p}: cannot read the bag ({type(err).__name__}: {err})") from err
    return out, types


def _stamps(bag: Path, topic: str, msgtype: str, msgs: list[tuple[float, Any]], mode: str) -> np.ndarray:
    """Each message's time to align on: its header.stamp, or its log time."""
    log = np.array([t for t, _ in msgs], dtype=np.float64)
    if mode == "log":
        return log
    out = np.empty(len(msgs))
    for k, (_, m) in enumerate(msgs):
        header = getattr(m, "header", None)
        if header is None:
            raise UnalignedTimestampsError(
                f"{bag}: {topic} ({msgtype}) has no header.stamp to align on: align this topic on its log time "
                f"with --log-time-topic {topic}, or every topic with --time log")
        out[k] = float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)
        if out[k] == 0:
            raise UnalignedTimestampsError(
                f"{bag}: {topic} message {k} has a zero header.stamp (its publisher does not stamp it): align "
                f"this topic on its log time with --log-time-topic {topic}, or every topic with --time log")
    return out


def _check_types(bag: Path, types: dict[str, str], depth_topic: str, state_topic: str, action_topic: str,
                 rgb_topic: str | None, camera_info_topic: str | None) -> None:
    for role, topic in (("depth", depth_topic), ("colour", rgb_topic)):
        if topic and types[topic] not in IMAGE_TYPES:
            raise WrongEncodingError(f"{bag}: {role} topic {topic} is a {types[topic]}; it needs "
                                     f"sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage")
    for role, topic in (("state", state_topic), ("action", action_topic)):
        kind = types[topic]
        if kind in IMAGE_TYPES or kind == "sensor_msgs/msg/CameraInfo":
            raise WrongEncodingError(f"{bag}: the {role} topic {topic} is an image topic ({kind}); the {role} "
                                     f"needs JointState, Float32/64MultiArray or a pose")
        if kind not in VECTOR_TYPES:
            raise WrongEncodingError(f"{bag}: cannot read a {role} vector from {topic} ({kind}); known: "
                                     f"{', '.join(t.rsplit('/', 1)[1] for t in VECTOR_TYPES)}")
    if camera_info_topic and types[camera_info_topic] != "sensor_msgs/msg/CameraInfo":
        raise WrongEncodingError(f"{bag}: {camera_info_topic} is a {types[camera_info_topic]}, not a CameraInfo")


def _camera_info(bag: Path, msgs: list[tuple[float, Any]], camera: CameraConfig, topic: str) -> Intrinsics:
    if not msgs:
        raise MissingTopicError(f"{bag}: {topic} has no CameraInfo message")

    def intr(m: Any) -> Intrinsics:
        k = np.asarray(m.k, dtype=np.float64)
        return Intrinsics(int(m.width), int(m.height), k[0], k[4], k[2], k[5], camera.intrinsics.depth_scale)

    first = intr(msgs[0][1])
    for j, (_, m) in enumerate(msgs[1:], 1):
        diff = _differences(first, intr(m))
        if diff:
            raise IntrinsicsMismatchError(f"{bag}: {topic} changes part-way (message {j}: {diff})")
    return first


def _differences(a: Intrinsics, b: Intrinsics) -> str:
    out = [f"{n} {getattr(a, n)} vs {getattr(b, n)}" for n in ("width", "height") if getattr(a, n) != getattr(b, n)]
    out += [f"{n} {getattr(a, n):.4f} vs {getattr(b, n):.4f}" for n in ("fx", "fy", "cx", "cy")
            if abs(getattr(a, n) - getattr(b, n)) > INTRINSICS_TOLERANCE_PX]
    return ", ".join(out)


@locked_import
def import_rosbag(bags: Sequence[str | os.PathLike], out: str | os.PathLike, camera: CameraConfig, *,
                  depth_topic: str, state_topic: str, action_topic: str, camera_info_topic: str | None = None,
                  marker_topic: str | None = None, rate: float | None = None, tolerance: float = 0.02,
                  time: str = "header", log_time_topics: Sequence[str] = (), rgb_topic: str | None = None,
                  tf_base: str | None = None, camera_frame: str | None = None, pose_topic: str | None = None,
                  camera_mount: np.ndarray | None = None, intrinsics_from: str = "camera",
                  skip_bad_frames: bool = False, summary: ImportSummary | None = None, attrs: dict | None = None,
                  overwrite: bool = False) -> Path:
    """Import bags (one per episode, or one cut by `marker_topic`) into a dataset at `out`.

    Observations (depth, state, colour, camera pose) are taken at each frame's capture time; the action
    at the control tick (the frame's time, or the `rate` Hz grid). `camera_mount` (4x4) is the camera in
    the frame a `pose_topic` gives (e.g. the flange), identity by default.
    """
    tol = check_tolerance(tolerance)
    rate = check_rate(rate)
    if time not in TIME_MODES:
        raise ValueError(f"time (--time) must be 'header' or 'log', got {time!r}")
    if intrinsics_from not in INTRINSICS_FROM:
        raise ValueError(f"intrinsics_from (--intrinsics-from) must be 'camera' or 'camera_info', got {intrinsics_from!r}")
    if intrinsics_from == "camera_info" and not camera_info_topic:
        raise ValueError("--intrinsics-from camera_info needs --camera-info-topic")
    if tf_base and pose_topic:
        raise ValueError("the camera pose comes from the tf tree (--tf-base) or a pose topic (--pose-topic), not both")
    if state_topic in (depth_topic, rgb_topic) or action_topic in (depth_topic, rgb_topic):
        raise WrongEncodingError(f"the state and action topics ({state_topic}, {action_topic}) must not be the "
                                 f"depth or colour topic")
    mount = np.eye(4) if camera_mount is None else np.asarray(camera_mount, dtype=np.float64)
    summary = summary if summary is not None else ImportSummary()
    summary.time = ("capture stamps (header.stamp)" if time == "header" else "log time") + (
        f"; log time for {', '.join(log_time_topics)}" if time == "header" and log_time_topics else "")
    topics = [depth_topic, state_topic, action_topic,
              *[t for t in (camera_info_topic, marker_topic, rgb_topic, pose_topic) if t]]
    optional = ["/tf", "/tf_static"] if tf_base else []
    used_intr: Intrinsics | None = None
    episodes = []
    for bag in bags:
        bag = Path(bag)
        msgs, types = _read(bag, topics, optional)
        _check_types(bag, types, depth_topic, state_topic, action_topic, rgb_topic, camera_info_topic)
        if camera_info_topic:
            info = _camera_info(bag, msgs[camera_info_topic], camera, camera_info_topic)
            if used_intr is not None and _differences(used_intr, info):
                raise IntrinsicsMismatchError(f"{bag}: {camera_info_topic} differs from the earlier bags' "
                                              f"({_differences(used_intr, info)}): one dataset, one camera")
            diff = _differences(camera.intrinsics, info)
            if intrinsics_from == "camera_info":
                camera, used_intr = camera.replace(intrinsics=info), info
                summary.intrinsics = f"CameraInfo on {camera_info_topic}"
            elif diff:
                raise IntrinsicsMismatchError(
                    f"{bag}: {camera_info_topic} disagrees with the camera file's intrinsics (CameraInfo vs file: "
                    f"{', '.join(x.replace(' vs ', ' vs file ') for x in diff.split(', '))}); fix the camera file, "
                    f"or use the bag's with --intrinsics-from camera_info")
            else:
                used_intr = info
                summary.intrinsics = f"the camera file (CameraInfo on {camera_info_topic} agrees)"
        elif not summary.intrinsics:
            summary.intrinsics = "the camera file"
        stamps = {}
        for topic in [t for t in (depth_topic, state_topic, action_topic, rgb_topic, pose_topic) if t]:
            mode = "log" if topic in log_time_topics else time
            stamps[topic] = _stamps(bag, topic, types[topic], msgs[topic], mode)
            if mode == "header" and len(msgs[topic]):
                summary.add_skew(topic, np.array([t for t, _ in msgs[topic]]) - stamps[topic])
        tree = None
        if tf_base:
            if not msgs.get("/tf") and not msgs.get("/tf_static"):
                raise MissingTopicError(f"{bag}: --tf-base needs /tf or /tf_static, and the bag has neither")
            tree = TfTree()
            tree.add_messages(((None if time == "header" else t, m) for t, m in msgs.get("/tf", [])), False, f"{bag}: /tf")
            tree.add_messages(((None, m) for _, m in msgs.get("/tf_static", [])), True, f"{bag}: /tf_static")
        frames = msgs[depth_topic]
        if not frames:
            raise MissingTopicError(f"{bag}: topic {depth_topic} has no messages")
        cuts = [t for t, _ in msgs[marker_topic]] if marker_topic else []
        bounds = [-np.inf, *cuts, np.inf]
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            if any(lo <= t < hi for t, _ in frames):
                where = f"{bag}, episode {len(episodes)}" if not marker_topic else \
                    f"{bag}, episode {len(episodes)} (part {bounds.index(lo)} of the bag)"
                episodes.append(_episode(where, bag, msgs, types, stamps, camera, lo, hi, depth_topic=depth_topic,
                                         state_topic=state_topic, action_topic=action_topic, rgb_topic=rgb_topic,
                                         rate=rate, tol=tol, tree=tree, tf_base=tf_base, camera_frame=camera_frame,
                                         pose_topic=pose_topic, mount=mount, skip=skip_bad_frames, summary=summary))
    summary.episodes = len(episodes)
    summary.frames = int(sum(len(e["depth"]) for e in episodes))
    meta = {"source": "ros2 bag", "source_paths": [str(b) for b in bags],
            "topics": {"depth": depth_topic, "state": state_topic, "action": action_topic, "rgb": rgb_topic,
                       "camera_info": camera_info_topic, "marker": marker_topic, "pose": pose_topic},
            "camera_pose": f"tf {tf_base} -> {camera_frame or 'the depth frame_id'}" if tf_base else
            (f"pose topic {pose_topic}" if pose_topic else "fixed (T_base_cam)"), **(attrs or {})}
    from .recorder import write_dataset

    return write_dataset(out, episodes, camera, dataset_attrs(camera, summary, meta), overwrite=overwrite)


def _part(msgs: list, stamps: np.ndarray, lo: float, hi: float) -> tuple[list, np.ndarray]:
    """The messages logged in [lo, hi), sorted by the time they are aligned on."""
    idx = [i for i, (t, _) in enumerate(msgs) if lo <= t < hi]
    idx = sorted(idx, key=lambda i: stamps[i])
    return [msgs[i][1] for i in idx], stamps[idx] if idx else np.zeros(0)


def _episode(where: str, bag: Path, msgs, types, stamps, camera: CameraConfig, lo: float, hi: float, *,
             depth_topic, state_topic, action_topic, rgb_topic, rate, tol, tree, tf_base, camera_frame, pose_topic,
             mount, skip, summary) -> dict:
    frames, times = _part(msgs[depth_topic], stamps[depth_topic], lo, hi)
    dup = np.flatnonzero(np.diff(times) == 0)
    if len(dup):
        raise UnalignedTimestampsError(f"{where}: {depth_topic} frames {dup[0]} and {dup[0] + 1} share the stamp "
                                       f"{times[dup[0]]:.6f} s")
    ticks = control_ticks(times, rate)
    pick = nearest(times, ticks, tol, f"{where}: {depth_topic}")
    at = times[pick]  # each step's capture time: its observation is taken there
    ep: dict[str, np.ndarray] = {"timestamp": ticks}
    for key, topic, when in (("state", state_topic, at), ("action", action_topic, ticks)):
        series, t = _part(msgs[topic], stamps[topic], lo, hi)
        idx = nearest(t, when, tol, f"{where}: {topic}")
        vecs = [_vector(series[i], types[topic], f"{where}: {topic}") for i in idx]
        sizes = {len(v) for v in vecs}
        if len(sizes) != 1:
            k = next(j for j, v in enumerate(vecs) if len(v) != len(vecs[0]))
            raise WrongEncodingError(f"{where}: {topic} holds {len(vecs[0])} values at step 0 but {len(vecs[k])} "
                                     f"at step {k}")
        if not len(vecs[0]):
            field = "position" if types[topic] == "sensor_msgs/msg/JointState" else "data"
            raise WrongEncodingError(f"{where}: {topic} message at step 0 has an empty {field}: no {key} values")
        ep[key] = check_finite(np.stack(vecs).astype(np.float32), f"{where}: {topic}", key)
    extrinsics = None
    if tree is not None:
        target = camera_frame or str(frames[pick[0]].header.frame_id)
        try:
            extrinsics = tree.lookup(tf_base, target, at, tol)
        except RealDataError as err:
            raise type(err)(f"{where}: {err}") from None
    elif pose_topic:
        series, t = _part(msgs[pose_topic], stamps[pose_topic], lo, hi)
        if not series:
            raise MissingTopicError(f"{where}: {pose_topic} has no pose in this episode")
        poses = [pose_of(m, types[pose_topic], f"{where}: {pose_topic}") for m in series]
        track = PoseTrack(t, np.stack([p[0] for p in poses]), np.stack([p[1] for p in poses]), f"{where}: {pose_topic}")
        extrinsics = track.at(at, tol) @ mount
    colour = None
    if rgb_topic:
        series, t = _part(msgs[rgb_topic], stamps[rgb_topic], lo, hi)
        cidx = nearest(t, at, tol, f"{where}: {rgb_topic}")

        def colour(k: int, here: str) -> np.ndarray:
            img = decode_colour_message(series[cidx[k]], types[rgb_topic], f"{here} ({rgb_topic})")
            if img.shape[:2] != (camera.intrinsics.height, camera.intrinsics.width):
                raise IntrinsicsMismatchError(
                    f"{here}: the colour frame is {img.shape[1]}x{img.shape[0]}, the depth "
                    f"{camera.intrinsics.width}x{camera.intrinsics.height}: colour clouds need depth registered "
                    f"to colour (aligned_to: color)")
            return img

    def depth(k: int, here: str) -> np.ndarray:
        return decode_depth_message(frames[pick[k]], types[depth_topic], camera.intrinsics.depth_scale,
                                    f"{here} ({depth_topic} at {at[k]:.3f} s)")

    got = episode_frames(where, len(ticks), depth, camera, extrinsics=extrinsics, rgb=colour,
                         skip_bad_frames=skip, summary=summary)
    keep = got.pop("keep")
    ep = {k: v[keep] for k, v in ep.items()}
    ep.update(got)
    if "extrinsics" not in ep:
        ep["extrinsics"] = np.broadcast_to(camera.extrinsics, (len(keep), 4, 4)).copy()
    return ep


def mount_matrix(values: Sequence[float]) -> np.ndarray:
    """``x y z qx qy qz qw`` (the camera in the pose topic's frame) -> 4x4."""
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (7,) or not np.all(np.isfinite(v)):
        raise ValueError(f"--camera-mount takes 7 finite numbers (x y z qx qy qz qw), got {list(values)}")
    return transforms(v[:3], v[3:])[0]


__all__ = ["IMAGE_TYPES", "VECTOR_TYPES", "import_rosbag", "mount_matrix", "read_bag"]
