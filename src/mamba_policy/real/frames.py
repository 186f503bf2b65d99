"""Two more sources: a folder of depth PNGs with a table of states and actions, and DP3's own zarr files.

Folder layout: ``steps.csv`` (or ``steps.json``, a list of rows) with one row per control step: ``episode``,
``timestamp`` (increasing within an episode), ``depth`` (a 16-bit PNG path relative to the folder),
``state.0 ... state.K`` and ``action.0 ... action.M`` (other prefixes with `state_prefix`/`action_prefix`;
indices from 0 or 1, none missing; in JSON, ``state`` and ``action`` may be lists).
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path

import numpy as np

from .camera import CameraConfig
from .errors import MissingTopicError, RealDataError, TruncatedRecordingError, WrongEncodingError
from .importing import ImportSummary, check_increasing, dataset_attrs, episode_frames, locked_import, read_json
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
    if value is None or value == "":
        raise RealDataError(f"{where}: no value (an empty cell, or a row shorter than the header)")
    if isinstance(value, (bool, list, dict)):
        raise RealDataError(f"{where}: {value!r:.40} is not a number")
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise RealDataError(f"{where}: {value!r:.40} is not a number") from None
    if not math.isfinite(v):
        raise RealDataError(f"{where}: {value!r} is not a finite number")
    return v


def _read_table(root: Path) -> tuple[list[dict], Path]:
    """The rows of steps.csv or steps.json as they are, each an object; a broken file is named."""
    if (root / "steps.csv").exists():
        table = root / "steps.csv"
        try:
            with open(table, newline="", encoding="utf-8") as f:
                reader = csv.DictReader(f)
                rows = list(reader)
        except UnicodeDecodeError as err:
            raise RealDataError(f"{table}: not UTF-8 text (byte {err.start})") from None
        except csv.Error as err:
            raise RealDataError(f"{table}, line {reader.line_num}: {err}") from None
        for i, r in enumerate(rows):
            if None in r:  # DictReader keeps a row's extra cells under None
                raise RealDataError(f"{table}, row {i}: {len(r) - 1 + len(r[None])} cells, the header names "
                                    f"{len(r) - 1}")
        return rows, table
    if (root / "steps.json").exists():
        table = root / "steps.json"
        rows = read_json(table)
        if not isinstance(rows, list):
            raise RealDataError(f"{table}: must hold a list of rows (objects), got {type(rows).__name__}")
        for i, r in enumerate(rows):
            if not isinstance(r, dict):
                raise RealDataError(f"{table}, row {i}: must be an object (episode, timestamp, depth, ...), "
                                    f"got {type(r).__name__}")
        return rows, table
    raise MissingTopicError(f"{root}: no steps.csv or steps.json")


def _vector_list(value: object, where: str) -> list[float]:
    if not isinstance(value, list) or any(isinstance(v, (list, dict)) for v in value):
        raise RealDataError(f"{where}: must be a list of numbers, got {type(value).__name__} {value!r:.40}")
    return [_number(v, f"{where}[{k}]") for k, v in enumerate(value)]


def _rows(root: Path, prefixes: dict[str, str]) -> tuple[list[dict], Path]:
    rows, table = _read_table(root)
    if not rows:
        return rows, table
    for key, prefix in prefixes.items():
        cols = _columns(list(rows[0]), prefix, str(table))
        if isinstance(rows[0].get(key), list):  # JSON: the vector is a list
            if cols:
                raise RealDataError(f"{table}, row 0: {key!r} is a list and there are {prefix}* columns too "
                                    f"({', '.join(cols[:3])}): keep one")
            for i, r in enumerate(rows):
                if key not in r:
                    raise MissingTopicError(f"{table}, row {i}: no {key!r} (row 0 has one)")
                r[key] = _vector_list(r[key], f"{table}, row {i}, {key!r}")
            continue
        if isinstance(rows[0].get(key), dict):
            raise RealDataError(f"{table}, row 0: {key!r} is an object; it must be a list of numbers or the "
                                f"columns {prefix}0, {prefix}1, ...")
        for i, r in enumerate(rows):
            r[key] = [_number(r.pop(k, None), f"{table}, row {i}, column {k}") for k in cols]
    for key in prefixes:
        sizes = {len(r.get(key) or []) for r in rows}
        if len(sizes) > 1:
            i = next(j for j, r in enumerate(rows) if len(r.get(key) or []) != len(rows[0].get(key) or []))
            raise RealDataError(f"{table}, row {i}: {len(rows[i].get(key) or [])} {key} values, "
                                f"row 0 has {len(rows[0].get(key) or [])}")
    for i, r in enumerate(rows):
        for key in ("episode", "depth"):
            if key not in rows[0]:
                continue  # no such column at all: import_frames names it
            value = r.get(key)
            if value is None or value == "":
                raise MissingTopicError(f"{table}, row {i}: no {key!r}" + (" (a 16-bit PNG path relative to the "
                                        "folder)" if key == "depth" else ""))
            kinds = (str,) if key == "depth" else (str, int)
            if not isinstance(value, kinds) or isinstance(value, bool):
                raise RealDataError(f"{table}, row {i}: {key!r} must be "
                                    f"{'a path' if key == 'depth' else 'a name or a number'}, got "
                                    f"{type(value).__name__} {value!r:.40}")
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


@locked_import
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


@locked_import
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
    for key in ("state", "action"):
        if buf.data[key].ndim != 2 or not buf.data[key].shape[1]:
            raise WrongEncodingError(f"{src}: data/{key} is {buf.data[key].shape}; DP3 stores (N, D), one vector "
                                     f"a step")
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
