"""LeRobot datasets (v2.1 and v3 layouts) -> dataset, without lerobot: ``meta/info.json``, parquet through
``pyarrow`` and videos through PyAV (extra ``real``).

Depth comes from a video feature (lossless ``gray12le`` / ``gray16le``, e.g. FFV1) or an image column
(16-bit PNG or TIFF bytes). LeRobot keeps no intrinsics, so the camera file supplies them (and the depth
unit); they are checked against the frame size.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from .camera import CameraConfig
from .errors import (
    MissingTopicError, RealDataError, TruncatedRecordingError, UnalignedTimestampsError, WrongEncodingError,
)
from .importing import (
    ImportSummary, check_finite, check_increasing, dataset_attrs, episode_frames, locked_import, need, need_int,
    need_number, parse_json, read_json,
)
from .recorder import write_dataset

DEPTH_PIX_FMTS = ("gray12le", "gray16le", "gray16be", "gray12be", "gray")


def _info(root: Path) -> dict:
    """``meta/info.json``, its fields checked where they are read: each error names the file and key."""
    p = root / "meta" / "info.json"
    if not p.exists():
        raise MissingTopicError(f"{root} is not a LeRobot dataset: no meta/info.json")
    info = read_json(p)
    if not isinstance(info, dict):
        raise RealDataError(f"{p}: must hold an object (codebase_version, fps, features, ...), "
                            f"got {type(info).__name__}")
    version = need(info, "codebase_version", str(p), str, "a string such as 'v3.0'", default="")
    if not str(version).startswith(("v2.1", "v3")):
        raise RealDataError(f"{p}: codebase_version {version!r}; this reader knows v2.1 and v3.x")
    need_number(info, "fps", str(p), positive=True)
    features = need(info, "features", str(p), dict, "an object of feature name -> {dtype, shape}")
    need(info, "data_path", str(p), str, "a path template")
    if str(version).startswith("v2.1"):
        need_int(info, "chunks_size", str(p), minimum=1, default=1000)
    return info


def _feature(root: Path, features: dict, name: str) -> dict:
    """A feature the import reads: an object whose shape, when given, is a list of positive integers."""
    where = f"{root / 'meta' / 'info.json'}: features.{name}"
    if name not in features:
        raise MissingTopicError(f"{root}: no feature {name!r} (it has: {', '.join(features)})")
    feature = features[name]
    if not isinstance(feature, dict):
        raise RealDataError(f"{where} must be an object ({{dtype, shape}}), got {type(feature).__name__} "
                            f"{feature!r:.40}")
    shape = feature.get("shape")
    if shape is not None and not (isinstance(shape, list) and all(
            isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in shape)):
        raise RealDataError(f"{where}.shape must be a list of positive integers, got {shape!r:.40}")
    if not isinstance(feature.get("dtype", ""), str):
        raise RealDataError(f"{where}.dtype must be a string, got {feature['dtype']!r:.40}")
    return feature


def _path(root: Path, info: dict, key: str, **fields: Any) -> Path:
    """A file of the dataset from its template in info.json; a template that asks for another field, or
    leads out of the dataset, is refused."""
    where = root / "meta" / "info.json"
    template = need(info, key, str(where), str, "a path template")
    try:
        rel = template.format(**fields)
    except (KeyError, IndexError, ValueError, AttributeError) as err:
        raise RealDataError(f"{where}: {key} {template!r} cannot be filled ({type(err).__name__}: {err}); this "
                            f"reader fills {', '.join(fields)}") from None
    path = root / rel
    if not os.path.realpath(path).startswith(os.path.realpath(root) + os.sep):
        raise RealDataError(f"{where}: {key} {template!r} leads out of the dataset ({rel})")
    return path


def _table(path: Path):  # noqa: ANN202 - a pyarrow.Table
    import pyarrow.parquet as pq

    if not path.exists():
        raise TruncatedRecordingError(f"missing file {path}")
    try:
        return pq.read_table(path)
    except Exception as err:  # noqa: BLE001 - any parquet failure means a broken file
        raise TruncatedRecordingError(f"cannot read {path}: {type(err).__name__}: {err}") from err


def _episode_rows(root: Path, info: dict) -> list[tuple[str, dict]]:
    """(where, row) of every episode's metadata: the v2.1 JSON lines or the v3 parquet rows."""
    if str(info["codebase_version"]).startswith("v2.1"):
        p = root / "meta" / "episodes.jsonl"
        if not p.exists():
            raise MissingTopicError(f"{root}: no meta/episodes.jsonl (a v2.1 dataset lists its episodes there)")
        try:
            lines = p.read_text(encoding="utf-8").splitlines()
        except UnicodeDecodeError as err:
            raise RealDataError(f"{p}: not UTF-8 text (byte {err.start})") from None
        return [(f"{p}, line {n}", parse_json(line, f"{p}, line {n}", one_line=True)) for n, line in enumerate(lines, 1)
                if line.strip()]
    files = sorted((root / "meta" / "episodes").rglob("*.parquet"))
    if not files:
        raise MissingTopicError(f"{root}: no meta/episodes/*.parquet")
    return [(f"{f}, row {n}", r) for f in files for n, r in enumerate(_table(f).to_pylist())]


def _episodes(root: Path, info: dict) -> list[dict[str, Any]]:
    """Per episode: index, length, data file, first row, and per video key (file, from_timestamp)."""
    v21 = str(info["codebase_version"]).startswith("v2.1")
    size = int(info.get("chunks_size") or 1000)
    out, seen = [], {}
    for where, r in _episode_rows(root, info):
        i = need_int(r, "episode_index", where)
        if i in seen:
            raise RealDataError(f"{where}: episode_index {i} is listed twice (also at {seen[i]})")
        seen[i] = where
        length = need_int(r, "length", where, minimum=1)
        if v21:
            chunk = i // size
            out.append({"index": i, "length": length, "from_row": None,
                        "data": _path(root, info, "data_path", episode_chunk=chunk, episode_index=i),
                        "video": lambda key, i=i, chunk=chunk: (_path(root, info, "video_path", episode_chunk=chunk,
                                                                      video_key=key, episode_index=i), 0.0)})
            continue

        def video(key: str, r=r, where=where) -> tuple[Path, float]:
            path = _path(root, info, "video_path", video_key=key,
                         chunk_index=need_int(r, f"videos/{key}/chunk_index", where),
                         file_index=need_int(r, f"videos/{key}/file_index", where))
            return path, need_number(r, f"videos/{key}/from_timestamp", where)
        out.append({"index": i, "length": length, "from_row": need_int(r, "dataset_from_index", where, default=0),
                    "data": _path(root, info, "data_path", chunk_index=need_int(r, "data/chunk_index", where),
                                  file_index=need_int(r, "data/file_index", where)),
                    "video": video})
    return sorted(out, key=lambda e: e["index"])


def decode_depth_video(path: Path, start: float, count: int, fps: float) -> np.ndarray:
    """`count` frames from `start` seconds of a lossless grey video, as uint16 (L, H, W)."""
    return _decode_video(path, start, count, fps)[0]


def _decode_video(path: Path, start: float, count: int, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """The frames (L, H, W) uint16 and their presentation times (L,) s, from `start` on."""
    import av

    if not path.exists():
        raise TruncatedRecordingError(f"missing video {path}")
    frames, times = [], []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            fmt = stream.codec_context.pix_fmt
            if fmt not in DEPTH_PIX_FMTS:
                raise WrongEncodingError(f"{path}: pixel format {fmt}; depth needs a lossless grey format "
                                         f"({', '.join(DEPTH_PIX_FMTS[:2])})")
            for frame in container.decode(stream):
                t = float(frame.pts * stream.time_base)
                if t < start - 0.5 / fps:
                    continue
                frames.append(frame.to_ndarray().astype(np.uint16))
                times.append(t)
                if len(frames) == count:
                    break
    except RealDataError:
        raise
    except Exception as err:  # noqa: BLE001 - a cut or corrupt container
        raise TruncatedRecordingError(f"{path}: cannot decode ({type(err).__name__}: {err})") from err
    if len(frames) < count:
        raise TruncatedRecordingError(f"{path}: {len(frames)} frames from t={start:.3f} s, {count} expected")
    return np.stack(frames), np.asarray(times)


def _check_columns(path: Path, table, columns: list[str]) -> None:  # noqa: ANN001 - a pyarrow.Table
    """The columns an episode is read from are there and of the kind read from them."""
    import pyarrow.types as pat

    for col in ("episode_index", "timestamp", *columns):
        if col not in table.column_names:
            raise MissingTopicError(f"{path}: no column {col!r} (it has: {', '.join(table.column_names)})")
    for col, ok, what in (("episode_index", pat.is_integer, "integers"),
                          ("timestamp", lambda t: pat.is_floating(t) or pat.is_integer(t), "numbers (seconds)")):
        kind = table.schema.field(col).type
        if not ok(kind):
            raise RealDataError(f"{path}: column {col!r} must hold {what}, it holds {kind}")


def _vectors(part, key: str, shape: list | None, where: str) -> np.ndarray:
    """A list column as (L, D) float32; rows of another length than the feature's are refused by row."""
    values = part.column(key).to_pylist()
    sizes = [None if v is None else (len(v) if isinstance(v, (list, tuple)) else 1) for v in values]
    want = int(np.prod(shape)) if shape else sizes[0]
    for t, n in enumerate(sizes):
        if n != want:
            raise RealDataError(f"{where}, frame {t}: column {key!r} holds {n} values; the feature's shape is "
                                f"{shape if shape else [want]}")
    try:
        out = np.asarray(values, np.float32).reshape(len(values), -1)
    except (TypeError, ValueError) as err:
        raise RealDataError(f"{where}: column {key!r} is not numeric ({err})") from None
    return check_finite(out, where, f"column {key!r}")


def _image(value: Any, what: str) -> np.ndarray:
    from PIL import Image

    data = value.get("bytes") if isinstance(value, dict) else value
    if not data:
        raise MissingTopicError(f"{what}: image cell holds no bytes")
    try:
        with Image.open(io.BytesIO(data)) as f:
            img = np.asarray(f)
    except Exception as err:  # noqa: BLE001 - PIL raises several types for a broken image
        raise TruncatedRecordingError(f"{what}: cannot decode the image ({type(err).__name__}: {err})") from err
    if img.dtype != np.uint16 or img.ndim != 2:
        raise WrongEncodingError(f"{what}: depth image is {img.dtype} {img.shape}; expected 16-bit grey")
    return img


@locked_import
def import_lerobot(src: str | os.PathLike, out: str | os.PathLike, camera: CameraConfig, *, depth_key: str,
                   state_key: str = "observation.state", action_key: str = "action", skip_bad_frames: bool = False,
                   summary: ImportSummary | None = None, attrs: dict | None = None, overwrite: bool = False) -> Path:
    """Import every episode of a LeRobot dataset at `src` into a dataset at `out`.

    Rows must be in time order within an episode (timestamps increasing, ``frame_index`` 0, 1, ...), and a
    video frame is matched to its row by its presentation time: a reversed or shuffled episode is refused,
    never imported with each depth frame beside another step's state.
    """
    root = Path(src)
    info = _info(root)
    features = info.get("features", {})
    for key in (depth_key, state_key, action_key):
        _feature(root, features, key)
    fps = float(info["fps"])
    is_video = features[depth_key].get("dtype") == "video"
    if is_video:
        need(info, "video_path", str(root / "meta" / "info.json"), str, "a path template")
    summary = summary if summary is not None else ImportSummary()
    summary.time = "the timestamp column (video frames matched on their presentation time)"
    summary.intrinsics = "the camera file"
    episodes = []
    tables: dict[Path, Any] = {}
    for ep in _episodes(root, info):
        if ep["data"] not in tables:
            tables[ep["data"]] = _table(ep["data"])
        table = tables[ep["data"]]
        where = f"{ep['data']}, episode {ep['index']}"
        _check_columns(ep["data"], table, [state_key, action_key, *([] if is_video else [depth_key])])
        idx = np.asarray(table.column("episode_index").to_numpy())
        rows = np.flatnonzero(idx == ep["index"])
        if len(rows) != ep["length"]:
            raise TruncatedRecordingError(f"{where}: {len(rows)} rows, {ep['length']} in its metadata")
        part = table.take(rows)
        stamps = np.asarray(part.column("timestamp").to_numpy(), np.float64)
        check_increasing(stamps, where)
        if "frame_index" in part.column_names:
            fi = np.asarray(part.column("frame_index").to_numpy())
            if not np.array_equal(fi, np.arange(len(fi))):
                k = int(np.flatnonzero(fi != np.arange(len(fi)))[0])
                raise UnalignedTimestampsError(f"{where}: frame_index of row {k} is {fi[k]}, not {k}: the rows are "
                                               f"not in frame order")
        state = _vectors(part, state_key, features[state_key].get("shape"), where)
        action = _vectors(part, action_key, features[action_key].get("shape"), where)
        if is_video:
            path, start = ep["video"](depth_key)
            video, pts = _decode_video(path, start + float(stamps[0]), ep["length"], fps)
            off = np.abs(pts - (start + stamps))
            if np.any(off > 0.5 / fps):
                k = int(np.argmax(off))
                raise UnalignedTimestampsError(
                    f"{where}, frame {k}: the video frame at {pts[k]:.3f} s in {path.name} is {off[k] * 1e3:.0f} ms "
                    f"from the row's timestamp ({start + stamps[k]:.3f} s)")

            def load(t: int, here: str, video=video) -> np.ndarray:
                return video[t]
        else:
            cells = part.column(depth_key).to_pylist()

            def load(t: int, here: str, cells=cells) -> np.ndarray:
                return _image(cells[t], f"{here} ({depth_key})")
        got = episode_frames(where, ep["length"], load, camera, skip_bad_frames=skip_bad_frames, summary=summary)
        keep = got.pop("keep")
        episodes.append({**got, "state": state[keep], "action": action[keep], "timestamp": stamps[keep]})
    summary.episodes = len(episodes)
    summary.frames = int(sum(len(e["depth"]) for e in episodes))
    meta = {"source": f"lerobot {info['codebase_version']}", "source_paths": [str(root)],
            "columns": {"depth": depth_key, "state": state_key, "action": action_key}, **(attrs or {})}
    return write_dataset(out, episodes, camera, dataset_attrs(camera, summary, meta), overwrite=overwrite)


__all__ = ["decode_depth_video", "import_lerobot"]
