"""Two more sources: a folder of depth PNGs with a table of states and actions, and DP3's own zarr files.

Folder layout: ``steps.csv`` (or ``steps.json``, a list of rows) with one row per control step: ``episode``,
``timestamp``, ``depth`` (a 16-bit PNG path relative to the folder), ``state.0 ... state.K`` and
``action.0 ... action.M`` (in JSON, ``state`` and ``action`` may be lists).
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np

from .camera import CameraConfig
from .errors import MissingTopicError, RealDataError, TruncatedRecordingError, WrongEncodingError
from .recorder import write_dataset


def _rows(root: Path) -> list[dict]:
    if (root / "steps.csv").exists():
        with open(root / "steps.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        for r in rows:
            for key in ("state", "action"):
                cols = sorted((k for k in r if k.startswith(f"{key}.")), key=lambda k: int(k.split(".")[1]))
                r[key] = [float(r.pop(k)) for k in cols]
        return rows
    if (root / "steps.json").exists():
        rows = json.loads((root / "steps.json").read_text())
        for r in rows:
            for key in ("state", "action"):
                if key not in r:
                    cols = sorted((k for k in r if k.startswith(f"{key}.")), key=lambda k: int(k.split(".")[1]))
                    r[key] = [float(r.pop(k)) for k in cols]
        return rows
    raise MissingTopicError(f"{root}: no steps.csv or steps.json")


def read_depth_png(path: Path) -> np.ndarray:
    from PIL import Image

    if not path.exists():
        raise TruncatedRecordingError(f"missing depth frame {path}")
    try:
        img = np.asarray(Image.open(path))
    except Exception as err:  # noqa: BLE001 - PIL raises several types for broken files
        raise TruncatedRecordingError(f"cannot read {path}: {type(err).__name__}: {err}") from err
    if img.dtype != np.uint16 or img.ndim != 2:
        raise WrongEncodingError(f"{path}: {img.dtype} {img.shape}; depth frames must be 16-bit grey PNGs")
    return img


def import_frames(src: str | os.PathLike, out: str | os.PathLike, camera: CameraConfig, *,
                  attrs: dict | None = None, overwrite: bool = False) -> Path:
    root = Path(src)
    if not root.is_dir():
        raise FileNotFoundError(f"no folder at {root}")
    rows = _rows(root)
    if not rows:
        raise RealDataError(f"{root}: the steps table is empty")
    for key in ("episode", "depth", "state", "action"):
        if key not in rows[0] or (key in ("state", "action") and not rows[0][key]):
            raise MissingTopicError(f"{root}: the steps table has no {key!r} column")
    episodes = []
    for e in dict.fromkeys(str(r["episode"]) for r in rows):
        ep_rows = [r for r in rows if str(r["episode"]) == e]
        depth = np.stack([read_depth_png(root / r["depth"]) for r in ep_rows])
        camera.intrinsics.check_frame(depth.shape[1:], f"{root} depth frames")
        episodes.append({"depth": depth, "state": np.asarray([r["state"] for r in ep_rows], np.float32),
                         "action": np.asarray([r["action"] for r in ep_rows], np.float32),
                         "timestamp": np.asarray([float(r.get("timestamp", i)) for i, r in enumerate(ep_rows)])})
    meta = {"source": "frame folder", "source_paths": [str(root)], **(attrs or {})}
    return write_dataset(out, episodes, camera, meta, overwrite=overwrite)


def import_dp3(src: str | os.PathLike, out: str | os.PathLike, *, attrs: dict | None = None,
               overwrite: bool = False) -> Path:
    """A DP3 real-robot zarr (v2) as it is: ``point_cloud`` (xyz or xyzrgb), ``state``, ``action`` and, when
    present, ``img`` and ``depth``. DP3 files carry no intrinsics, so their clouds cannot be rebuilt."""
    from ..data.replay_buffer import ReplayBuffer, write_zarr

    buf = ReplayBuffer.load(src)
    for key in ("point_cloud", "state", "action"):
        if key not in buf.data:
            raise MissingTopicError(f"{src}: no data/{key} (it has: {', '.join(buf.data)})")
    pc = buf.data["point_cloud"]
    if pc.ndim != 3 or pc.shape[2] not in (3, 6):
        raise WrongEncodingError(f"{src}: point_cloud is {pc.shape}; DP3 stores (N, P, 3) or (N, P, 6)")
    data = {"point_cloud": pc.astype(np.float32), "state": buf.data["state"].astype(np.float32),
            "action": buf.data["action"].astype(np.float32)}
    for key in ("img", "depth"):
        if key in buf.data:
            data[key] = buf.data[key]
    meta = {"format": "mamba-policy demonstrations v1", "source": "dp3 zarr", "source_paths": [str(src)],
            "frame": "as recorded by DP3 (its points @ T convention)", "num_points": int(pc.shape[1]),
            "point_cloud_channels": "xyzrgb" if pc.shape[2] == 6 else "xyz", **(attrs or {})}
    return write_zarr(out, data, buf.episode_ends, meta, overwrite=overwrite)


__all__ = ["import_dp3", "import_frames", "read_depth_png"]
