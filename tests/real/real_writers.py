"""Writers of the foreign formats, used by the tests to make their own recordings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def write_bag(path: Path, episode: dict, camera, *, encoding: str = "16UC1", camera_info: bool = True,
              skip_topics: tuple = (), markers: tuple = ()) -> Path:
    """One episode per bag, or several back to back with a /episode_end message at each of `markers` (s)."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Image, CameraInfo = ts.types["sensor_msgs/msg/Image"], ts.types["sensor_msgs/msg/CameraInfo"]
    JointState, Header = ts.types["sensor_msgs/msg/JointState"], ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    Array, Layout = ts.types["std_msgs/msg/Float64MultiArray"], ts.types["std_msgs/msg/MultiArrayLayout"]
    RoI = ts.types["sensor_msgs/msg/RegionOfInterest"]
    intr = camera.intrinsics
    with Writer(path, version=9) as w:
        conns = {}
        for topic, kind in (("/depth", "sensor_msgs/msg/Image"), ("/camera_info", "sensor_msgs/msg/CameraInfo"),
                            ("/joint_states", "sensor_msgs/msg/JointState"),
                            ("/command", "std_msgs/msg/Float64MultiArray")):
            if topic not in skip_topics and (camera_info or topic != "/camera_info"):
                conns[topic] = w.add_connection(topic, kind, typestore=ts)
        for t, depth in enumerate(episode["depth"]):
            ns = int(round(episode["timestamp"][t] * 1e9))
            hdr = Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="camera")
            if encoding == "32FC1":
                payload = (depth.astype(np.float64) * intr.depth_scale).astype("<f4")
            elif encoding == "rgb8":
                payload = np.repeat((depth >> 8).astype(np.uint8)[..., None], 3, axis=2)
            else:
                payload = depth.astype("<u2")
            h, wd = depth.shape
            img = Image(header=hdr, height=h, width=wd, encoding=encoding, is_bigendian=0,
                        step=payload.nbytes // h, data=np.frombuffer(payload.tobytes(), np.uint8))
            if "/depth" in conns:
                w.write(conns["/depth"], ns, ts.serialize_cdr(img, "sensor_msgs/msg/Image"))
            if t == 0 and markers:
                conns["/episode_end"] = w.add_connection("/episode_end", "std_msgs/msg/String", typestore=ts)
                for m in markers:
                    w.write(conns["/episode_end"], int(round(m * 1e9)),
                            ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="end"), "std_msgs/msg/String"))
            if t == 0 and "/camera_info" in conns:
                k = np.array([intr.fx, 0, intr.cx, 0, intr.fy, intr.cy, 0, 0, 1], np.float64)
                info = CameraInfo(header=hdr, height=intr.height, width=intr.width, distortion_model="plumb_bob",
                                  d=np.zeros(5), k=k, r=np.eye(3).reshape(-1), p=np.zeros(12), binning_x=0,
                                  binning_y=0, roi=RoI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
                w.write(conns["/camera_info"], ns, ts.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))
            js = JointState(header=hdr, name=[f"s{i}" for i in range(episode["state"].shape[1])],
                            position=episode["state"][t].astype(np.float64), velocity=np.zeros(0), effort=np.zeros(0))
            if "/joint_states" in conns:
                w.write(conns["/joint_states"], ns, ts.serialize_cdr(js, "sensor_msgs/msg/JointState"))
            cmd = Array(layout=Layout(dim=[], data_offset=0), data=episode["action"][t].astype(np.float64))
            if "/command" in conns:
                w.write(conns["/command"], ns, ts.serialize_cdr(cmd, "std_msgs/msg/Float64MultiArray"))
    return path


def write_lerobot_v3(root: Path, episodes: list[dict], fps: int = 10, pix_fmt: str = "gray12le") -> Path:
    """A LeRobot v3 dataset: one data file, one depth video holding all episodes back to back."""
    import av
    import pyarrow as pa
    import pyarrow.parquet as pq

    key = "observation.images.depth"
    h, w = episodes[0]["depth"].shape[1:]
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    vdir = root / "videos" / key / "chunk-000"
    vdir.mkdir(parents=True)
    info = {"codebase_version": "v3.0", "fps": fps, "total_episodes": len(episodes),
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mkv",
            "features": {"observation.state": {"dtype": "float32", "shape": [episodes[0]["state"].shape[1]]},
                         "action": {"dtype": "float32", "shape": [episodes[0]["action"].shape[1]]},
                         key: {"dtype": "video", "shape": [h, w, 1], "info": {"video.pix_fmt": pix_fmt}}}}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    container = av.open(str(vdir / "file-000.mkv"), "w")
    stream = container.add_stream("ffv1" if pix_fmt.startswith("gray1") else "libx264", rate=fps)
    stream.width, stream.height, stream.pix_fmt = w, h, pix_fmt
    rows, eps, start, t0 = [], [], 0, 0.0
    for i, ep in enumerate(episodes):
        n = len(ep["depth"])
        for t, d in enumerate(ep["depth"]):
            if pix_fmt == "gray12le":
                frame = av.VideoFrame.from_ndarray(d, format="gray12le")
            else:
                frame = av.VideoFrame.from_ndarray(np.repeat((d >> 8).astype(np.uint8)[..., None], 3, 2), format="rgb24")
            for p in stream.encode(frame):
                container.mux(p)
            rows.append({"index": start + t, "episode_index": i, "frame_index": t, "timestamp": t / fps,
                         "observation.state": ep["state"][t].tolist(), "action": ep["action"][t].tolist(),
                         "task_index": 0})
        eps.append({"episode_index": i, "length": n, "dataset_from_index": start, "dataset_to_index": start + n,
                    "data/chunk_index": 0, "data/file_index": 0, f"videos/{key}/chunk_index": 0,
                    f"videos/{key}/file_index": 0, f"videos/{key}/from_timestamp": t0,
                    f"videos/{key}/to_timestamp": t0 + n / fps})
        start += n
        t0 += n / fps
    for p in stream.encode():
        container.mux(p)
    container.close()
    pq.write_table(pa.Table.from_pylist(rows), root / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.Table.from_pylist(eps), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    return root


def write_frames(root: Path, episodes: list[dict], fmt: str = "csv") -> Path:
    from PIL import Image

    (root / "depth").mkdir(parents=True)
    rows = []
    for e, ep in enumerate(episodes):
        for t, d in enumerate(ep["depth"]):
            name = f"depth/{e:03d}_{t:05d}.png"
            Image.fromarray(d).save(root / name)
            row = {"episode": e, "timestamp": float(ep["timestamp"][t]), "depth": name}
            row.update({f"state.{i}": float(v) for i, v in enumerate(ep["state"][t])})
            row.update({f"action.{i}": float(v) for i, v in enumerate(ep["action"][t])})
            rows.append(row)
    if fmt == "json":
        (root / "steps.json").write_text(json.dumps(rows))
    else:
        import csv

        with open(root / "steps.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return root


# -- compressedDepth (compressed_depth_image_transport) and RVL, written from the plugin's description: -------
# data = ConfigHeader (int32 format = 0, float32 depthParam[2], little-endian) + a 16-bit PNG, or + RVL
# (uint32 cols, uint32 rows, then 32-bit words of 4-bit nibbles, most significant first: 3 value bits and a
# "more follows" bit, least significant group first; per run: zeros count, non-zeros count, then each non-zero
# as the zigzag of its difference to the previous non-zero).

def rvl_encode(img: np.ndarray) -> bytes:
    flat = np.asarray(img, dtype=np.uint16).reshape(-1).tolist()
    nibbles: list[int] = []

    def vle(value: int) -> None:
        while True:
            nib = value & 0x7
            value >>= 3
            nibbles.append(nib | (0x8 if value else 0))
            if not value:
                return

    i, n, previous = 0, len(flat), 0
    while i < n:
        z = i
        while z < n and flat[z] == 0:
            z += 1
        vle(z - i)
        nz = z
        while nz < n and flat[nz] != 0:
            nz += 1
        vle(nz - z)
        for v in flat[z:nz]:
            delta = v - previous
            vle((delta << 1) ^ (delta >> 31))
            previous = v
        i = nz
    nibbles += [0] * (-len(nibbles) % 8)
    words = [int("".join(f"{x:x}" for x in nibbles[k:k + 8]), 16) for k in range(0, len(nibbles), 8)]
    return np.asarray(words, dtype="<u4").tobytes()


def png16(img: np.ndarray) -> bytes:
    import io

    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.asarray(img, dtype=np.uint16)).save(out, format="PNG")
    return out.getvalue()


def compressed_depth(depth: np.ndarray, fmt: str, depth_scale: float = 0.001, depth_max: float = 10.0,
                     depth_quantization: float = 100.0) -> bytes:
    """`depth` (uint16 sensor units) as image_transport's compressedDepth publisher sends it in `fmt`
    ("16UC1; compressedDepth png|rvl" or "32FC1; compressedDepth png|rvl")."""
    import struct

    encoding, codec = fmt.split(";")[0].strip(), fmt.split()[-1]
    a = b = 0.0
    img = np.asarray(depth, dtype=np.uint16)
    if encoding == "32FC1":  # the publisher's inverse-depth quantisation, in float32
        z = img.astype(np.float32) * np.float32(depth_scale)
        a = np.float32(depth_quantization) * (np.float32(depth_quantization) + np.float32(1.0))
        b = np.float32(1.0) - a / np.float32(depth_max)
        with np.errstate(divide="ignore"):
            q = np.where((z > 0) & (z < depth_max), a / z + b, 0)
        img = q.astype(np.uint16)  # C++ truncates the float into unsigned short
    body = png16(img) if codec in ("png", "compressedDepth") else (
        struct.pack("<II", img.shape[1], img.shape[0]) + rvl_encode(img))
    return struct.pack("<iff", 0, float(a), float(b)) + body


def _stamp(ts, t: float):
    ns = int(round(t * 1e9))
    return ts.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def write_capture_bag(path: Path, camera, frames, *, depth_format: str = "16UC1; compressedDepth png",
                      log_delay: float = 0.04, state=None, command=None, command_type: str = "JointState",
                      camera_info: bool = True, rgb=None, tf=None, pose=None, markers=(), frame_id: str = "camera",
                      depth_topic: str = "/camera/depth/image_rect_raw/compressedDepth", bad_frames=(),
                      intrinsics=None) -> Path:
    """A bag as a robot logs it: each depth frame's `header.stamp` is its capture time and it is logged
    `log_delay` s later; states and commands are logged when stamped.

    frames: (times (L,), depth (L, H, W) uint16); depth_format: "16UC1" or "32FC1" (raw Image) or a
    compressedDepth format; state / command: (times (N,), values (N, D)) on /joint_states (JointState) and
    /command (JointState, or Float64MultiArray with command_type="array": no header); rgb: (L, H, W, 3)
    uint8 sent as JPEG on /camera/color/image_raw/compressed with the depth's stamps; tf: (times, T (N, 4, 4))
    of "base" -> "wrist" on /tf with a static "wrist" -> `frame_id` identity on /tf_static, or None;
    pose: (times, T (N, 4, 4)) on /camera_pose (PoseStamped); markers: log times of /episode_end messages;
    bad_frames: indices of frames whose payload is cut to half; intrinsics: what CameraInfo says (default:
    the camera's).
    """
    import io

    from PIL import Image
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Header = T["std_msgs/msg/Header"]
    intr = camera.intrinsics
    times, depth = frames
    raw = not depth_format.endswith(("png", "rvl", "compressedDepth"))
    msgs = []  # (log ns, topic, type, message)

    def add(topic, kind, t_log, msg):
        msgs.append((int(round(t_log * 1e9)), topic, kind, msg))

    for i, (t, d) in enumerate(zip(times, depth)):
        hdr = Header(stamp=_stamp(ts, t), frame_id=frame_id)
        if raw:
            payload = (d.astype(np.float64) * intr.depth_scale).astype("<f4") if depth_format == "32FC1" else d.astype("<u2")
            msg = T["sensor_msgs/msg/Image"](header=hdr, height=d.shape[0], width=d.shape[1], encoding=depth_format,
                                             is_bigendian=0, step=payload.nbytes // d.shape[0],
                                             data=np.frombuffer(payload.tobytes(), np.uint8))
            add(depth_topic, "sensor_msgs/msg/Image", t + log_delay, msg)
        else:
            data = compressed_depth(d, depth_format, intr.depth_scale)
            if i in bad_frames:
                data = data[: len(data) // 2]
            msg = T["sensor_msgs/msg/CompressedImage"](header=hdr, format=depth_format,
                                                       data=np.frombuffer(data, np.uint8))
            add(depth_topic, "sensor_msgs/msg/CompressedImage", t + log_delay, msg)
    if rgb is not None:
        for t, img in zip(times, rgb):
            out = io.BytesIO()
            Image.fromarray(img).save(out, format="JPEG", quality=95)
            msg = T["sensor_msgs/msg/CompressedImage"](header=Header(stamp=_stamp(ts, t), frame_id=frame_id),
                                                       format="rgb8; jpeg compressed bgr8",
                                                       data=np.frombuffer(out.getvalue(), np.uint8))
            add("/camera/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage", t + log_delay, msg)
    if camera_info:
        intr = intrinsics or intr
        k = np.array([intr.fx, 0, intr.cx, 0, intr.fy, intr.cy, 0, 0, 1], np.float64)
        info = T["sensor_msgs/msg/CameraInfo"](
            header=Header(stamp=_stamp(ts, times[0]), frame_id=frame_id), height=intr.height, width=intr.width,
            distortion_model="plumb_bob", d=np.zeros(5), k=k, r=np.eye(3).reshape(-1), p=np.zeros(12), binning_x=0,
            binning_y=0, roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                                   do_rectify=False))
        add("/camera/depth/camera_info", "sensor_msgs/msg/CameraInfo", times[0] + log_delay, info)
    for series, topic, kind in ((state, "/joint_states", "JointState"), (command, "/command", command_type)):
        if series is None:
            continue
        for t, v in zip(*series):
            v = np.asarray(v, np.float64)
            if kind == "array":
                msg = T["std_msgs/msg/Float64MultiArray"](layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
                                                          data=v)
                add(topic, "std_msgs/msg/Float64MultiArray", t, msg)
            else:
                msg = T["sensor_msgs/msg/JointState"](header=Header(stamp=_stamp(ts, t), frame_id=""),
                                                      name=[f"j{i}" for i in range(len(v))], position=v,
                                                      velocity=np.zeros(0), effort=np.zeros(0))
                add(topic, "sensor_msgs/msg/JointState", t, msg)

    def transform(t, parent, child, M):
        q = _quaternion(M[:3, :3])
        return T["geometry_msgs/msg/TransformStamped"](
            header=Header(stamp=_stamp(ts, t), frame_id=parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))

    if tf is not None:
        for t, M in zip(*tf):
            add("/tf", "tf2_msgs/msg/TFMessage", t, T["tf2_msgs/msg/TFMessage"](transforms=[transform(t, "base", "wrist", M)]))
        add("/tf_static", "tf2_msgs/msg/TFMessage", tf[0][0],
            T["tf2_msgs/msg/TFMessage"](transforms=[transform(tf[0][0], "wrist", frame_id, np.eye(4))]))
    if pose is not None:
        for t, M in zip(*pose):
            q = _quaternion(M[:3, :3])
            msg = T["geometry_msgs/msg/PoseStamped"](
                header=Header(stamp=_stamp(ts, t), frame_id="base"),
                pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
                                                 orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))
            add("/camera_pose", "geometry_msgs/msg/PoseStamped", t, msg)
    for m in markers:
        add("/episode_end", "std_msgs/msg/String", m, T["std_msgs/msg/String"](data="end"))
    with Writer(path, version=9) as w:
        conns = {}
        for ns, topic, kind, msg in sorted(msgs, key=lambda m: m[0]):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, kind, typestore=ts)
            w.write(conns[topic], ns, ts.serialize_cdr(msg, kind))
    return path


def _quaternion(R: np.ndarray) -> np.ndarray:
    """(x, y, z, w) of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    else:
        k = int(np.argmax(np.diag(R)))
        i, j = (k + 1) % 3, (k + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[k, k] - R[i, i] - R[j, j])
        q = [0.0, 0.0, 0.0, (R[j, i] - R[i, j]) / s]
        q[k] = 0.25 * s
        q[i] = (R[i, k] + R[k, i]) / s
        q[j] = (R[j, k] + R[k, j]) / s
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def tabletop_depth(intr, T_base_cam: np.ndarray, box=((-0.1, -0.1, 0.0), (0.1, 0.1, 0.15))) -> np.ndarray:
    """uint16 depth (intr.depth_scale units) of a floor at z = 0 and a box on it, ray-cast exactly from a
    camera at `T_base_cam` (OpenCV axes); 0 where a ray meets neither."""
    from mamba_policy.real.cloud import pixel_rays_cv

    rays = pixel_rays_cv(intr)
    R, o = T_base_cam[:3, :3], T_base_cam[:3, 3]
    dirs = rays @ R.T  # base-frame direction per unit camera depth
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dirs[:, 2] < 0, -o[2] / dirs[:, 2], np.inf)
        lo, hi = np.asarray(box[0]), np.asarray(box[1])
        t1, t2 = (lo - o) / dirs, (hi - o) / dirs
        tn, tf = np.nanmax(np.minimum(t1, t2), 1), np.nanmin(np.maximum(t1, t2), 1)
        t = np.where((tn < tf) & (tn > 0) & (tn < t), tn, t)
    units = np.where(np.isfinite(t), np.rint(t / intr.depth_scale), 0)
    return np.clip(units, 0, 65535).astype(np.uint16).reshape(intr.height, intr.width)
