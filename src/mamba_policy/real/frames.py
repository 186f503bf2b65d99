"""Two more sources: a folder of depth PNGs with a table of states and actions, and DP3's own zarr files.

Folder layout: ``steps.csv`` (or ``steps.json``, a list of rows) with one row per control step: ``episode``,
``timestamp`` (increasing within an episode), ``depth`` (a 16-bit PNG path relative to the folder),
``state.0 ... state.K`` and ``action.0 ... action.M`` (other prefixes with `state_prefix`/`action_prefix`;
indices from 0 or 1, none missing; in JSON, ``state`` and ``action`` may be lists).
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np

from .camera import CameraConfig
from .errors import MissingTopicError, RealDataError, TruncatedRecordingError, WrongEncodingError
from .importing import ImportSummary, check_increasing, dataset_attrs, episode_frames
from .recorder import write_dataset


def _columns(names: list[str], prefix: str, where: str) -> list[str]:
    """The `prefix` + index columns in index order; refused when an index is missing, repeated or not a
    number (``q_1, q_2, q_10`` sorted as strings, or a gap, would silently reorder or shift the vector)."""
    cols = [k for k in names if k.startswith(prefix)]
    if not cols:
        return []
    index = {}
    for k in cols:
        tail = k[len(prefix):]
        if not tail.isdigit():
            raise MissingTopicError(f"{where}: column {k!r} does not end in an index after {prefix!r} "
                                    f"(columns {prefix}0, {prefix}1, ... are read in index order)")
        if int(tail) in index:
            raise MissingTopicError(f"{where}: columns {index[int(tail)]!r} and {k!r} have the same index")
        index[int(tail)] = k
    first = min(index)
    missing = [i for i in range(first, max(index) + 1) if i not in index]
    if first not in (0, 1) or missing:
        gap = missing[0] if missing else 0
        raise MissingTopicError(f"{where}: the {prefix}* columns have no {prefix}{gap} (they are "
                                f"{', '.join(index[i] for i in sorted(index))}): the vector would be shifted")
    return [index[i] for i in sorted(index)]


def _number(value: object, where: str) -> float:
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise RealDataError(f"{where}: {value!r} is not a number") from None


def _rows(root: Path, prefixes: dict[str, str]) -> tuple[list[dict], Path]:
    if (root / "steps.csv").exists():
        table = root / "steps.csv"
        with open(table, newline="") as f:
            rows = list(csv.DictReader(f))
    elif (root / "steps.json").exists():
        table = root / "steps.json"
        rows = json.loads(table.read_text())
        if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
            raise RealDataError(f"{table}: must hold a list of rows (objects)")
    else:
        raise MissingTopicError(f"{root}: no steps.csv or steps.json")
    if not rows:
        return rows, table
    for key, prefix in prefixes.items():
        if isinstance(rows[0].get(key), list):
            continue
        cols = _columns(list(rows[0]), prefix, str(table))
        for i, r in enumerate(rows):
            r[key] = [_number(r.pop(k, None), f"{table}, row {i}, column {k}") for k in cols]
    for key in prefixes:
        sizes = {len(r.get(key) or []) for r in rows}
        if len(sizes) > 1:
            i = next(j for j, r in enumerate(rows) if len(r.get(key) or []) != len(rows[0].get(key) or []))
            raise RealDataError(f"{table}, row {i}: {len(rows[i].get(key) or [])} {key} values, "
                                f"row 0 has {len(rows[0].get(key) or [])}")
    return rows, table


def read_depth_png(path: Path, where: str = "") -> np.ndarray:
    from PIL import Image

    at = f"{where}: " if where else ""
    if not path.exists():
        raise TruncatedRecordingError(f"{at}missing depth frame {path}")
    try:
        with Image.open(path) as f:
            img = np.asarray(f)
    except Exception as err:  # noqa: BLE001 - PIL raises several types for broken files
        raise TruncatedRecordingError(f"{at}cannot read {path}: {type(err).__name__}: {err}") from err
    if img.dtype != np.uint16 or img.ndim != 2:
        raise WrongEncodingError(f"{at}{path}: {img.dtype} {img.shape}; depth frames must be 16-bit grey PNGs")
    return img


def import_frames(src: str | os.PathLike, out: str | os.PathLike, camera: CameraConfig, *,
                  state_prefix: str = "state.", action_prefix: str = "action.", skip_bad_frames: bool = False,
                  summary: ImportSummary | None = None, attrs: dict | None = None, overwrite: bool = False) -> Path:
    """A folder of depth PNGs and a steps table (states and actions in columns `state_prefix` + index)."""
    root = Path(src)
    if not root.is_dir():
        raise FileNotFoundError(f"no folder at {root}")
    rows, table = _rows(root, {"state": state_prefix, "action": action_prefix})
    if not rows:
        raise RealDataError(f"{table}: the steps table is empty")
    for key, prefix in (("episode", ""), ("depth", ""), ("state", state_prefix), ("action", action_prefix)):
        if key not in rows[0] or (key in ("state", "action") and not rows[0][key]):
            raise MissingTopicError(f"{table}: the steps table has no {key!r} column"
                                    + (f" (nor {prefix}0, {prefix}1, ...)" if prefix else ""))
    summary = summary if summary is not None else ImportSummary()
    summary.time = "the table's timestamp column" if "timestamp" in rows[0] else "row order (no timestamp column)"
    summary.intrinsics = "the camera file"
    episodes = []
    for e in dict.fromkeys(str(r["episode"]) for r in rows):
        ep_rows = [r for r in rows if str(r["episode"]) == e]
        where = f"{table}, episode {e}"
        stamps = np.asarray([_number(r.get("timestamp", i), f"{where}, frame {i}, column 'timestamp'")
                             for i, r in enumerate(ep_rows)])
        check_increasing(stamps, where)
        got = episode_frames(where, len(ep_rows), lambda t, here: read_depth_png(root / ep_rows[t]["depth"], here),
                             camera, skip_bad_frames=skip_bad_frames, summary=summary)
        keep = got.pop("keep")
        episodes.append({**got, "state": np.asarray([ep_rows[t]["state"] for t in keep], np.float32),
                         "action": np.asarray([ep_rows[t]["action"] for t in keep], np.float32),
                         "timestamp": stamps[keep]})
    summary.episodes = len(episodes)
    summary.frames = int(sum(len(e["depth"]) for e in episodes))
    meta = {"source": "frame folder", "source_paths": [str(root)], **(attrs or {})}
    return write_dataset(out, episodes, camera, dataset_attrs(camera, summary, meta), overwrite=overwrite)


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
