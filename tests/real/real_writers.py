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
