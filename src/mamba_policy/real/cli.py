"""`mamba-policy import FORMAT SRC ...` and `mamba-policy rebuild-clouds DATA ...`."""

from __future__ import annotations

import argparse

FORMATS = ("rosbag", "lerobot", "frames", "dp3")


def add_cli(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "import", help="import real demonstrations (ROS 2 bag, LeRobot, frame folder, DP3 zarr) into a dataset",
        description="Read demonstrations recorded elsewhere, make clouds with the camera file's intrinsics, "
        "extrinsics and crop, and write a dataset (clouds, raw depth, states, actions, the camera config "
        "and its hash) atomically. Any bad input is a named error and nothing is written. See docs/real-data.md.",
        epilog="example: mamba-policy import rosbag ep0 ep1 --out demos.zarr --camera camera.yaml "
        "--depth-topic /camera/depth/image_rect_raw --state-topic /joint_states --action-topic /command",
    )
    p.add_argument("format", choices=FORMATS)
    p.add_argument("src", nargs="+", help="bag(s) (one per episode), a LeRobot root, a frame folder or a DP3 zarr")
    p.add_argument("--out", required=True, help="output dataset (zarr directory)")
    p.add_argument("--camera", help="camera file (YAML/JSON: intrinsics, T_base_cam, near, far, crop, voxel, "
                   "num_points, fps, too_few); refused for dp3: a DP3 zarr holds finished clouds and no "
                   "intrinsics, so a camera file could not change them")
    p.add_argument("--depth-topic", help="rosbag: depth Image (16UC1, 32FC1) or CompressedImage (compressedDepth "
                   "png/rvl, 16-bit png) topic")
    p.add_argument("--state-topic", help="rosbag: JointState / array / pose topic")
    p.add_argument("--action-topic", help="rosbag: command topic")
    p.add_argument("--rgb-topic", help="rosbag: colour Image or JPEG/PNG CompressedImage registered to the depth "
                   "(coloured clouds)")
    p.add_argument("--camera-info-topic", help="rosbag: CameraInfo topic, checked against the camera file")
    p.add_argument("--intrinsics-from", choices=("camera", "camera_info"), default="camera",
                   help="rosbag: use the camera file's intrinsics (default; a CameraInfo that disagrees is an "
                   "error) or the CameraInfo topic's")
    p.add_argument("--marker-topic", help="rosbag: every message ends an episode (one bag, many episodes)")
    p.add_argument("--time", choices=("header", "log"), default="header",
                   help="rosbag: align on each message's capture stamp (header.stamp, default) or on log time")
    p.add_argument("--log-time-topic", action="append", default=[], metavar="TOPIC",
                   help="rosbag: align this topic (e.g. a Float64MultiArray command, which has no header) on its "
                   "log time; repeatable")
    p.add_argument("--tf-base", metavar="FRAME", help="rosbag: a moving camera: its pose per frame from /tf and "
                   "/tf_static, FRAME -> the depth frame_id (or --camera-frame), at each frame's stamp")
    p.add_argument("--camera-frame", help="rosbag: the camera's tf frame (default: the depth header's frame_id)")
    p.add_argument("--pose-topic", help="rosbag: a moving camera: its pose per frame from a PoseStamped / "
                   "TransformStamped / Odometry topic, times --camera-mount")
    p.add_argument("--camera-mount", type=float, nargs=7, metavar=("X", "Y", "Z", "QX", "QY", "QZ", "QW"),
                   help="rosbag: the camera in the --pose-topic's frame (default: identity)")
    p.add_argument("--rate", type=float, help="rosbag: control rate in Hz (default: the depth frames' times)")
    p.add_argument("--tolerance", type=float, default=0.02, help="rosbag: largest time offset, s (default 0.02)")
    p.add_argument("--depth-key", help="lerobot: depth feature (video or image)")
    p.add_argument("--state-key", default="observation.state", help="lerobot: state column")
    p.add_argument("--action-key", default="action", help="lerobot: action column")
    p.add_argument("--state-prefix", default="state.", help="frames: state columns are PREFIX0, PREFIX1, ...")
    p.add_argument("--action-prefix", default="action.", help="frames: action columns are PREFIX0, PREFIX1, ...")
    p.add_argument("--skip-bad-frames", action="store_true", help="leave out frames that cannot be read or leave "
                   "too few points in the crop (the summary lists them) instead of stopping")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    p.set_defaults(func=_run_import)
    _DEFAULTS.update({dest: p.get_default(dest) for dest in _APPLIES})

    r = subparsers.add_parser(
        "rebuild-clouds", help="recompute a real dataset's clouds from its raw depth (another crop, count, voxel)",
        description="Rebuild data/point_cloud from data/depth and data/extrinsics with the stored camera config, "
        "changed where given; writes --out, or replaces DATA with --overwrite.",
    )
    r.add_argument("data")
    r.add_argument("--out", help="output dataset (default: replace DATA, needs --overwrite)")
    r.add_argument("--crop", type=float, nargs=6, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                   help="new crop box in the base frame, metres")
    r.add_argument("--points", type=int, help="new point count")
    r.add_argument("--voxel", type=float, help="new voxel size in metres (0: none)")
    r.add_argument("--near", type=float)
    r.add_argument("--far", type=float)
    r.add_argument("--overwrite", action="store_true")
    r.set_defaults(func=_run_rebuild)


# the formats each option is read by: one given to another format would be silently ignored
_BAG = ("rosbag",)
_APPLIES = {
    "camera": ("rosbag", "lerobot", "frames"), "skip_bad_frames": ("rosbag", "lerobot", "frames"),
    **dict.fromkeys(("depth_topic", "state_topic", "action_topic", "rgb_topic", "camera_info_topic",
                     "intrinsics_from", "marker_topic", "time", "log_time_topic", "tf_base", "camera_frame",
                     "pose_topic", "camera_mount", "rate", "tolerance"), _BAG),
    **dict.fromkeys(("depth_key", "state_key", "action_key"), ("lerobot",)),
    **dict.fromkeys(("state_prefix", "action_prefix"), ("frames",)),
}
_DEFAULTS: dict = {}


def _refuse_ignored(args: argparse.Namespace) -> None:
    for dest, formats in _APPLIES.items():
        value = getattr(args, dest, None)
        if args.format not in formats and value != _DEFAULTS.get(dest):
            option = "--" + dest.replace("_", "-")
            why = (": a DP3 zarr holds finished clouds and no intrinsics, so a camera file could not change them"
                   if dest == "camera" and args.format == "dp3" else f" (it is read by import {', '.join(formats)})")
            raise ValueError(f"import {args.format} takes no {option}{why}")


def _camera(args: argparse.Namespace):  # noqa: ANN202 - a CameraConfig
    from .camera import CameraConfig

    if not args.camera:
        raise ValueError(f"import {args.format} needs --camera camera.yaml (LeRobot and bags lack extrinsics)")
    return CameraConfig.load(args.camera)


def _run_import(args: argparse.Namespace) -> int:
    from .importing import ImportSummary

    if args.format != "rosbag" and len(args.src) != 1:
        raise ValueError(f"import {args.format} takes one SRC, got {len(args.src)}")
    _refuse_ignored(args)
    summary = ImportSummary()
    if args.format == "rosbag":
        from .rosbag import import_rosbag, mount_matrix

        for name in ("depth_topic", "state_topic", "action_topic"):
            if not getattr(args, name):
                raise ValueError(f"import rosbag needs --{name.replace('_', '-')}")
        out = import_rosbag(args.src, args.out, _camera(args), depth_topic=args.depth_topic,
                            state_topic=args.state_topic, action_topic=args.action_topic,
                            camera_info_topic=args.camera_info_topic, marker_topic=args.marker_topic,
                            rate=args.rate, tolerance=args.tolerance, time=args.time,
                            log_time_topics=args.log_time_topic, rgb_topic=args.rgb_topic, tf_base=args.tf_base,
                            camera_frame=args.camera_frame, pose_topic=args.pose_topic,
                            camera_mount=mount_matrix(args.camera_mount) if args.camera_mount else None,
                            intrinsics_from=args.intrinsics_from, skip_bad_frames=args.skip_bad_frames,
                            summary=summary, overwrite=args.overwrite)
    elif args.format == "lerobot":
        from .lerobot import import_lerobot

        if not args.depth_key:
            raise ValueError("import lerobot needs --depth-key (e.g. observation.images.depth)")
        out = import_lerobot(args.src[0], args.out, _camera(args), depth_key=args.depth_key,
                             state_key=args.state_key, action_key=args.action_key,
                             skip_bad_frames=args.skip_bad_frames, summary=summary, overwrite=args.overwrite)
    elif args.format == "frames":
        from .frames import import_frames

        out = import_frames(args.src[0], args.out, _camera(args), state_prefix=args.state_prefix,
                            action_prefix=args.action_prefix, skip_bad_frames=args.skip_bad_frames,
                            summary=summary, overwrite=args.overwrite)
    else:
        from .frames import import_dp3

        out = import_dp3(args.src[0], args.out, overwrite=args.overwrite)
        summary = None
    print(f"wrote {out}")
    for line in summary.lines() if summary is not None else []:
        print(line)
    return 0


def _run_rebuild(args: argparse.Namespace) -> int:
    from .cloud import CropBox
    from .recorder import rebuild_clouds

    crop = CropBox(tuple(args.crop[:3]), tuple(args.crop[3:])) if args.crop else None
    voxel = "keep" if args.voxel is None else (args.voxel or None)
    out = rebuild_clouds(args.data, args.out, crop=crop, num_points=args.points, voxel=voxel, near=args.near,
                         far=args.far, overwrite=args.overwrite)
    print(f"wrote {out}")
    return 0
