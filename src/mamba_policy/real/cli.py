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
                   "num_points, fps, too_few); not for dp3")
    p.add_argument("--depth-topic", help="rosbag: depth Image topic (16UC1 or 32FC1)")
    p.add_argument("--state-topic", help="rosbag: JointState / array / pose topic")
    p.add_argument("--action-topic", help="rosbag: command topic")
    p.add_argument("--camera-info-topic", help="rosbag: CameraInfo topic (its intrinsics are used)")
    p.add_argument("--marker-topic", help="rosbag: every message ends an episode (one bag, many episodes)")
    p.add_argument("--rate", type=float, help="rosbag: control rate in Hz (default: the depth frames' times)")
    p.add_argument("--tolerance", type=float, default=0.02, help="rosbag: largest time offset, s (default 0.02)")
    p.add_argument("--depth-key", help="lerobot: depth feature (video or image)")
    p.add_argument("--state-key", default="observation.state", help="lerobot: state column")
    p.add_argument("--action-key", default="action", help="lerobot: action column")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    p.set_defaults(func=_run_import)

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


def _camera(args: argparse.Namespace):  # noqa: ANN202 - a CameraConfig
    from .camera import CameraConfig

    if not args.camera:
        raise ValueError(f"import {args.format} needs --camera camera.yaml (LeRobot and bags lack extrinsics)")
    return CameraConfig.load(args.camera)


def _run_import(args: argparse.Namespace) -> int:
    if args.format != "rosbag" and len(args.src) != 1:
        raise ValueError(f"import {args.format} takes one SRC, got {len(args.src)}")
    if args.format == "rosbag":
        from .rosbag import import_rosbag

        for name in ("depth_topic", "state_topic", "action_topic"):
            if not getattr(args, name):
                raise ValueError(f"import rosbag needs --{name.replace('_', '-')}")
        out = import_rosbag(args.src, args.out, _camera(args), depth_topic=args.depth_topic,
                            state_topic=args.state_topic, action_topic=args.action_topic,
                            camera_info_topic=args.camera_info_topic, marker_topic=args.marker_topic,
                            rate=args.rate, tolerance=args.tolerance, overwrite=args.overwrite)
    elif args.format == "lerobot":
        from .lerobot import import_lerobot

        if not args.depth_key:
            raise ValueError("import lerobot needs --depth-key (e.g. observation.images.depth)")
        out = import_lerobot(args.src[0], args.out, _camera(args), depth_key=args.depth_key,
                             state_key=args.state_key, action_key=args.action_key, overwrite=args.overwrite)
    elif args.format == "frames":
        from .frames import import_frames

        out = import_frames(args.src[0], args.out, _camera(args), overwrite=args.overwrite)
    else:
        from .frames import import_dp3

        out = import_dp3(args.src[0], args.out, overwrite=args.overwrite)
    print(f"wrote {out}")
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
