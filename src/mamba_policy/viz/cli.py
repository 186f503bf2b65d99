"""`mamba-policy view`: a dataset episode (or a saved recording) in rerun's viewer, saved, served or shown."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..user_files import check_int

MAX_SERVE_SECONDS = 7 * 24 * 3600.0


def add_cli(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "view",
        help="look at a dataset episode or a recording in 3-D (rerun; the viz extra)",
        description="Draw one episode of a demonstration file in rerun's viewer: per step the point cloud "
        "(its RGB, or coloured by height), the crop box and, for recorded or imported data, the depth image "
        "and the camera frustum in the base frame; agent_pos and the action as time series, on the "
        "dataset's timeline (tick and seconds). A .rrd file (from `eval --rerun`, the runner's telemetry or "
        "--save) is shown as it is.\n"
        "Where it goes: --save F.rrd writes a file, --serve serves rerun's web viewer on 127.0.0.1, and "
        "without either the native viewer opens (where a display is).",
        epilog="examples: mamba-policy view data/assembly.zarr --episode 3 --serve\n"
        "          mamba-policy view data/assembly.zarr --save ep0.rrd\n"
        "          mamba-policy view runs/x/eval/rollouts.rrd --serve",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("path", help="a demonstration file (zarr directory) or a rerun recording (.rrd)")
    p.add_argument("--episode", type=int, default=0, help="episode index, negative from the end (default 0)")
    p.add_argument("--save", metavar="F.rrd", help="write the recording to this file")
    p.add_argument("--serve", action="store_true", help="serve rerun's web viewer on 127.0.0.1 and print its address")
    p.add_argument("--port", type=int, default=0, help="with --serve: the web viewer's port, 1..65535 (default: a free one)")
    p.add_argument("--for", dest="seconds", type=float, metavar="SECONDS",
                   help="with --serve: stop after this many seconds (default: until Ctrl-C)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from .stream import native_viewer_possible

    if args.port:
        check_int("--port", args.port, 1, 65535)
    if not args.serve and (args.port or args.seconds is not None):
        raise ValueError(f"{'--port' if args.port else '--for'} applies only with --serve")
    if args.seconds is not None and not 0 < args.seconds <= MAX_SERVE_SECONDS:
        raise ValueError(f"--for must be a number of seconds in (0, {MAX_SERVE_SECONDS:.0f}], got {args.seconds}")
    spawn = not args.save and not args.serve
    if spawn and not native_viewer_possible():
        raise ValueError("no display for the native viewer here: pass --serve (web viewer on 127.0.0.1) or "
                         "--save F.rrd")
    path = Path(args.path)
    if not path.exists():
        raise FileNotFoundError(f"no dataset or recording at {path}")
    if path.suffix == ".rrd":
        if args.episode:
            raise ValueError("--episode applies to a dataset; a recording is shown whole")
        viewer = replay_recording(path, save=args.save, serve=args.serve, spawn=spawn, web_port=args.port)
        what = f"{path}"
    else:
        from .dataset import view_dataset

        viewer, drawn = view_dataset(path, args.episode, save=args.save, serve=args.serve, spawn=spawn,
                                     web_port=args.port)
        what = f"{path}, episode {drawn['episode']}: {drawn['steps']} steps"
    try:
        viewer.rec.flush()
        if viewer.save:
            print(f"wrote {viewer.save} ({what})")
        if viewer.web_url:
            print(f"serving {what} at {viewer.web_url} (Ctrl-C stops)", flush=True)
            viewer.wait(args.seconds)
    finally:
        viewer.close()
    return 0


def replay_recording(path: str | os.PathLike, **where: Any) -> Any:
    """A saved recording sent to a new viewer, with the layout of the view that wrote it."""
    from rerun.chunk import RrdReader

    from .read import read_recording
    from .stream import open_viewer

    entities = read_recording(path)  # also refuses a truncated file, naming it
    store = RrdReader(str(path)).stream().collect()
    viewer = open_viewer(f"mamba-policy view {Path(path).name}", blueprint=blueprint_for(entities), **where)
    viewer.rec.send_chunks(store)
    return viewer


def blueprint_for(entities: dict) -> Any:
    """The layout of the view whose entities these are (dataset, rollouts or runner telemetry)."""
    boxes = [e.static[0] for p, e in sorted(entities.items()) if p.endswith("/crop_box") and e.static]
    crop = None
    if boxes:
        c, h = (np.asarray(boxes[0][k][0], np.float64) for k in ("Boxes3D:centers", "Boxes3D:half_sizes"))
        crop = [c - h, c + h]
    episodes = sorted({p.split("/")[2] for p in entities if p.startswith("/episodes/") and p.count("/") > 2})
    if episodes:
        from .rollout import rollout_blueprint

        outcomes = {}
        for e in episodes:
            rows = entities.get(f"/episodes/{e}/plots/success")
            if rows is not None and rows.rows:
                outcomes[int(e)] = rows.rows[-1]["Scalars:scalars"][0] > 0.5
        return rollout_blueprint([int(e) for e in episodes if e.isdigit()], outcomes, crop)
    if any(p.startswith("/runner") for p in entities):
        from .telemetry import telemetry_blueprint

        return telemetry_blueprint()
    from .dataset import dataset_blueprint

    return dataset_blueprint("/world/camera/image/depth" in entities, crop)
